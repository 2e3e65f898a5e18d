"""Multi-task offline training and evaluation of STAIRS-Former (and its ablations / UPDeT-m).

    python train.py --task-set marine_easy                 # paper budget, SMAX, medium data
    python train.py --task-set marine_easy --steps 30 --eval-interval 30 --eval-episodes 16   # the README's quick run
    python train.py --eval-only runs/<run>/seed0/ckpt.pt   # evaluate a checkpoint
    python train.py --world examples/tag_world.py --task-set tag --quality expert   # docs/own-world.md

The loop is the authors' public code's: every iteration shuffles the training tasks and makes one
update per task on 32 whole episodes of that task. What an update is belongs to the learner of the
task set's action space (training/learners.py): `QLearner` for the discrete Q-network (one Adam step on
the loss of §4.4, gradient-norm clip 10, hard target copy every `target_interval` updates),
`TD3BCLearner` for the continuous actor-critic; the loop, evaluation and checkpoints never ask which.
Missing datasets are generated through `envs.py`.
Evaluation is greedy with unavailable actions masked, on every seen and unseen task of the set.
One torch thread by default (`--threads`; see tools/bench.py for why), fp32 by default (`--precision bf16`
runs the agents under bf16 autocast; mixers and losses stay fp32).
Every numeric flag is checked against its range (`LIMITS`) before any work; bad input ends with one
`error: ...` line and exit status 2 (library functions raise checkpoint.RunError; `main` prints it).
Ctrl-C or SIGTERM (kill, a SLURM time limit) stops after the current update with a checkpoint and
prints the command that resumes it exactly (exit status 128 + signal number: 130, 143). Checkpoints
hold tensors and plain values only and are read with torch's safe loader (training/checkpoint.py).
A run directory holds config.json, metrics.jsonl, ckpt.pt, results.{md,csv,json},
learning_curve.png, attention.png, attention.json (attention.write_stats) and tensorboard/ (the
training records and evaluations as TensorBoard events; --no-tensorboard: none). Run folders are
claimed exclusively (a second run started in the same second gets NAME-2), every file is written
atomically, and a non-finite loss or gradient norm stops the run after a checkpoint of the state
before that update.

`--task-set halfcheetah` (MaMuJoCo, continuous actions) trains the TD3+BC actor-critic of
stairs_td3bc.make_td3bc_config instead (`--algo updet-bc` for the UPDeT + TD3+BC baseline): one
`stairs_td3bc.td3bc_update` per task per step (critics every update, actor and Polyak targets every second;
--grad-clip and --target-interval do not apply), evaluation of the deterministic actor
(`learners.ActorPolicy`), results as episode returns; its datasets come from tools/hc_behaviour.py, no attention.png.
`--obs-norm` adds TD3+BC's state normalisation (`datasets.obs_stats`; off by default: the paper does not say).
"""
from __future__ import annotations

import argparse
import json
import math
import os
import random
import resource
import shlex
import time
from dataclasses import MISSING, asdict, dataclass, field, fields
from pathlib import Path
from typing import Callable, NoReturn

import numpy as np
import torch
from tqdm import tqdm

import envs
import stairs
from training import algorithms, attention, learners, report
from training.checkpoint import FORMAT, StopRequest, load_checkpoint, migrate, save_checkpoint
from worlds import datasets
from worlds.files import (
    TMP_NAME,
    RunError,
    Stopped,
    atomic_write,
    command_line,
    writable_folder,
)


@dataclass
class Args:
    """Command-line arguments (each field is a flag: `task_set` -> `--task-set`)."""
    task_set: str = field(default="marine_easy", metadata={"help": "task set: " + ", ".join(envs.TASK_SETS)})
    quality: str = field(default="medium", metadata={"help": "dataset quality: " + ", ".join(envs.QUALITIES)})
    algo: str = field(default="stairs", metadata={"help": "stairs, an ablation (stairs.ABLATIONS) or a baseline: "
                                                   + ", ".join(stairs.ALGOS)
                                                   + " (halfcheetah: updet-bc = UPDeT + TD3+BC instead of updet-m), "
                                                   + ", ".join(algorithms.BASELINES) + " (their own modules)"})
    seed: list = field(default_factory=lambda: [0],
                       metadata={"help": "one or more distinct seeds; several give mean +- sample std"})
    steps: int = field(default=30000, metadata={"help": "training steps; one step = one update per training task "
                                                "(paper: 30,000; the public code's total of 30,000 updates "
                                                "= 10,000 here)"})
    env: str = field(default="", metadata={"help": "simulator: smax (default for StarCraft sets), smac (needs "
                                           "StarCraft II), grid (default for cn), mpe (cn in mpe2)"})
    data_dir: str = field(default="data", metadata={"help": "where datasets are cached (generated on first use)"})
    episodes: int = field(default=2000,
                          metadata={"help": "trajectories per task and quality when generating a dataset"})
    out: str = field(default="runs", metadata={"help": "parent folder of run directories"})
    device: str = field(default="auto", metadata={"help": "auto (cuda when available), cpu or cuda"})
    resume: str = field(default="", metadata={"help": "continue a run from its ckpt.pt (exact: same RNG streams)"})
    eval_only: str = field(default="", metadata={"help": "evaluate this checkpoint and print the table; no training"})
    batch_size: int = field(default=32, metadata={"help": "whole episodes per update"})
    window: int = field(default=0, metadata={"help": "train on windows of at most this many steps, one per sampled "
                                             "episode, starting at a multiple of T_H, histories from zero at the "
                                             "window's start (R2D2's zero start state), instead of whole episodes; "
                                             "0 = whole episodes (the paper). For HalfCheetah's 1000-step episodes "
                                             "on a CPU (README)"})
    target_interval: int = field(default=80, metadata={"help": "updates between hard target-network copies"})
    grad_clip: float = field(default=10.0, metadata={"help": "gradient-norm clip"})
    eval_interval: int = field(default=500,
                               metadata={"help": "training steps between evaluations (0: only at the end)"})
    eval_episodes: int = field(default=32, metadata={"help": "greedy episodes per task per evaluation"})
    public_code: bool = field(default=False, metadata={"help": "the authors' public-code options (a)-(f), see "
                                                       "models/stairs_public.py"})
    cfg: list = field(default_factory=list, metadata={"help": "override a field of the model's config "
                                                      "(stairs_public.PublicConfig, stairs_td3bc.TD3BCConfig or a "
                                                      "baseline's), KEY=VALUE (repeatable), e.g. T_H=5"})
    attention_task: str = field(default="", metadata={"help": "task of attention.png (default: first training task "
                                                      "and first unseen task)"})
    threads: int = field(default=1, metadata={"help": "torch threads (0: all cores). 1 is robust: beside one other "
                                              "busy process 2 threads made a 3m update 12x slower; idle, 2 threads "
                                              "gain 1.25-1.4x (tools/bench.py, README Speed)"})
    overlap: bool = field(default=False, metadata={"help": "run the target pass on a second thread during the online "
                                                   "pass (1.27x on 10m-sized batches at --threads 1; slower on "
                                                   "3m-sized ones)"})
    precision: str = field(default="fp32", metadata={"help": "compute precision of the agents: fp32 (paper) or bf16 "
                                                       "(autocast: AMX on recent x86 CPUs, tensor cores on CUDA)"})
    save_interval: int = field(default=250, metadata={"help": "training steps between checkpoints"})
    obs_norm: bool = field(default=False, metadata={"help": "continuous task sets: TD3+BC's state normalisation "
                                                    "(Fujimoto & Gu 2021, sec. 5; the paper does not say): joint "
                                                    "tokens' (qpos, qvel) and the mixer's state to zero mean and unit "
                                                    "std over the source datasets (datasets.obs_stats)"})
    no_tensorboard: bool = field(default=False, metadata={"help": "do not write the TensorBoard event file "
                                                          "(RUN/seed<k>/tensorboard: every training record and "
                                                          "evaluation, the configuration; tensorboard --logdir runs)"})


def at_least(low: int, high: int | None = None) -> tuple[Callable, str]:
    """A LIMITS entry: an integer >= low (and <= high, where a larger value would exhaust the machine)."""
    if high is None:
        return (lambda v: v >= low), f"an integer >= {low}"
    return (lambda v: low <= v <= high), f"an integer in [{low}, {high:,}]"


CORES = os.cpu_count() or 1
# the valid values of every numeric Args field: (test, what the error message says); the upper bounds
# keep a typo from exhausting memory, disk or threads (a dataset of 10**6 episodes, a window longer
# than any episode, more torch threads than cores)
LIMITS = {
    "seed": ((lambda v: 0 <= v < 2**32), "an integer in [0, 2**32 - 1]"),
    "steps": at_least(1, 10**8), "episodes": at_least(1, 10**6), "batch_size": at_least(1, 10**5),
    "target_interval": at_least(1), "eval_episodes": at_least(1, 10**5), "save_interval": at_least(1),
    "window": ((lambda v: 0 <= v <= 10**5), "0 (whole episodes) or a number of steps up to 100,000"),
    "eval_interval": ((lambda v: v >= 0), "an integer >= 0 (0: evaluate at the end only)"),
    "threads": ((lambda v: 0 <= v <= CORES), f"an integer in [0, {CORES}] (0: all cores; this machine has {CORES})"),
    "grad_clip": ((lambda v: 0 < v < math.inf), "a finite number > 0"),
}


def check_value(flag: str, value, limit: tuple[Callable, str]):
    """RunError "--flag value: must be <valid range>" unless `value` passes the limit's test."""
    test, valid = limit
    if not test(value):
        fail(f"{flag} {value}: must be {valid}")


def check_numbers(args: Args):
    """Every numeric field of `args` against LIMITS (a list field, --seed, value by value); a seed given
    twice is refused (two seeds' results would share one folder and the spread would be 0)."""
    for name, limit in LIMITS.items():
        value = getattr(args, name)
        for v in value if isinstance(value, list) else [value]:
            check_value("--" + name.replace("_", "-"), v, limit)
    if len(set(args.seed)) != len(args.seed):
        fail(f"--seed {' '.join(map(str, args.seed))}: a seed is given twice; give each seed once")


def check_paths(args: Args):
    """Before any work, writing nothing: --resume and --eval-only are files, --out and --data-dir are
    not files (train_seeds makes them and tries a write before it loads any data)."""
    for flag, value in (("--resume", args.resume), ("--eval-only", args.eval_only)):
        if value and not Path(value).is_file():
            fail(f"{flag} {value}: no such checkpoint file" + (" (it is a folder)" if Path(value).is_dir() else ""))
    for flag, value in (("--out", args.out), ("--data-dir", args.data_dir)):
        if not args.eval_only and Path(value).exists() and not Path(value).is_dir():
            fail(f"{flag} {value}: is a file, not a folder; choose a folder")


def add_args(p: argparse.ArgumentParser, several=(), skip=()) -> None:
    """One flag per Args field (`task_set` -> `--task-set`); the fields named in `several` take one
    or more values (sweep.py's grid), those in `skip` get no flag."""
    choices = {"task_set": list(envs.TASK_SETS), "quality": list(envs.QUALITIES),
               "algo": list(algorithms.ALGOS),
               "precision": list(stairs.PRECISIONS),
               "env": ["", *envs.env_names()], "device": ["auto", "cpu", "cuda"]}
    for f in fields(Args):
        if f.name in skip:
            continue
        flag = "--" + f.name.replace("_", "-")
        help_ = f.metadata["help"]
        if f.type == "bool":
            p.add_argument(flag, action="store_true", help=help_)
        elif f.name == "seed":
            p.add_argument(flag, type=int, nargs="+", default=[0], help=help_)
        elif f.name == "cfg":
            p.add_argument(flag, action="append", default=[], metavar="KEY=VALUE", help=help_)
        else:
            typ = {"int": int, "float": float, "str": str}[f.type]
            many = dict(nargs="+", default=[f.default]) if f.name in several else dict(default=f.default)
            p.add_argument(flag, type=typ, choices=choices.get(f.name), help=help_, **many)


def parse_args(argv=None) -> Args:
    load_worlds(envs.world_specs(argv))          # first: a world's task sets are --task-set choices
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_args(p)
    p.add_argument("--world", action="append", default=[], metavar="FILE.py|MODULE", help=envs.WORLD_HELP)
    ns = vars(p.parse_args(argv))
    ns.pop("world")                              # loaded above; not a field of a run's Args
    return Args(**ns)


def load_worlds(specs: list[str]):
    """Import the --world files and modules (envs.load_world), before the flags are parsed: their task
    sets become --task-set choices. RunError "--world SPEC: ..." for one that cannot be loaded."""
    for spec in specs:
        try:
            envs.load_world(spec)
        except ValueError as e:
            fail(f"--world {spec}: {e}")


def fail(msg: str) -> NoReturn:
    """Bad input or a run that cannot go on: raise the RunError that the command line prints as one
    `error: msg` line."""
    raise RunError(msg)


# ----------------------------------------------------------------------------------------------
# device and datasets


def pick_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        fail("--device cuda: no CUDA device is available here; valid here: auto, cpu")
    return torch.device(name)


def load_task_data(args: Args, env: str, task_set: envs.TaskSet, device) -> tuple[dict, dict]:
    """Generate (first use) and load the training datasets; returns stores and dataset properties
    (with --obs-norm every store holds normalised observations and the statistics, `store.norm`)."""
    data_dir = Path(args.data_dir)
    writable_folder("--data-dir", data_dir)
    try:
        return datasets.load_stores(task_set, env, args.quality, data_dir, args.episodes, args.obs_norm, device)
    except (ValueError, RuntimeError) as e:  # no dataset and no way to make one (MaMuJoCo, SMAC without SC2),
        fail(str(e))                         # or a file that is not a dataset of the task (worlds/datasets.py names it)


# ----------------------------------------------------------------------------------------------
# evaluation


def evaluate(agent, env: str, task_names, n_episodes: int, seed: int, device, norm: dict | None = None,
             algo: str = "stairs") -> dict:
    """Greedy win rate and return per task (`agent`: the acting network of --algo `algo`: the Q-network,
    a continuous task's actor, which sees observations normalised by `norm`, obs_stats, if given, or a
    baseline's); deterministic for a seed."""
    agent.eval()
    threads = torch.get_num_threads()
    torch.set_num_threads(1)          # small batches; leaves the other core to the simulator
    out = {}
    try:
        for k, name in enumerate(task_names):
            task = envs.get_task(name, env)
            torch.manual_seed(seed + k)
            policy = algorithms.learner_type(task, algo).acting(agent, task, device, norm)
            _, stats = task.rollout(policy, n_episodes, seed=learners.evaluation_seed(seed, k), progress=False)
            out[name] = {"win_rate": float(stats["win_rate"]), "return": float(stats["return"]),
                         "length": float(stats["length"])}
    finally:
        torch.set_num_threads(threads)
        agent.train()
    return out


# ----------------------------------------------------------------------------------------------
# one seed: set up (or restore from a checkpoint), train, finish


CHECKPOINT_KEYS = ("model", "mixer", "config", "args")      # what every checkpoint of train.py holds
RESUME_KEYS = (*CHECKPOINT_KEYS, "update", "order", "rng", "history")   # ... and what a resume reads besides


def checkpoint_args(ckpt: dict, path) -> Args:
    """The Args a checkpoint was made with (fields saved before they existed at their defaults);
    RunError naming any key that Args does not have."""
    unknown = sorted(set(ckpt["args"]) - {f.name for f in fields(Args)})
    if unknown:
        fail(f"{path}: its arguments hold {', '.join(unknown)}, which this train.py does not have; "
             "it comes from another version of the project")
    return Args(**{**field_defaults(Args), **ckpt["args"]})


def field_defaults(cls) -> dict:
    """A dataclass's fields that have a plain default, with it: what a run saved before a field
    existed ran with."""
    return {f.name: f.default for f in fields(cls) if f.default is not MISSING}


SPEED_ONLY = ("threads", "overlap", "device")   # flags that change how fast a run goes, not what it computes
LOGGING_ONLY = ("no_tensorboard",)              # flags that change what a run logs, not what it computes
RESUME_MAY_CHANGE = ("steps", "eval_interval", "save_interval",
                     *SPEED_ONLY, *LOGGING_ONLY)  # a resume's schedule, speed, logs
LOG_EVERY = 20                                  # a training record in metrics.jsonl every LOG_EVERY updates


def comparable(cfg: dict) -> dict:
    """The arguments that must agree to resume a run (`field_defaults` for those saved before they existed);
    those of its schedule and SPEED_ONLY (the overlapped target pass is bit-identical) may differ."""
    return {k: v for k, v in {**field_defaults(Args), **cfg}.items()
            if k not in ("eval_only", "resume", "out", "seed", *RESUME_MAY_CHANGE)}


def differing(a: dict, b: dict) -> list[str]:
    """The keys, sorted, whose values differ between two configurations (a key missing on one side differs)."""
    return sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k))


@dataclass
class Run:
    """One seed's training state (what its checkpoint holds) and where it runs. The checkpoint: the
    learner's entries, "args" (this seed's arguments), "config" (the learner's config), "update" (updates
    done), "order" (this iteration's task order), "rng" (python, numpy, torch and dropout-generator
    states), "history" (the evaluations) and "obs_norm" (obs_stats with --obs-norm, else None): all
    tensors and plain values, for the safe loader."""
    args: Args
    seed: int
    dir: Path
    env: str
    task_set: envs.TaskSet
    stores: dict
    props: dict
    device: torch.device
    learner: learners.QLearner    # or any learner (training/learners.py: the interface)
    np_rng: np.random.Generator
    gen: torch.Generator
    update: int = 0
    order: list = field(default_factory=list)
    history: list = field(default_factory=list)
    board: object = None          # the TensorBoard writer while the loop runs (None: --no-tensorboard)

    @property
    def names(self) -> list[str]:
        return list(self.task_set.train)

    @property
    def total(self) -> int:
        """All updates of the run: the learner's pre-training stage, then --steps over the tasks."""
        return self.learner.pretrain_updates + self.args.steps * len(self.names)

    @property
    def ckpt(self) -> Path:
        return self.dir / "ckpt.pt"

    @property
    def norm(self) -> dict | None:
        return next(iter(self.stores.values())).norm                          # --obs-norm: obs_stats, else None

    def seed_args(self) -> dict:
        return asdict(self.args) | {"seed": self.seed}

    def state(self, keep: bool = False) -> dict:
        """The checkpoint's dict of this moment; `keep`: a copy that later updates leave as it is."""
        rng = {"numpy": self.np_rng.bit_generator.state, "torch": torch.get_rng_state(), "python": random.getstate(),
               "dropout": self.gen.get_state()}
        learner = clone_tree(self.learner.state_dict()) if keep else self.learner.state_dict()
        return {**learner, "format": FORMAT, "args": self.seed_args(), "config": asdict(self.learner.cfg),
                "update": self.update, "order": list(self.order), "rng": rng, "history": list(self.history),
                "obs_norm": self.norm}

    def save(self, state: dict | None = None):
        """Write the checkpoint: this moment's state, or `state` (one kept by `state(keep=True)`)."""
        save_checkpoint(self.ckpt, state if state is not None else self.state())

    def restore(self, ckpt: dict):
        """Continue from a checkpoint of the same configuration (RunError naming what differs)."""
        kind = type(self.learner.cfg)
        saved, cfg = migrate(ckpt, kind)["config"], asdict(self.learner.cfg)
        diff = differing(saved, cfg) + differing(comparable(ckpt["args"]), comparable(self.seed_args()))
        if diff:
            fail(f"--resume {self.args.resume}: checkpoint was made with another configuration "
                 f"(differs in: {', '.join(diff)})")
        try:
            self.learner.load_state_dict(ckpt)
        except KeyError as e:
            fail(f"--resume {self.args.resume}: the checkpoint lacks the learner's entry {e}; it is incomplete")
        self.update, self.order, self.history = ckpt["update"], ckpt["order"], ckpt["history"]
        self.np_rng.bit_generator.state = ckpt["rng"]["numpy"]
        torch.set_rng_state(ckpt["rng"]["torch"]), random.setstate(ckpt["rng"]["python"])
        self.gen.set_state(ckpt["rng"]["dropout"])


def clone_tree(x):
    """A copy of a state dict's tree (dicts, lists, tuples of tensors and plain values) whose tensors are
    clones: later in-place updates of the originals leave it as it is."""
    if isinstance(x, torch.Tensor):
        return x.detach().clone()
    if isinstance(x, dict):
        return type(x)((k, clone_tree(v)) for k, v in x.items())
    if isinstance(x, (list, tuple)):
        return type(x)(clone_tree(v) for v in x)
    return x


def resume_command(args: Args, ckpt: Path) -> str:
    """The command that continues this run from `ckpt`: the flags of `args` that differ from their
    defaults (not --seed and --out: a checkpoint is one seed and knows its run directory), --resume."""
    env = envs.TASK_SETS[args.task_set].env if args.task_set in envs.TASK_SETS else ""
    world = next((spec for spec, made in envs.WORLD_FILES.items() if env in made), None)     # a --world's task set
    words = ["python", "train.py", *(["--world", world] if world else [])]
    for f in fields(Args):
        value, default = getattr(args, f.name), f.default_factory() if f.default is MISSING else f.default
        if f.name in ("seed", "out", "resume", "eval_only") or value == default:
            continue
        flag = "--" + f.name.replace("_", "-")
        if f.name == "cfg":
            words += [w for item in value for w in (flag, item)]
        else:
            words += [flag] if value is True else [flag, str(value)]
    return shlex.join([*words, "--resume", str(ckpt)])


def run_seed(args: Args, seed: int, run_dir: Path, env: str, task_set, stores: dict, props: dict,
             resume: dict | None, device) -> dict:
    """Train one seed on the loaded datasets (from `resume`, a checkpoint dict, if given), evaluate, plot;
    returns its summary (final results, dormant ratio, peak memory)."""
    run = start_run(args, seed, run_dir, env, task_set, stores, props, resume, device)
    train_loop(run)
    return finish_run(run)


def start_run(args: Args, seed: int, run_dir: Path, env: str, task_set, stores: dict, props: dict,
              resume: dict | None, device) -> Run:
    """Seed every RNG, build the learner, restore `resume` if given (a checkpoint past this run's total
    is refused), remove the temporary files of killed writes, write config.json."""
    run_dir.mkdir(parents=True, exist_ok=True)
    remove_orphans(run_dir)
    random.seed(seed), np.random.seed(seed), torch.manual_seed(seed)
    first = next(iter(stores.values())).task
    cfg = algorithms.model_config(args, first)
    learner = algorithms.learner_type(first, args.algo)(cfg, learners.TrainingConfig.of(args), device)
    run = Run(args, seed, run_dir, env, task_set, stores, props, device, learner,
              np.random.default_rng(seed), torch.Generator(device=device).manual_seed(seed))
    if resume is not None:
        run.restore(resume)
        if run.update > run.total:
            fail(f"--steps {args.steps}: the checkpoint has done {run.update} updates, more than the {run.total} "
                 f"of --steps {args.steps}; resume with --steps {resume['args']['steps']} or more")
    atomic_write(run_dir / "config.json", json.dumps(
        {"args": run.seed_args(), "model": asdict(cfg),
         "parameters": learner.parameter_counts(),
         "datasets": props}, indent=2, default=str))
    return run


def remove_orphans(run_dir: Path):
    """Delete the temporary files (checkpoint.atomic_write_with's `.NAME.PID.tmp.SUFFIX`) of writes whose
    process is gone (killed mid-write): they are never results, and nothing else cleans them."""
    for tmp in run_dir.glob(".*.tmp*"):
        m = TMP_NAME.match(tmp.name)
        if not m:
            continue
        try:
            os.kill(int(m["pid"]), 0)                                         # alive: its write is under way
        except ProcessLookupError:
            tmp.unlink(missing_ok=True)
        except PermissionError:
            pass


def train_step(run: Run) -> tuple[str, dict, torch.Tensor | float]:
    """One update: the public code's loop shuffles the training tasks each iteration and updates on
    `batch_size` episodes (or --window windows of them) of each task in turn."""
    args, names = run.args, run.names
    if run.update % len(names) == 0:
        run.order = [names[i] for i in run.np_rng.permutation(len(names))]     # shuffle tasks each iteration
    name = run.order[run.update % len(names)]
    store = run.stores[name]
    ep = run.np_rng.choice(len(store), size=min(args.batch_size, len(store)), replace=False)
    batch = store.batch(ep, store.windows(ep, args.window, run.learner.window_period, run.np_rng), args.window) \
        if args.window else store.batch(ep)
    info, gnorm = run.learner.update(batch, run.gen, run.update)
    run.update += 1
    return name, info, gnorm


def train_loop(run: Run):
    """Update until the run's total: the learner's pre-training stage first (if it has one), then
    --steps, each stage with its progress bar; logging every LOG_EVERY updates, evaluating every
    --eval-interval steps of the main stage and at the end, checkpointing every --save-interval steps
    (in either stage) and at the end. The first Ctrl-C / SIGTERM stops after the current update with a
    checkpoint (Stopped); a second one at once. The log is line-buffered (each record is on disk before
    the next checkpoint), and a resumed run first drops the records after its checkpoint (log_upto), so
    that a run killed without warning (SIGKILL, a lost machine) and resumed logs every record once, as an
    uninterrupted run does."""
    log_upto(run.dir / "metrics.jsonl", run.update)
    log = open(run.dir / "metrics.jsonl", "a", buffering=1)
    run.board = None if run.args.no_tensorboard else open_board(run)
    pre = run.learner.pretrain_updates
    stop = StopRequest()
    try:
        for stage, start, end in (("pretrain", 0, pre), ("train", pre, run.total)):
            if run.update < end:
                train_stage(run, stage, start, end, log, stop)
        run.save()
    except KeyboardInterrupt:                                                  # a second signal, inside an update
        last = (f"resume from the last checkpoint with\n  {resume_command(run.args, run.ckpt)}"
                if run.ckpt.is_file() else "no checkpoint was saved yet")
        print(f"\nsecond signal during update {run.update + 1}: that update is not saved; {last}")
        raise Stopped(stop.code) from None
    finally:
        stop.restore()
        log.close()
        if run.board is not None:
            run.board.close()
            run.board = None


def open_board(run: Run):
    """The run's TensorBoard writer (RUN/seed<k>/tensorboard), with the configuration as text; a resumed
    run drops the events after its checkpoint (purge_step), as log_upto does with metrics.jsonl."""
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:
        fail("TensorBoard logging needs the tensorboard package (pip install tensorboard), or pass --no-tensorboard")
    board = SummaryWriter(str(run.dir / "tensorboard"), purge_step=run.update or None)
    board.add_text("config", "```\n" + json.dumps({"args": run.seed_args(), "model": asdict(run.learner.cfg)},
                                                   indent=2, default=str) + "\n```", run.update)
    return board


def board_scalars(board, prefix: str, values: dict, step: int):
    """Each number of `values` as the scalar PREFIX/KEY at `step` (nothing without a writer)."""
    if board is not None:
        for k, v in values.items():
            if isinstance(v, (int, float)) and not isinstance(v, bool):
                board.add_scalar(f"{prefix}/{k}", v, step)


def log_upto(path: Path, update: int) -> None:
    """Keep the records of metrics.jsonl at `update` or before (the checkpoint being resumed; those
    after it come again), atomically; a line cut short when a process was killed is dropped."""
    if not path.exists():
        return
    keep = []
    for line in path.read_text().splitlines(keepends=True):
        try:
            if line.endswith("\n") and json.loads(line)["update"] <= update:
                keep.append(line)
        except ValueError:
            pass
    atomic_write(path, "".join(keep))


def train_stage(run: Run, stage: str, start: int, end: int, log, stop: StopRequest):
    """Updates `run.update` .. `end` of one stage ("pretrain" or "train", which evaluates and whose
    records carry no stage key) that spans updates `start` .. `end` of the run."""
    bar = tqdm(total=end - start, initial=run.update - start, desc=f"{stage} seed {run.seed}", unit="upd",
               dynamic_ncols=True)
    t_last, u_last = time.perf_counter(), run.update
    eval_every, save_every = run.args.eval_interval * len(run.names), run.args.save_interval * len(run.names)
    try:
        while run.update < end:
            if stop.signum is not None:                                        # between two updates
                run.save()
                print(f"\n{stop.name} at update {run.update}/{run.total}: checkpoint saved to {run.ckpt}; resume with\n"
                      f"  {resume_command(run.args, run.ckpt)}")
                raise Stopped(stop.code)
            before = run.state(keep=True)                                     # the last finite state
            name, info, gnorm = train_step(run)
            bar.update(1)
            bad = non_finite(info, gnorm)
            if bad or run.update % LOG_EVERY == 0 or run.update == end:
                now = time.perf_counter()
                ups = (run.update - u_last) / (now - t_last)
                t_last, u_last = now, run.update
                rec = {**training_record(run.update, stage, name, info, gnorm), "updates_per_s": ups}
                log.write(json.dumps(rec) + "\n")
                board_scalars(run.board, stage, {k: v for k, v in rec.items() if k != "update"}, run.update)
            if bad:
                run.save(before)
                fail(f"update {run.update} (task {name}, {stage} stage): {bad} is not finite; training stopped. "
                     f"{run.ckpt} holds the state before it (update {run.update - 1}); metrics.jsonl has the update's "
                     "record. Check the dataset and the --cfg values (learning rate, loss weights)")
                bar.set_postfix({k: f"{rec[k]:.3f}" for k in ("loss", "td") if k in rec} | {"ups": f"{ups:.2f}"})
            if stage == "train" and ((eval_every and (run.update - start) % eval_every == 0)
                                     or run.update == run.total):
                t_last += evaluate_now(run, bar, log)                          # updates/s excludes evaluation
            if run.update % save_every == 0:
                run.save()
    finally:
        bar.close()


def non_finite(info: dict, gnorm) -> str:
    """"" when an update's loss and gradient norm are finite; else what is not: where the loss is not,
    the first non-finite of the learner's logged terms (in their order, the total "loss" last; a term
    an update does not compute, NaN by design, counts only when the loss itself is not finite), else
    the gradient norm."""
    if "loss" in info and not math.isfinite(float(info["loss"])):
        first = next(k for k in [*(k for k in info if k != "loss"), "loss"] if not math.isfinite(float(info[k])))
        return f"the loss term {first!r} ({float(info[first])})"
    if not math.isfinite(float(gnorm)):
        return f"the gradient norm ({float(gnorm)})"
    return ""


def training_record(update: int, stage: str, task: str, info: dict, gnorm) -> dict:
    """A metrics.jsonl training record without its speed: the update, the stage (a pre-training stage's
    only), the task, the learner's logged terms and the gradient norm."""
    return {"update": update, **({"stage": stage} if stage != "train" else {}), "task": task,
            **{k: float(v) for k, v in info.items()}, "grad_norm": float(gnorm)}


def evaluate_now(run: Run, bar, log) -> float:
    """Evaluate on every task of the set, log and print it; returns the seconds it took."""
    args, ts = run.args, run.task_set
    key, _, scale = run.learner.metric
    t_eval = time.perf_counter()
    res = evaluate(run.learner.policy, run.env, ts.eval, args.eval_episodes, run.seed, run.device, run.norm, args.algo)
    t_eval = time.perf_counter() - t_eval
    eps = args.eval_episodes * len(ts.eval) / t_eval
    run.history.append({"update": run.update, "results": res})
    log.write(json.dumps({"update": run.update, "eval": res, "eval_episodes_per_s": eps}) + "\n")
    src = np.mean([res[n][key] for n in ts.train])
    uns = [res[n][key] for n in ts.eval if n not in ts.train]
    board_scalars(run.board, f"eval/{key}", {"source_avg": scale * src,
                                             **({"unseen_avg": scale * np.mean(uns)} if uns else {}),
                                             **{n: scale * res[n][key] for n in ts.eval}}, run.update)
    board_scalars(run.board, "eval", {"episodes_per_s": eps}, run.update)
    word, pct = ("win", "%") if key == "win_rate" else (key, "")
    bar.write(f"[eval {run.update}/{run.total}] source {word} {scale * src:.1f}{pct}  unseen {word} "
              f"{scale * np.mean(uns) if uns else float('nan'):.1f}{pct}  "
              + " ".join(f"{n}:{scale * res[n][key]:.0f}" for n in ts.eval) + f"  ({eps:.1f} episodes/s)")
    return t_eval


def finish_run(run: Run) -> dict:
    """The seed's summary (final evaluation, dormant ratio, peak memory) and pictures."""
    final = run.history[-1]["results"]
    any_store = next(iter(run.stores.values()))
    extras = {"dormant_ratio": learners.dormant_ratio(run.learner, any_store,
                                                      np.arange(min(learners.DORMANT_EPISODES, len(any_store)))),
              "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}
    extras.update(run.learner.summary(run.stores))      # the learner's own diagnostics of its final networks
    report.plot_learning_curve(run.history, run.task_set, run.dir / "learning_curve.png", run.dir / "metrics.jsonl",
                        run.learner.metric)
    if run.learner.draws_attention:   # attention.json, and attention.png of the first episode of two of its tasks
        out = attention.write_stats(run.dir, run.learner.policy, run.env, run.task_set.eval, run.args.eval_episodes,
                                    run.seed, run.device, pictures=attention_tasks(run.args, run.task_set))
        report.plot_attention(out["pictures"], run.dir / "attention.png")
    atomic_write(run.dir / "summary.json", json.dumps({"results": final, **extras}, indent=2))
    print(f"seed {run.seed}: dormant-neuron ratio (tau=0.05) {extras['dormant_ratio']:.3f}, "
          f"peak RSS {extras['peak_rss_mb']:.0f} MB")
    return {"results": final, **extras}


def attention_tasks(args: Args, task_set) -> list[str]:
    if args.attention_task:
        if args.attention_task not in task_set.eval:
            fail(f"--attention-task {args.attention_task!r} is not in {task_set.name}: {', '.join(task_set.eval)}")
        return [args.attention_task]
    unseen = [n for n in task_set.eval if n not in task_set.train]
    return [task_set.train[0]] + unseen[:1]


# ----------------------------------------------------------------------------------------------
# results table


def behaviour_reference(args: Args, env: str, task_set, props: dict) -> dict:
    """Win rate of the data's behaviour policy: dataset statistics on source tasks, a rollout of the
    same scripted policy on unseen tasks (expert and medium only). MaMuJoCo: the datasets' mean
    return on the source tasks (its behaviour policy is a trained one, not part of a run)."""
    if envs.get_task(task_set.train[0], env).continuous:
        return {n: props[n]["return"] for n in task_set.train if n in props}
    ref = {n: props[n]["win_rate"] for n in task_set.train if n in props}
    if args.quality in ("expert", "medium"):
        for k, name in enumerate(n for n in task_set.eval if n not in ref):
            task = envs.get_task(name, env)
            _, stats = task.rollout(envs.behaviour_policy(task, args.quality, seed=k), args.eval_episodes,
                                    seed=learners.REFERENCE_SEED + k, progress=False)
            ref[name] = float(stats["win_rate"])
    return ref


# ----------------------------------------------------------------------------------------------


def check_args(args: Args) -> tuple[envs.TaskSet, str]:
    """Fail fast (RunError), before any data or training, on a numeric flag out of its range, a quality
    the set's simulator lacks, an --env that cannot run the set, a bad --cfg or --attention-task;
    returns (task set, simulator)."""
    check_numbers(args)
    task_set = envs.TASK_SETS[args.task_set]
    env = args.env or task_set.env
    try:
        first = envs.get_task(task_set.train[0], env)
    except ValueError as e:
        fail(f"--env {env} does not run {task_set.name}: {e}")
    qualities = envs.task_qualities(first)
    if args.quality not in qualities:
        fail(f"--quality {args.quality}: {task_set.name} datasets come in {', '.join(qualities)}")
    algorithms.model_config(args, first)
    attention_tasks(args, task_set)
    return task_set, env


def evaluate_checkpoint(args: Args, device):
    """--eval-only: the checkpoint's acting network on every task of its set; prints the table."""
    ckpt = load_checkpoint(args.eval_only, CHECKPOINT_KEYS)
    saved = checkpoint_args(ckpt, args.eval_only)
    if saved.task_set not in envs.TASK_SETS:
        fail(f"--eval-only {args.eval_only}: its task set {saved.task_set!r} is not known here; pass the --world "
             "that registers it")
    task_set = envs.TASK_SETS[saved.task_set]
    env = args.env or saved.env or task_set.env
    first = envs.get_task(task_set.train[0], env)
    kind = algorithms.learner_type(first, saved.algo)
    learner = kind(algorithms.saved_config(saved, first, ckpt["config"]), learners.TrainingConfig.of(saved), device)
    learner.policy.load_state_dict(ckpt["model"])
    res = evaluate(learner.policy, env, task_set.eval, args.eval_episodes, args.seed[0], device, ckpt.get("obs_norm"),
                   saved.algo)
    md, _ = report.results_table([{"results": res}], task_set, {},
                                 f"{saved.algo} on {task_set.name} ({saved.quality}), {args.eval_only}", kind.metric)
    print(md)


def claim_run_dir(out: Path, name: str) -> Path:
    """A new run folder out/name, created exclusively (two runs started in the same second get
    name and name-2, never one folder)."""
    for k in range(1, 10_000):
        d = out / (name if k == 1 else f"{name}-{k}")
        try:
            d.mkdir(parents=True)
            return d
        except FileExistsError:
            continue
    fail(f"--out {out}: 10,000 run folders named {name}[-k] exist already")


def replace_fields(saved: Args, given: Args) -> Args:
    """The checkpoint's arguments with the command line's schedule and speed flags (what a resume may change)."""
    return Args(**{**asdict(saved), **{k: getattr(given, k) for k in RESUME_MAY_CHANGE}})


def train_seeds(args: Args, device):
    """Train every --seed (or continue --resume's), then the results table over them."""
    task_set, env = check_args(args)
    resume = load_checkpoint(args.resume, RESUME_KEYS) if args.resume else None
    if resume is not None:                       # the checkpoint's own arguments first, before any data
        saved = checkpoint_args(resume, args.resume)
        args.seed = [saved.seed[0] if isinstance(saved.seed, list) else saved.seed]   # a checkpoint is one seed
        diff = differing(comparable(asdict(saved)), comparable(asdict(args)))
        if diff:
            fail(f"--resume {args.resume}: the checkpoint was made with other flags ({', '.join(diff)}); "
                 f"resume it with {resume_command(replace_fields(saved, args), Path(args.resume))}")
        seed_dir = Path(args.resume).resolve().parent
        # files stay in its run folder
        run_root = seed_dir.parent if seed_dir.name == f"seed{args.seed[0]}" else seed_dir
        dirs = {args.seed[0]: seed_dir}
    else:
        writable_folder("--out", Path(args.out))
        run_root = claim_run_dir(Path(args.out),
                                 f"{task_set.name}-{args.quality}-{args.algo}-{time.strftime('%Y%m%d-%H%M%S')}")
        dirs = {s: run_root / f"seed{s}" for s in args.seed}
    stores, props = load_task_data(args, env, task_set, device)                  # once, shared by all seeds
    per_seed = [run_seed(args, s, dirs[s], env, task_set, stores, props, resume, device) for s in args.seed]
    reference = behaviour_reference(args, env, task_set, props)
    title = f"{args.algo} on {task_set.name}, {args.quality} data, {args.steps} steps, seeds {args.seed} ({env})"
    md, rows = report.results_table(per_seed, task_set, reference, title,
                                    algorithms.metric(envs.get_task(task_set.train[0], env)))
    report.write_results(run_root, md, rows,
                         {"args": asdict(args), "dormant_ratio": [r["dormant_ratio"] for r in per_seed]})
    print("\n" + md + f"\n\nrun directory: {run_root}")


def main(argv=None):
    with command_line():
        args = parse_args(argv)
        check_numbers(args)
        check_paths(args)
        if args.threads:
            torch.set_num_threads(args.threads)
        device = pick_device(args.device)
        if args.eval_only:
            evaluate_checkpoint(args, device)
        else:
            train_seeds(args, device)


if __name__ == "__main__":
    main()
