"""Every --algo and its learner: the Q-network's (`learners.QLearner`: STAIRS, its ablations, UPDeT-m),
the continuous actor-critic's (`learners.TD3BCLearner`) and the baselines' own (training/baselines.py); the one
place that maps a method's name to the class that trains it, and builds its config."""
from __future__ import annotations

import dataclasses

import envs
from models import stairs_td3bc
from training import baselines, checkpoint, learners
from worlds.files import RunError

BASELINES = {"odis": baselines.ODISLearner, "hissd": baselines.HissdLearner, "bc-t": baselines.BCLearner}
ALGOS = stairs_td3bc.ALL_ALGOS + tuple(BASELINES)        # every --algo, in the order of the report's columns


def learner_type(task: envs.Task, algo: str = "stairs") -> type:
    """The learner of --algo on a task: a baseline's own, else that of the task's action space (the
    one place that asks whether it is continuous)."""
    if algo in BASELINES:
        if task.continuous:
            raise RunError(f"--algo {algo}: a discrete-action method; the continuous task sets take "
                           f"{', '.join(stairs_td3bc.TD3BC_ALGOS)}")
        return BASELINES[algo]
    return learners.TD3BCLearner if task.continuous else learners.QLearner


def metric(task: envs.Task) -> tuple[str, str, float]:
    """What evaluation reports for a task set: (key of evaluate's results, label, display scale):
    the win rate in % (StarCraft, CN), the episode return (MaMuJoCo, as the paper's table); the same
    for every --algo of the task."""
    return learner_type(task).metric


def model_config(args, task: envs.Task):
    """The model of --algo for the task set (its learner's config: a PublicConfig for the Q-network, a
    TD3BCConfig for the TD3+BC actor-critic, a baseline's own dataclass); a bad --cfg value raises RunError."""
    try:
        return learner_type(task, args.algo).config(args, task)
    except RunError:
        raise
    except ValueError as e:
        raise RunError(str(e))


def saved_config(args, task: envs.Task, saved: dict):
    """The config a checkpoint saved (a dict, as config.json holds it) as its learner's dataclass: the
    config of the saved `args` with the saved values over it (lists back to tuples)."""
    cfg = model_config(args, task)
    saved = checkpoint.migrate({"config": saved}, type(cfg))["config"]
    return dataclasses.replace(cfg, **{k: tuple(v) if isinstance(getattr(cfg, k), tuple) else v
                                       for k, v in saved.items()})
