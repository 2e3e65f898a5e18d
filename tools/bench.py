"""Benchmarks that print numbers (not tests).

    python -m tools.bench params                       # parameter counts, Marine-Hard-sized (SMAC marine)
    python -m tools.bench speed                        # the speed table (each row a fresh process)
    python -m tools.bench speed --batches 3m --config paper --precision fp32 bf16 --threads 1 2 --busy
    python -m tools.bench scaling                      # cost per update against T and against N = Ke
    python -m tools.bench speed --device cuda          # s/update and peak GPU memory
    python -m tools.bench speed --batches halfcheetah --config paper --window 0 50 --batch-size 1 8 32
    python -m tools.bench speed --batches stalker_zealot --algo stairs updet-m odis hissd --config paper \\
        --precision fp32
    python -m tools.bench markdown results/bench/*.json  # the README's table from saved rows (speed --json)
    python -m tools.bench gpu --threads 4              # the prepared GPU run (about 8 minutes): results/bench/gpu.json

`speed` times the trainer's own update of `--algo` (stairs by default; its learner as train.py
builds it, `algorithms.learner_type`: `learner.update(store.batch(ep), ..)`) on
  * `3m`: the real ODIS file ../shared/data/odis/3m/medium/part_0.h5 (SMAC layout), batch 32;
  * `marine_easy` (or another discrete task set): the trainer's medium datasets of the task set
    (SMAX; generated into --data-dir on first use), its source tasks' batches in turn as the trainer
    draws them (marine_easy: 3m / 5m / 10m);
  * `halfcheetah`: the MaMuJoCo medium datasets in --data-dir (made by tools/hc_behaviour.py; 1000-step
    episodes), the three source partitions in turn, TD3+BC updates (critics every update, the actor
    every second); `--window W` cuts each sampled episode to a window of W steps as train.py --window.
`--batch-size` sets the episodes per update (the trainer's 32 by default). A method with a
pre-training stage (odis) gets one row per stage: the stage's own update (its updates are numbered
from the stage's start, as the trainer numbers them). The baselines have no public-code
configuration: `--config public` makes rows for the STAIRS methods only.
Every row runs in a fresh process (peak RSS is per row: datasets + model + one update's graph);
"busy" rows run one other CPU-bound process for the whole row. Each row records the CPU's model name
and the commit (the table's CPU column; rows saved before that record say "not recorded"): speeds of
two CPU kinds are not comparable. GFLOP/update is counted by torch's
FlopCounterMode on the timed batches; the matmul peak is measured in the row's process at the
model's typical shape ([tokens, 64] x [64, 256]) in the row's precision.

`gpu` is one prepared run on one device (`--device cuda` by default), in one process, written to one
JSON file (`--out`, default results/bench/gpu.json, rewritten atomically after each part, "complete"
true after the last) and printed as a table:
  1. timed cases: the task set's batches (`--task-set`, default marine_easy medium) in the paper
     configuration (fp32, bf16) and the public-code one (fp32), the real 3m file in both in fp32, and
     the authors' own learner on the same 3m batches (3. below). Each case makes `--warmup` untimed
     updates, then `--reps` rounds of `--updates` timed updates, the cases in turn (interleaved, so a
     drift of the machine reaches every case alike); s/update is the median round. Peak GPU memory
     is torch.cuda.max_memory_allocated over a case's rounds (reset per round) on top of what the
     case keeps between updates (its datasets on the device, networks, optimiser state). "GPU busy"
     is the fraction of the wall time in which a kernel or copy runs: the union of the device
     intervals of torch.profiler's CUDA trace of `--updates` updates, over their unprofiled wall time.
  2. the first `--check-updates` losses on the device against the CPU from the same weights and
     batches, with token dropout off for this check (the CPU and CUDA generators draw different
     masks for one seed), relative tolerance CHECK_RTOL;
  3. the authors' code, when a checkout of github.com/Jiwonjeon9603/Stairs-Former is at
     `--authors-code` (default ../Stairs-Former, beside this repository, as ../shared) with what
     their README installs (requirements.txt; SMAC from git with their smac_patch maps, which brings
     pysc2 and s2clientprotocol) and wandb, tensorboardX and munkres, which their modules import
     (StarCraft II itself is not started): their StairsLearner as their baseline_run.py builds it for
     marine-easy-medium, fed the same 3m draws; otherwise the case says why it was skipped;
  4. `python train.py` itself on the device, `--train-updates` updates with one evaluation at the end
     (`--eval-episodes` per task; needs the task set's simulator, e.g. jaxmarl for SMAX): wall time;
  5. the goals for the paper configuration's fp32 marine_easy update on one H100-class GPU: <= 40 ms
     and <= 2 GiB, met or not.
The marine_easy medium datasets must be in --data-dir (generating them takes far longer than the run:
`python envs.py --task-set marine_easy --quality medium` once, then copy or carry data/), the 3m file
at --odis-3m.
Small mode, CPU, about 20 s of CPU time (tests/test_bench.py):
    python -m tools.bench gpu --device cpu --threads 1 --task-set cn --quality expert --episodes 6 --batch-size 2 \
        --warmup 0 --updates 1 --reps 2 --check-updates 2 --train-updates 2 --eval-episodes 1 --out /tmp/gpu.json
"""
from __future__ import annotations

import argparse
import dataclasses
import itertools
import json
import os
import platform
import resource
import subprocess
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import torch
from torch.utils.flop_counter import FlopCounterMode

import envs
import stairs
import train
from models import hissd, odis, stairs_public, stairs_td3bc
from training import algorithms, baselines, learners
from training.checkpoint import git_commit
from worlds import datasets
from worlds.files import RunError, atomic_write

ODIS_3M = Path(__file__).resolve().parents[2] / "shared" / "data" / "odis" / "3m" / "medium" / "part_0.h5"
AUTHORS_CODE = Path(__file__).resolve().parents[2] / "Stairs-Former"    # github.com/Jiwonjeon9603/Stairs-Former
# SMAC marine sizes (docs/environments.md, the SMAC observation layout): own = 4 move feats + health,
# ally/enemy blocks of 5, 6 base actions; state entities: ally (health, cooldown, x, y), enemy (health, x, y)
MARINE = dict(d_own=5, d_oa=5, d_en=5, n_base_actions=6, d_state_ally=4, d_state_en=3)
# the public code's own token adds a 4-bit agent id, the one-hot last non-attack action (6) and an
# "attacked" bit; each enemy token adds "I attacked it last step"; its mixer's ally state entities
# add the one-hot last action (6) and an "attacked" bit
MARINE_PUBLIC = dict(MARINE, d_own=5 + 4 + 6 + 1, d_en=5 + 1, d_state_ally=4 + 6 + 1)


def params():
    print(f"{'configuration':<42}{'agent':>10}{'mixer':>10}{'total':>10}   paper")
    paper = {"stairs": "220,023", "updet-m": "79,095"}
    for algo, public, sizes in [("stairs", False, MARINE), ("stairs", True, MARINE_PUBLIC),
                                ("updet-m", False, MARINE), *[(a, False, MARINE) for a in stairs.ALGOS[1:-1]]]:
        cfg = stairs_public.build_config(algo, public, **sizes)
        a, m = (stairs.count_parameters(stairs_public.build_agent(cfg)),
                stairs.count_parameters(stairs_public.build_mixer(cfg)))
        label = algo + (f" (public-code options, {cfg.mixer})" if public else "")
        ref = ("agent 197,190 + mixer 22,833" if public else paper.get(algo, ""))
        print(f"{label:<42}{a:>10,}{m:>10,}{a + m:>10,}   {ref}")
    # ODIS (models/odis.py) with the authors' inputs (agent id on; models/odis.py appends the action features itself).
    # The reference: the authors' odis_agent.py counted by hand (its transformer layers' q/k/v have no
    # bias: 4 x 192 fewer) and their mixer, whose ally state entities also hold the last action (7 x 64 more)
    cfg = odis.ODISConfig(**MARINE, agent_id=True)
    a, m = stairs.count_parameters(odis.ODISAgent(cfg)), stairs.count_parameters(odis.build_mixer(cfg))
    label = f"odis (the authors' inputs, {cfg.mixer})"
    print(f"{label:<42}{a:>10,}{m:>10,}{a + m:>10,}   agent 215,324 + mixer 22,833")
    learner = baselines.HissdLearner(hissd.HissdConfig(**MARINE), SimpleNamespace(), torch.device("cpu"))
    a, v, m = (stairs.count_parameters(learner.nets[k]) for k in ("agent", "value", "mixer"))
    print(f"{'hissd (agent + value net ' + f'{v:,})':<42}{a + v:>10,}{m:>10,}{a + v + m:>10,}   679,335 "
          "(209,356 of them in modules the authors' code builds and never uses: models/hissd.py)")


# ----------------------------------------------------------------------------------------------
# one row = one process


def synthetic(N: int, Ke: int, lens: np.ndarray, seed: int = 0) -> stairs.Batch:
    """A batch of len(lens) episodes with N agents, N-1 + Ke entity tokens, SMAC marine feature sizes."""
    g = torch.Generator().manual_seed(seed)
    B, A, T1 = len(lens), 6 + Ke, int(lens.max()) + 1
    t = np.arange(T1)[None]
    filled = torch.as_tensor(t < lens[:, None])
    avail = (torch.rand(B, T1, N, A, generator=g) < 0.7) | (torch.arange(A) == 1)   # stop always available
    avail &= torch.as_tensor(t <= lens[:, None])[..., None, None]
    r = lambda *s: torch.randn(*s, generator=g)
    actions = torch.where(avail, torch.rand(B, T1, N, A, generator=g), -1.0).argmax(-1) * filled[..., None]
    return stairs.Batch(r(B, T1, N, 5), r(B, T1, N, N - 1, 5), r(B, T1, N, Ke, 5), r(B, T1, N, 4), r(B, T1, Ke, 3),
                        actions, avail, r(B, T1) * filled, torch.as_tensor(t == lens[:, None] - 1), filled)


def matmul_gflops(precision: str, device) -> float:
    """Matmul throughput at the model's typical shape ([tokens, 64] x [64, 256])."""
    dt = torch.bfloat16 if precision == "bf16" else torch.float32
    a, b = torch.randn(8192, 64, device=device, dtype=dt), torch.randn(64, 256, device=device, dtype=dt)
    for _ in range(5):
        a @ b
    sync(device)
    n, t0 = 200, time.perf_counter()
    for _ in range(n):
        a @ b
    sync(device)
    return 2 * 8192 * 64 * 256 * n / (time.perf_counter() - t0) / 1e9


def sync(device):
    if device.type == "cuda":
        torch.cuda.synchronize()


def load_batches(kind: str, data_dir: str, device, batch_size: int = 32, window: int = 0, period: int = 1,
                 quality: str = "medium", episodes: int = 2000, odis: Path = ODIS_3M, n_draws: int = 64):
    """(first task, a function i -> the i-th batch the way the trainer draws it: `batch_size` episodes,
    with `window` > 0 a window of each starting at a multiple of `period` = T_H, as train.py --window).
    `kind` is "3m" (the ODIS file `odis`) or a task set (its `quality` datasets, generated with
    `episodes` trajectories per task if missing); `n_draws` fixed draws, batch i is draw i % n_draws."""
    rng = np.random.default_rng(0)
    if kind == "3m":
        if not odis.is_file():
            raise SystemExit(f"{odis} not found: the 3m rows need the real ODIS 3m file")
        task = envs.get_task("3m", env="smac")
        stores = [datasets.EpisodeStore(task, datasets.load_dataset(odis, task), device)]
    else:
        args = train.Args(task_set=kind, quality=quality, data_dir=data_dir, episodes=episodes)
        loaded, _ = train.load_task_data(args, envs.TASK_SETS[kind].env, envs.TASK_SETS[kind], device)
        stores = list(loaded.values())                                      # the source tasks in turn
        task = stores[0].task
    draws = []
    for i in range(n_draws):
        store = stores[i % len(stores)]
        ep = rng.choice(len(store), min(batch_size, len(store)), replace=False)
        draws.append((store, ep, store.windows(ep, window, period, rng) if window else None))
    def batch(i):
        store, ep, offset = draws[i % n_draws]
        return store.batch(ep, offset, window)
    batch.episodes = lambda i: draws[i % n_draws][1]                       # draw i's episode indices [B]
    return task, batch


# ----------------------------------------------------------------------------------------------
# the trainer's own pieces this file drives: algorithms.model_config and the learners (QLearner,
# TD3BCLearner) here; datasets.EpisodeStore and train.load_task_data in load_batches; train.main in
# short_training


def make_learner(cfg, args: train.Args, device, task: envs.Task | None = None):
    """The trainer's learner for `cfg` on `task` (`algorithms.learner_type`: the Q-network and mixer with
    Adam, the TD3+BC actor-critic with its two optimisers, or a baseline's own; without a task, the
    Q-learner), its weights drawn from the current torch seed."""
    kind = learners.QLearner if task is None else algorithms.learner_type(task, args.algo)
    return kind(cfg, learners.TrainingConfig.of(args), device)


@dataclasses.dataclass
class Case:
    """One case of a benchmark: train.py's arguments and learner for a configuration, its dropout
    generator, and the batches it draws (`batch(i)`, load_batches)."""
    args: train.Args
    task: envs.Task
    learner: object
    gen: torch.Generator
    batch: object
    first: int = 0                                                           # the trainer's number of update 0

    def update(self, i: int) -> dict:
        """train.py's update number first + i on batch i."""
        info, _ = self.learner.update(self.batch(i), self.gen, self.first + i)
        return info


def make_case(kind: str, args: train.Args, data_dir: str, device, seed: int = 0, n_draws: int = 64,
              odis: Path = ODIS_3M) -> Case:
    """The trainer's state for `args` on `kind`'s batches (load_batches), weights from torch seed
    `seed` (drawn on the CPU, so the same on every device), dropout generator seeded on `device`."""
    T_H = stairs.StairsConfig.T_H                                            # the paper's (no --cfg here)
    task, batch = load_batches(kind, data_dir, device, args.batch_size, args.window, T_H, args.quality,
                               args.episodes, odis, n_draws)
    cfg = algorithms.model_config(args, task)
    torch.manual_seed(seed)
    return Case(args, task, make_learner(cfg, args, device, task),
                torch.Generator(device=device).manual_seed(seed), batch)


def first_task(kind: str) -> envs.Task:
    """The task of `kind`'s first batches (load_batches): 3m on SMAC's layout, or a task set's first source task."""
    return (envs.get_task("3m", "smac") if kind == "3m"
            else envs.get_task(envs.TASK_SETS[kind].train[0], envs.TASK_SETS[kind].env))


def refusal(algo: str, config: str, precision: str, overlap: bool, task: envs.Task) -> str:
    """Why train.py takes no run of these flags on `task` ("" if it takes one): the trainer's own check."""
    args = train.Args(algo=algo, public_code=config == "public", precision=precision, overlap=overlap)
    try:
        algorithms.model_config(args, task)
    except RunError as e:
        return str(e)
    return ""


def stages(algo: str, task: envs.Task) -> list[str]:
    """The training stages of --algo whose update `speed` times: the learner's pre-training stage if it
    has one by default (odis), then the main one."""
    args = train.Args(algo=algo)
    learner = make_learner(algorithms.model_config(args, task), args, torch.device("cpu"), task)
    return ["pretrain", "train"] if learner.pretrain_updates else ["train"]


def cpu_name() -> str:
    """The CPU's model name (/proc/cpuinfo's first "model name"; else what platform knows): speeds of
    different CPU kinds are not comparable, so every row records its own."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def row(kind: str, config: str, precision: str, threads: int, overlap: bool, n_updates: int, data_dir: str,
        device_name: str, batch_size: int = 32, window: int = 0, algo: str = "stairs", stage: str = "train") -> dict:
    torch.set_num_threads(threads)
    device = torch.device(device_name)
    args = train.Args(task_set="marine_easy" if kind == "3m" else kind, algo=algo, precision=precision, overlap=overlap,
                      public_code=config == "public", batch_size=batch_size, window=window)
    case = make_case(kind, args, data_dir, device)
    if stage == "train":                                                     # the main stage's updates
        case.first = case.learner.pretrain_updates
    warm = 3                                                                 # one batch of each task
    for i in range(warm):
        case.update(i)
    sync(device)
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats()
    t0 = time.perf_counter()
    for i in range(warm, warm + n_updates):
        case.update(i)
    sync(device)
    dt = (time.perf_counter() - t0) / n_updates
    plain = dataclasses.replace(args, overlap=False)                        # FlopCounterMode counts this thread only
    counted = dataclasses.replace(case, args=plain,
                                  learner=make_learner(algorithms.model_config(plain, case.task), plain, device,
                                                       case.task)) if overlap else case
    with FlopCounterMode(display=False) as fc:
        for i in range(warm, warm + n_updates):
            counted.update(i)
    flops = fc.get_total_flops() / n_updates
    out = {"batches": kind, "algo": algo, "stage": stage, "config": config, "precision": precision, "threads": threads,
           "overlap": overlap, "device": device_name, "cpu": cpu_name(), "git_commit": git_commit(),
           "batch_size": batch_size, "window": window,
           "s_per_update": dt, "gflop_per_update": flops / 1e9, "matmul_peak_gflops": matmul_gflops(precision, device),
           "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}
    if device.type == "cuda":
        out["peak_gpu_mib"] = torch.cuda.max_memory_allocated() / 2**20
    return out


def run_row(spec: dict, busy: bool) -> dict:
    """Run one row in a fresh process (and, if `busy`, one CPU-bound process beside it)."""
    hog = subprocess.Popen([sys.executable, "-c", "while True: pass"]) if busy else None
    try:
        cmd = [sys.executable, "-m", "tools.bench", "row", json.dumps(spec)]
        res = subprocess.run(cmd, capture_output=True, text=True, cwd=Path(__file__).resolve().parents[1])
    finally:
        if hog is not None:
            hog.kill()
    if res.returncode != 0:
        raise SystemExit(f"row {spec} failed:\n{res.stderr[-3000:]}")
    return {**json.loads(res.stdout.strip().splitlines()[-1]), "busy": busy}


def method(r: dict) -> str:
    """A row's method: --algo, and the stage when it is the pre-training one (rows before --algo: stairs)."""
    return r.get("algo", "stairs") + (" pre-training" if r.get("stage") == "pretrain" else "")


HEADER = (f"{'batches':<16}{'method':<20}{'config':<8}{'prec':<6}{'thr':>4}{'ovl':>4}{'B':>4}{'win':>5}{'load':>6}"
          f"{'s/update':>10}{'upd/s':>8}{'GFLOP/upd':>11}{'% matmul':>10}{'RSS MB':>8}{'GPU MiB':>9}")


def format_row(r: dict) -> str:
    share = 100 * r["gflop_per_update"] / r["s_per_update"] / r["matmul_peak_gflops"]
    return (f"{r['batches']:<16}{method(r):<20}{r['config']:<8}{r['precision']:<6}{r['threads']:>4}"
            f"{'yes' if r.get('overlap') else '':>4}{r.get('batch_size', 32):>4}{r.get('window', 0) or '':>5}"
            f"{'busy' if r['busy'] else 'idle':>6}"
            f"{r['s_per_update']:>10.3f}{1 / r['s_per_update']:>8.2f}{r['gflop_per_update']:>11.1f}{share:>9.1f}%"
            f"{r['peak_rss_mb']:>8.0f}{r.get('peak_gpu_mib', float('nan')):>9.0f}")


def markdown(paths: list[str]):
    """The README's speed table from the JSON files of `speed --json` (the CPU of rows older than its
    record: "not recorded")."""
    print("| batches | method | episodes per update | configuration | precision | threads | overlap | CPU | machine "
          "| s/update | updates/s | GFLOP/update | % of matmul peak | peak RSS (GB) |\n"
          "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for path in paths:
        for r in json.loads(Path(path).read_text()):
            share = 100 * r["gflop_per_update"] / r["s_per_update"] / r["matmul_peak_gflops"]
            episodes = f"{r.get('batch_size', 32)}" + (f" x {r['window']} steps" if r.get("window") else "")
            print(f"| {r['batches']} | {method(r)} | {episodes} | {r['config']} | {r['precision']} | {r['threads']} | "
                  f"{'yes' if r.get('overlap') else ''} | {r.get('cpu', 'not recorded')} | "
                  f"{'one core busy' if r['busy'] else 'idle'} | {r['s_per_update']:.3f} | "
                  f"{1 / r['s_per_update']:.2f} | {r['gflop_per_update']:.1f} | {share:.1f}% | "
                  f"{r['peak_rss_mb'] / 1024:.1f} |")


def speed(a):
    rows = []
    if "halfcheetah" in a.batches and "public" in a.config:
        raise SystemExit("--batches halfcheetah: the continuous model has no public-code configuration; "
                         "use --config paper")
    if "halfcheetah" in a.batches and set(a.algo) & set(algorithms.BASELINES):
        raise SystemExit(f"--batches halfcheetah: {', '.join(algorithms.BASELINES)} are discrete-action methods; "
                         f"halfcheetah takes {', '.join(stairs_td3bc.TD3BC_ALGOS)}")
    grid = itertools.product(a.batches, a.algo, a.config, a.precision, a.threads,
                             [False, True] if a.overlap else [False],
                             a.batch_size, a.window, [False, True] if a.busy else [False])
    specs, skipped = [], []
    for kind, algo, config, precision, threads, overlap, batch_size, window, busy in grid:
        why = refusal(algo, config, precision, overlap, first_task(kind))
        if why:
            skipped.append(f"{algo} {config} {precision}{' overlap' if overlap else ''}: {why}")
            continue
        specs += [dict(kind=kind, algo=algo, stage=stage, config=config, precision=precision, threads=threads,
                       overlap=overlap, n_updates=a.updates, data_dir=a.data_dir, device_name=a.device,
                       batch_size=batch_size, window=window, busy=busy) for stage in stages(algo, first_task(kind))]
    print(f"torch {torch.__version__}, {len(specs)} rows, {a.updates} timed updates each, device {a.device}, "
          f"CPU {cpu_name()}")
    for line in sorted(set(skipped)):
        print(f"no row for {line}")
    print(HEADER)
    for spec in specs:
        busy = spec.pop("busy")
        rows.append(run_row(spec, busy))
        print(format_row(rows[-1]), flush=True)
    if a.json:
        atomic_write(Path(a.json), json.dumps(rows, indent=1))


def scaling(a):
    """s/update (paper configuration, fp32, this process's threads) against episode length T at
    N = Ke = 5, and against N = Ke at T = 30; synthetic batches of 32 equal-length episodes."""
    torch.set_num_threads(a.threads[0])
    print(f"{'N=Ke':>5}{'T':>5}{'tokens L':>9}{'s/update':>10}{'GFLOP/upd':>11}{'ms per 1k token-steps':>23}")
    for N, T in [(5, 10), (5, 20), (5, 40), (5, 80), (3, 30), (5, 30), (10, 30), (20, 30)]:
        b = synthetic(N, N, np.full(32, T))
        cfg = stairs.make_config("stairs", **MARINE)
        torch.manual_seed(0)
        case = Case(train.Args(), None, make_learner(cfg, train.Args(), torch.device("cpu")),
                    torch.Generator().manual_seed(0), lambda i: b)
        case.update(0)
        t0 = time.perf_counter()
        for i in range(a.updates):
            case.update(i + 1)
        dt = (time.perf_counter() - t0) / a.updates
        with FlopCounterMode(display=False) as fc:
            case.update(0)
        L = 2 * N - 1 + 2
        print(f"{N:>5}{T:>5}{L:>9}{dt:>10.3f}{fc.get_total_flops() / 1e9:>11.1f}"
              f"{1e3 * dt / (32 * T * N * L / 1e3):>23.2f}")



# ----------------------------------------------------------------------------------------------
# gpu: one prepared run on one device, one JSON file


GOAL_MS, GOAL_GIB = 40.0, 2.0                         # the goals for a marine_easy update on one H100-class GPU
CHECK_RTOL = 1e-4                                     # losses of the first updates, device against CPU


def gpu_cases(task_set: str) -> list[tuple[str, str, str]]:
    """(batches, configuration, precision) of every timed case: the task set's batches in the paper
    configuration (fp32, bf16) and the public-code one (fp32), the real 3m file in both in fp32."""
    return [(task_set, "paper", "fp32"), (task_set, "paper", "bf16"), (task_set, "public", "fp32"),
            ("3m", "paper", "fp32"), ("3m", "public", "fp32")]


def case_args(a, kind: str, config: str, precision: str, cfg: tuple = ()) -> train.Args:
    return train.Args(task_set=a.task_set if kind == "3m" else kind, quality=a.quality, episodes=a.episodes,
                      data_dir=a.data_dir, precision=precision, public_code=config == "public",
                      batch_size=a.batch_size[0], cfg=list(cfg))


def busy_fraction(case: Case, first: int, n: int, device) -> float | None:
    """The fraction of the wall time of updates first .. first + n - 1 during which a kernel or copy
    runs on the GPU: the union of their device intervals in torch.profiler's trace (CUPTI), over the
    wall time of the same updates run again without the profiler. None on the CPU."""
    if device.type != "cuda":
        return None
    from torch.autograd import DeviceType
    from torch.profiler import ProfilerActivity, profile
    with profile(activities=[ProfilerActivity.CPU, ProfilerActivity.CUDA]) as prof:
        for i in range(first, first + n):
            case.update(i)
        sync(device)
    sync(device)
    t0 = time.perf_counter()
    for i in range(first, first + n):
        case.update(i)
    sync(device)
    wall_us = 1e6 * (time.perf_counter() - t0)
    spans = sorted((e.time_range.start, e.time_range.end) for e in prof.events() if e.device_type == DeviceType.CUDA)
    return union_length(spans) / wall_us if spans else None


def union_length(spans: list[tuple[float, float]]) -> float:
    """Total length covered by sorted (start, end) intervals, overlaps counted once."""
    total, end = 0.0, float("-inf")
    for s, e in spans:
        if e > end:
            total += e - max(s, end)
            end = e
    return total


def time_cases(a, device) -> list[dict]:
    """Every case of gpu_cases on `device`, then the authors' update on the 3m file's batches
    (authors_case): `--warmup` updates, then `--reps` rounds in which each case makes `--updates` timed
    updates in turn (cases interleaved, the same batches every round). Peak GPU memory of a case alone
    = what it keeps between updates (datasets, networks, optimiser state) + the most its timed
    updates allocate on top."""
    odis, cases, out = Path(a.odis_3m), [], []
    specs = [(kind, config, precision, lambda kind=kind, config=config, precision=precision: make_case(
        kind, case_args(a, kind, config, precision), a.data_dir, device, n_draws=60, odis=odis))
        for kind, config, precision in gpu_cases(a.task_set)]
    specs.append(("3m", "authors", "fp32", lambda: authors_case(Path(a.authors_code), device, odis,
                                                                 cases_3m[0].batch.episodes)))
    cases_3m = []
    for kind, config, precision, make in specs:
        rec = {"batches": kind, "config": config, "precision": precision}
        out.append(rec)
        if kind == "3m" and not odis.is_file():
            rec["skipped"] = f"{odis} not found (the real ODIS 3m file; --odis-3m)"
            continue
        before = torch.cuda.memory_allocated() if device.type == "cuda" else 0
        try:
            case = make()
            for i in range(a.warmup):
                case.update(i)
            sync(device)
        except Exception as e:                  # the authors' code may fail in its own way: the run goes on
            if config != "authors":
                raise
            rec["skipped"] = f"the authors' code: {e if isinstance(e, AuthorsCodeAbsent) else repr(e)}"
            continue
        cases_3m += [case] if kind == "3m" else []
        resident = torch.cuda.memory_allocated() - before if device.type == "cuda" else None
        cases.append((case, rec, resident, []))
    first = a.warmup
    for _ in range(a.reps):
        for case, rec, resident, times in cases:
            if device.type == "cuda":
                torch.cuda.reset_peak_memory_stats()
                base = torch.cuda.memory_allocated()
            t0 = time.perf_counter()
            for i in range(first, first + a.updates):
                case.update(i)
            sync(device)
            times.append((time.perf_counter() - t0) / a.updates)
            if device.type == "cuda":
                rec["peak_gpu_gib"] = max(rec.get("peak_gpu_gib", 0.0),
                                          (resident + torch.cuda.max_memory_allocated() - base) / 2**30)
                rec["resident_gpu_gib"] = resident / 2**30
    for case, rec, resident, times in cases:
        med = float(np.median(times))
        rec.update(s_per_update=med, updates_per_s=1 / med, s_per_update_reps=times, ms_per_update=1e3 * med)
        try:
            rec["gpu_busy"] = busy_fraction(case, first, a.updates, device)
        except Exception as e:                  # e.g. no CUPTI for the profiler on this machine
            rec.update(gpu_busy=None, gpu_busy_error=repr(e))
        if device.type != "cuda":
            rec.update(peak_gpu_gib=None, resident_gpu_gib=None)
    return out


# the authors' public code (github.com/Jiwonjeon9603/Stairs-Former, PyMARL): their learner as their
# src/baseline_run.py builds it, their configuration files, their sample type


class AuthorsCodeAbsent(Exception):
    """No usable checkout of the authors' code (missing, or its dependencies are not installed)."""


class AuthorsCase:
    """The authors' StairsLearner on the 3m file: update i samples draw i's episodes (`episodes(i)`,
    ours) from the file held in memory and makes their `learner.train` on it, as their training loop
    does per task (sample, move to the device, train)."""

    def __init__(self, learner, sample_type, data: dict, episodes, device):
        self.learner, self.sample_type, self.data, self.episodes, self.device = \
            learner, sample_type, data, episodes, device

    def update(self, i: int):
        ep = np.sort(self.episodes(i))
        batch = {k: torch.tensor(v[ep]) for k, v in self.data.items()}
        T = int(batch["filled"].sum(1).max())                                # their sampler's max_seq_length
        self.learner.train(self.sample_type(batch, len(ep), T, device=self.device), i, 0, "3m")


def authors_case(root: Path, device, odis: Path, episodes) -> AuthorsCase:
    """The authors' learner for their marine-easy-medium run (configs default, algs/stairs,
    envs/sc2_offline, tasks/marine-easy-medium, merged in their main.py's order) on `device`, fed the
    episodes `episodes(i)` of the 3m file `odis`. Raises AuthorsCodeAbsent with the reason."""
    if not (root / "src" / "baseline_run.py").is_file():
        raise AuthorsCodeAbsent(f"no checkout at {root} (--authors-code)")
    import h5py
    import yaml

    def merge(d: dict, u: dict) -> dict:
        for k, v in u.items():
            d[k] = merge(d.get(k, {}), v) if isinstance(v, dict) else v
        return d
    config = {}
    for part in ("default", "algs/stairs", "envs/sc2_offline", "tasks/marine-easy-medium"):
        merge(config, yaml.safe_load((root / "src" / "config" / f"{part}.yaml").read_text()))
    config.update(use_cuda=device.type == "cuda", device=device.type, use_tensorboard=False,
                  n_tasks=len(config["train_tasks"]))
    ours_envs = sys.modules.pop("envs")                                      # their package `envs` shadows ours
    sys.path.insert(0, str(root / "src"))
    try:
        import baseline_run
        from components.offline_buffer import OfflineSample
        from controllers.multi_task import REGISTRY as macs
        from learners.multi_task import REGISTRY as learners
        from utils.logging import Logger, get_logger
    except ImportError as e:
        raise AuthorsCodeAbsent(f"{root} does not import ({e}); install its requirements.txt") from e
    finally:
        sys.path.remove(str(root / "src"))
        sys.modules["envs"] = ours_envs
    args = SimpleNamespace(**config)
    tasks = sorted(set(args.train_tasks + args.test_tasks))
    logger = Logger(get_logger())
    torch.manual_seed(0)
    task2args, _, buffers, *_ = baseline_run.init_tasks(tasks, args, logger)
    mac = macs[args.mac](train_tasks=tasks, task2scheme={t: buffers[t].scheme for t in tasks}, task2args=task2args,
                         main_args=args)
    their = learners[args.learner](mac, logger, args)
    if device.type == "cuda":
        their.cuda()
    with h5py.File(odis, "r") as f:
        data = {k: f[k][:] for k in f}
    return AuthorsCase(their, OfflineSample, data, episodes, device)


def check_losses(a, device) -> dict:
    """The first `--check-updates` losses of the paper configuration on `device` against the CPU, from
    the same weights on the same batches. Token dropout is off (p_drop=0) for this check only: each
    device draws its masks from its own generator (CPU: Mersenne Twister, CUDA: Philox), so the same
    seed gives different masks. Tolerance: relative CHECK_RTOL per loss. fp32 kernels of the two
    devices sum in different orders (about 1e-6 relative per reduction); Adam's normalised steps carry
    that into the weights, so the gap grows over the updates; 1e-4 leaves room for that over a few
    updates, while a real difference (another mask, a missing term, a lower precision) moves a loss
    by more."""
    args = case_args(a, a.task_set, "paper", "fp32", ("p_drop=0.0",))
    losses = {}
    for dev in dict.fromkeys([torch.device("cpu"), device]):
        case = make_case(a.task_set, args, a.data_dir, dev, n_draws=60)
        losses[dev.type] = [float(case.update(i)["loss"]) for i in range(a.check_updates)]
    cpu, dev = losses["cpu"], losses[device.type]
    rel = [abs(x - y) / max(abs(y), 1e-12) for x, y in zip(dev, cpu)]
    return {"updates": a.check_updates, "cfg": args.cfg, "rtol": CHECK_RTOL, "cpu_losses": cpu,
            "device_losses": dev, "max_rel_diff": max(rel), "match": max(rel) <= CHECK_RTOL}


def short_training(a, device) -> dict:
    """`python train.py` itself on the device: --train-updates updates (rounded up to whole steps),
    one evaluation at the end; wall time of the whole command, its training speed and evaluation time."""
    import tempfile
    n_tasks = len(envs.TASK_SETS[a.task_set].train)
    steps = -(-a.train_updates // n_tasks)
    with tempfile.TemporaryDirectory() as out:
        argv = ["--task-set", a.task_set, "--quality", a.quality, "--episodes", str(a.episodes), "--steps", str(steps),
                "--eval-interval", "0", "--eval-episodes", str(a.eval_episodes), "--batch-size", str(a.batch_size[0]),
                "--device", device.type, "--threads", str(a.threads[0]), "--data-dir", a.data_dir, "--out", out]
        t0 = time.perf_counter()
        train.main(argv)
        wall = time.perf_counter() - t0
        (metrics,) = Path(out).glob("*/seed0/metrics.jsonl")
        recs = [json.loads(line) for line in metrics.read_text().splitlines()]
        summary = json.loads((metrics.parent / "summary.json").read_text())
    ev = [r for r in recs if "eval" in r]
    eval_s = sum(len(r["eval"]) * a.eval_episodes / r["eval_episodes_per_s"] for r in ev)
    return {"command": "python train.py " + " ".join(argv[:-2]), "updates": steps * n_tasks, "wall_s": wall,
            "eval_s": eval_s, "evaluations": len(ev),
            "updates_per_s": float(np.mean([r["updates_per_s"] for r in recs if "updates_per_s" in r])),
            "logged_losses": [r["loss"] for r in recs if "loss" in r], "results": summary["results"]}


def goals(task_set: str, cases: list[dict], device_name: str) -> list[dict]:
    """The goals for the paper configuration's fp32 update on the task set's batches; `applies` says
    whether this run is evidence for them (marine_easy on an H100-class GPU)."""
    (ref,) = [c for c in cases if (c["batches"], c["config"], c["precision"]) == (task_set, "paper", "fp32")]
    applies = task_set == "marine_easy" and any(k in device_name for k in ("H100", "H200", "H800", "GH200"))
    out = [{"goal": f"marine_easy update <= {GOAL_MS:g} ms on one H100-class GPU", "value": ref["ms_per_update"],
            "limit": GOAL_MS, "unit": "ms", "met": ref["ms_per_update"] <= GOAL_MS, "applies": applies}]
    peak = ref["peak_gpu_gib"]
    out.append({"goal": f"marine_easy update <= {GOAL_GIB:g} GiB on one H100-class GPU", "value": peak,
                "limit": GOAL_GIB, "unit": "GiB", "met": None if peak is None else peak <= GOAL_GIB,
                "applies": applies})
    return out


def gpu(a):
    """The prepared device run (module docstring). The JSON file is written after each part, with
    "complete": false until the last: a run stopped by a time limit keeps what it measured."""
    os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")         # a JAX simulator beside torch on one GPU
    device = torch.device(a.device)
    torch.set_num_threads(a.threads[0])
    name = torch.cuda.get_device_name(device) if device.type == "cuda" else f"cpu ({cpu_name()})"
    print(f"device {name}, torch {torch.__version__}, CUDA {torch.version.cuda}; timing the cases", flush=True)
    t0, out = time.perf_counter(), Path(a.out)
    cases = time_cases(a, device)
    res = {"device": name, "device_type": device.type, "torch": torch.__version__, "cuda": torch.version.cuda,
           "git_commit": git_commit(), "threads": a.threads[0], "task_set": a.task_set, "quality": a.quality,
           "batch_size": a.batch_size[0], "warmup": a.warmup, "updates": a.updates, "reps": a.reps,
           "gpu_busy_method": "union of the device intervals of torch.profiler's CUDA trace over unprofiled wall time",
           "peak_gpu_method": "torch.cuda.max_memory_allocated per timed round, reset per round, on top of the "
                              "case's resident memory", "cases": cases, "complete": False,
           "authors_code": {"checkout": a.authors_code,
                            "timed": any(c["config"] == "authors" and "skipped" not in c for c in cases)},
           "goals": goals(a.task_set, [c for c in cases if "skipped" not in c], name)}
    atomic_write(out, json.dumps(res, indent=1))
    print("losses against the CPU", flush=True)
    res["loss_check"] = check_losses(a, device)
    atomic_write(out, json.dumps(res, indent=1))
    print("short training", flush=True)
    try:                                   # its evaluation needs the task set's simulator installed on this machine
        res["training"] = short_training(a, device)
    except (Exception, SystemExit) as e:   # train.py's own clear errors exit; the timings above still get written
        res["training"] = {"failed": repr(e)}
    res.update(wall_s=time.perf_counter() - t0, complete=True)
    atomic_write(out, json.dumps(res, indent=1))
    print_gpu(res)
    print(f"\nwritten to {out}")


def print_gpu(res: dict):
    gib = lambda x: "" if x is None else f"{x:.2f}"
    print(f"\n{res['device']}, torch {res['torch']}, CUDA {res['cuda']}, commit {res['git_commit']}")
    print(f"{'batches':<12}{'config':<8}{'prec':<6}{'ms/update':>10}{'upd/s':>8}{'peak GiB':>10}{'GPU busy':>10}")
    for c in res["cases"]:
        if "skipped" in c:
            print(f"{c['batches']:<12}{c['config']:<8}{c['precision']:<6}  skipped: {c['skipped']}")
            continue
        busy = "" if c["gpu_busy"] is None else f"{100 * c['gpu_busy']:.0f}%"
        print(f"{c['batches']:<12}{c['config']:<8}{c['precision']:<6}{c['ms_per_update']:>10.1f}"
              f"{c['updates_per_s']:>8.2f}{gib(c['peak_gpu_gib']):>10}{busy:>10}")
    chk, tr = res["loss_check"], res["training"]
    print(f"losses of the first {chk['updates']} updates, {res['device_type']} vs cpu: max relative difference "
          f"{chk['max_rel_diff']:.1e} (tolerance {chk['rtol']:g}): {'match' if chk['match'] else 'MISMATCH'}")
    if "failed" in tr:
        print(f"training: FAILED ({tr['failed']})")
    else:
        print(f"training: {tr['updates']} updates + {tr['evaluations']} evaluation in {tr['wall_s']:.0f} s "
              f"({tr['updates_per_s']:.2f} updates/s, evaluation {tr['eval_s']:.0f} s)")
    for g in res["goals"]:
        met = {True: "met", False: "not met", None: "not measured"}[g["met"]]
        value = "n/a" if g["value"] is None else f"{g['value']:.2f} {g['unit']}"
        print(f"goal {g['goal']}: {value}, {met}{'' if g['applies'] else ' (this run is not evidence for it)'}")


if __name__ == "__main__":
    if len(sys.argv) == 3 and sys.argv[1] == "row":                        # internal: one row, JSON out
        print(json.dumps(row(**json.loads(sys.argv[2]))))
        raise SystemExit(0)
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("what", choices=["params", "speed", "scaling", "markdown", "gpu"])
    p.add_argument("files", nargs="*", help="markdown: JSON files written by speed --json")
    p.add_argument("--batches", nargs="+", default=["3m", "marine_easy"], choices=["3m", *envs.TASK_SETS],
                   help="3m (the real ODIS file) or a task set's datasets")
    p.add_argument("--algo", nargs="+", default=["stairs"], choices=list(algorithms.ALGOS), help="the methods timed")
    p.add_argument("--config", nargs="+", default=["paper", "public"], choices=["paper", "public"])
    p.add_argument("--precision", nargs="+", default=list(stairs.PRECISIONS), choices=list(stairs.PRECISIONS))
    p.add_argument("--threads", nargs="+", type=int, default=[2])
    p.add_argument("--busy", action="store_true", help="also run every row with one other CPU-bound process")
    p.add_argument("--overlap", action="store_true", help="also run every row with train.py's --overlap")
    p.add_argument("--batch-size", nargs="+", type=int, default=[32], help="episodes per update")
    p.add_argument("--window", nargs="+", type=int, default=[0], help="steps per episode window (0: whole episodes)")
    p.add_argument("--updates", type=int, default=None,
                   help="timed updates per row (speed: 9, a multiple of 3: 3m / 5m / 10m) or per case and round "
                        "(gpu: 30)")
    p.add_argument("--device", default=None, choices=["cpu", "cuda"], help="speed: cpu by default, gpu: cuda")
    p.add_argument("--data-dir", default="data", help="where the task set's datasets are (generated if missing)")
    p.add_argument("--json", default="", help="also write the rows to this JSON file")
    g = p.add_argument_group("gpu")
    g.add_argument("--task-set", default="marine_easy", choices=list(envs.TASK_SETS),
                   help="the timed and trained task set")
    g.add_argument("--quality", default="medium", choices=list(envs.QUALITIES), help="its datasets' quality")
    g.add_argument("--episodes", type=int, default=2000, help="trajectories per task when a dataset is generated")
    g.add_argument("--warmup", type=int, default=6, help="untimed updates per case first")
    g.add_argument("--reps", type=int, default=3, help="rounds of timed updates, the cases in turn")
    g.add_argument("--check-updates", type=int, default=5, help="updates whose losses are compared with the CPU")
    g.add_argument("--train-updates", type=int, default=600, help="updates of the short training run")
    g.add_argument("--eval-episodes", type=int, default=32, help="its evaluation's episodes per task")
    g.add_argument("--odis-3m", default=str(ODIS_3M), help="the real ODIS 3m medium file")
    g.add_argument("--authors-code", default=str(AUTHORS_CODE), help="a checkout of the authors' public code")
    g.add_argument("--out", default="results/bench/gpu.json", help="the JSON result file")
    a = p.parse_args()
    a.device = a.device or ("cuda" if a.what == "gpu" else "cpu")
    a.updates = a.updates or (30 if a.what == "gpu" else 9)
    if a.what == "gpu":
        for flag in ("updates", "episodes", "reps", "check_updates", "train_updates", "eval_episodes"):
            if getattr(a, flag) < 1:
                p.error(f"--{flag.replace('_', '-')} {getattr(a, flag)}: must be at least 1")
        if a.warmup < 0 or a.batch_size[0] < 1 or a.threads[0] < 1:
            p.error(f"gpu: --warmup must be >= 0 (got {a.warmup}), --batch-size and --threads >= 1 "
                    f"(got {a.batch_size[0]}, {a.threads[0]})")
    if a.device == "cuda" and not torch.cuda.is_available():
        raise SystemExit("--device cuda: no CUDA device is available here")
    {"params": lambda: params(), "speed": lambda: speed(a), "scaling": lambda: scaling(a),
     "markdown": lambda: markdown(a.files), "gpu": lambda: gpu(a)}[a.what]()
