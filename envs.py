"""The task registry of STAIRS-Former: task sets, one :class:`Task` per map, behaviour policies and the
dataset command line.

The paper (ICLR 2026, appendix "Dataset Properties" and the task tables of appendix "Detail
descriptions of Task") trains on the ODIS datasets of SMAC and evaluates on seen and unseen maps of
three StarCraft task sets, plus cooperative navigation (CN), SMAC-v2 and MaMuJoCo HalfCheetah.

* ``TASK_SETS`` / :func:`get_task`: the task sets and one :class:`Task` per map and simulator.  A
  task cuts an agent's observation into tokens -- own, other agents, entities (enemies or landmarks)
  -- and the global state into ally / entity vectors for the mixer, and runs batched episodes
  (:meth:`Task.rollout`).  The trainer does not branch on the simulator, only on the action space:
  MaMuJoCo's tasks are continuous (``Task.continuous``), with joint tokens of their own shapes (for
  ``JointBatch``) and their own model; every other task is discrete with the same token interface.
* one module per simulator, imported when its first task is made (:func:`simulator`), each with its
  behaviour policies and its optional dependency imported on first use: ``smax`` (SMAX, the
  embedded StarCraft stand-in, default for the StarCraft sets, and SMAC-v2 on SMAX; jaxmarl),
  ``smac`` (the real StarCraft II; the ODIS files' layout; smac), ``grid`` (the grid world
  of the paper's CN table and of the ODIS CN files; default for ``cn``; numpy), ``mpe`` (mpe2's
  continuous ``simple_spread``) and ``mamujoco`` (HalfCheetah joint partitions;
  gymnasium_robotics).
* scripted behaviour policies (expert, medium, medium-replay) in place of the paper's QMIX
  policies (:func:`behaviour_policy`); MaMuJoCo data come from a trained policy (``tools/hc_behaviour.py``).
* ``worlds/datasets.py``: the files (ODIS/PyMARL HDF5 layout, :data:`DATA_KEYS`; continuous tasks
  store float actions and no one-hot / available actions, :data:`CONTINUOUS_KEYS`), their generation
  and properties, and the episode store that turns a dataset into training batches.

This file is the one module of all of it a user imports (``envs.get_task``, ``envs.ensure_dataset``,
...): the names below come from ``worlds/core.py`` (the Task interface), ``worlds/registry.py`` (task
sets, simulators, behaviour policies) and ``worlds/datasets.py``; it adds the command line.

Episode ends: the grid world marks the timeout step ``terminated`` too, as the ODIS CN files do
(their PyMARL runner gets no ``episode_limit`` flag from that world), while SMAX, SMAC, MPE and
MaMuJoCo record only true ends.  The last filled slot of a generated episode holds no action (PyMARL
stores the policy's choice at the final state there).

CLI: ``python envs.py --task-set marine_easy marine_hard stalker_zealot --quality expert medium medium-replay``
generates the missing files under ``--data-dir``, then prints the dataset table beside the paper's
(``results/paper_datasets.json``).  SMAC-v2: ``--task-set terran protoss zerg --quality medium medium-replay``.
A world of one's own (:func:`register_world`, docs/own-world.md): ``--world examples/tag_world.py --task-set tag``.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from worlds import datasets
from worlds.core import (  # noqa: F401
    CONTINUOUS_KEYS,
    DATA_KEYS,
    QUALITIES,
    REPLAY_EPISODES,
    SMACV2_NAME,
    SMACV2_SETS,
    EpsilonPolicy,
    Policy,
    Simulator,
    Task,
    TaskSet,
    concat_episodes,
    gather,
    one_of,
    with_exploration,
)
from worlds.datasets import (  # noqa: F401
    dataset_path,
    dataset_properties,
    dataset_wins,
    ensure_dataset,
    episode_lengths,
    load_dataset,
    paper_datasets,
    read_attrs,
    real_steps,
    save_dataset,
    stream_quarters,
)
from worlds.files import RunError, writable_folder
from worlds.registry import (  # noqa: F401
    BUILTIN_ENVS,
    BUILTIN_SETS,
    CN_ENVS,
    TASK_SETS,
    WORLD_FILES,
    WORLD_HELP,
    WORLDS,
    behaviour_knobs,
    behaviour_policy,
    behaviour_tag,
    env_family,
    env_names,
    env_qualities,
    get_task,
    get_task_set,
    load_world,
    register_world,
    simulator,
    task_names,
    task_qualities,
    world_specs,
)


# ----------------------------------------------------------------------------------------------
# Command line
# ----------------------------------------------------------------------------------------------
def main(argv=None) -> None:
    world_error = None
    for spec in world_specs(argv):                          # first: their task sets are --task-set choices
        try:
            load_world(spec)
        except ValueError as e:
            world_error = f"--world {spec}: {e}"
            break
    parser = argparse.ArgumentParser(description="Generate (cached) the training datasets of task sets and print "
                                                 "their properties beside the paper's (appendix 'Dataset Properties').")
    parser.add_argument("--world", action="append", default=[], metavar="FILE.py|MODULE", help=WORLD_HELP)
    if world_error:
        parser.error(world_error)
    parser.add_argument("--task-set", nargs="+", required=True, choices=sorted(TASK_SETS))
    parser.add_argument("--quality", nargs="+", default=["medium"], choices=QUALITIES)
    parser.add_argument("--data-dir", default="data")
    parser.add_argument("--env", choices=env_names(), help="simulator (default: each task set's)")
    parser.add_argument("--episodes", type=int, default=2000,
                        help="trajectories per task and quality (1 ... 1,000,000)")
    parser.add_argument("--seed", type=int, default=0, help="behaviour-policy seed, in [0, 2**32 - 1] as train.py's")
    args = parser.parse_args(argv)
    if not 1 <= args.episodes <= 10**6:                     # the bounds of train.py's --episodes
        parser.error(f"--episodes {args.episodes}: must be an integer in [1, 1,000,000]")
    if not 0 <= args.seed < 2**32:
        parser.error(f"--seed {args.seed}: must be an integer in [0, 2**32 - 1]")
    try:
        writable_folder("--data-dir", Path(args.data_dir))
    except RunError as e:
        parser.error(str(e))
    for set_name in args.task_set:                          # every task of every set in its simulator, before any work
        env = args.env or get_task_set(set_name).env
        try:
            get_task(get_task_set(set_name).train[0], env)
        except ValueError as e:
            parser.error(f"--env {env} does not run {set_name}: {e}")
    try:
        generate(args, parser)
    except KeyboardInterrupt:
        print("\ninterrupted (Ctrl-C); dataset files are written whole or not at all, so rerun the command",
              file=sys.stderr)
        raise SystemExit(130) from None


def generate(args, parser) -> None:
    """main's work: each dataset generated (or found) and its properties printed beside the paper's."""
    paper_table = datasets.paper_datasets()
    rows, seen = [], set()
    for set_name in args.task_set:
        task_set = get_task_set(set_name)
        env = args.env or task_set.env
        for name in task_set.train:
            task = get_task(name, env)
            if bad := [q for q in args.quality if q not in task_qualities(task)]:
                parser.error(f"--quality {' '.join(bad)}: {set_name} datasets come in "
                             f"{', '.join(task_qualities(task))}")
            for quality in args.quality:
                if (name, env, quality) in seen:                     # 3m is in two task sets
                    continue
                seen.add((name, env, quality))
                try:
                    path = datasets.ensure_dataset(args.data_dir, task, quality, args.episodes, args.seed)
                    data = datasets.load_dataset(path, task)
                except (OSError, KeyError) as e:                     # a file cut short, a key missing
                    parser.error(datasets.unreadable(path, task, quality, args.data_dir, e))
                except ValueError as e:                              # a quality the world lacks, no MaMuJoCo data,
                    parser.error(str(e))                             # a file of another size or with bad values
                wins = datasets.dataset_wins(path, task, data)
                props = datasets.dataset_properties(data, wins)
                paper = paper_table.get(name, {}).get(quality, (None, None, None))
                rows.append((name, quality, props,
                             datasets.stream_quarters(wins) if quality == "medium-replay" else "-", paper,
                             float(datasets.read_attrs(path).get("generation_seconds", float("nan")))))
    fmt = lambda x, spec: "N/A" if x is None or x != x else format(x, spec)     # none, or NaN (MaMuJoCo: no wins)
    print(f"\n{'Task':<17}{'Quality':<15}{'# Traj.':>8}{'Return':>8}{'Win rate':>10}{'Length':>8}"
          f"{'Win rate by quarter':>22}{'Paper # traj.':>15}{'Paper return':>14}{'Paper win rate':>16}{'Gen. s':>8}")
    for name, quality, p, quarters, (p_traj, p_ret, p_win), seconds in rows:
        print(f"{name:<17}{quality:<15}{p['trajectories']:>8}{p['return']:>8.2f}{fmt(p['win_rate'], '.2f'):>10}"
              f"{p['length']:>8.1f}{quarters:>22}{fmt(p_traj, 'd'):>15}{fmt(p_ret, '.2f'):>14}"
              f"{fmt(p_win, '.2f'):>16}{fmt(seconds, '.1f'):>8}")


if __name__ == "__main__":
    main()
