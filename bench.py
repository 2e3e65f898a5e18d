"""Benchmarks that print numbers (not tests).

    python bench.py params                       # parameter counts, Marine-Hard-sized (SMAC marine)
    python bench.py speed                        # the speed table (each row a fresh process)
    python bench.py speed --batches 3m --config paper --precision fp32 bf16 --threads 1 2 --busy
    python bench.py scaling                      # cost per update against T and against N = Ke
    python bench.py speed --device cuda          # s/update and peak GPU memory
    python bench.py speed --batches halfcheetah --config paper --window 0 50 --batch-size 1 8 32
    python bench.py markdown results/bench/*.json  # the README's table from saved rows (speed --json)

`speed` times the trainer's own update, `train.train_update(.., store.batch(ep), ..)`, on
  * `3m`: the real ODIS file ../shared/data/odis/3m/medium/part_0.h5 (SMAC layout), batch 32;
  * `marine_easy`: the trainer's marine_easy medium datasets (SMAX; generated into --data-dir on
    first use), 3m / 5m / 10m batches in turn as the trainer draws them;
  * `halfcheetah`: the MaMuJoCo medium datasets in --data-dir (made by hc_behaviour.py; 1000-step
    episodes), the three source partitions in turn, TD3+BC updates (critics every update, the actor
    every second); `--window W` cuts each sampled episode to a window of W steps as train.py --window.
`--batch-size` sets the episodes per update (the trainer's 32 by default).
Every row runs in a fresh process (peak RSS is per row: datasets + model + one update's graph);
"busy" rows run one other CPU-bound process for the whole row. GFLOP/update is counted by torch's
FlopCounterMode on the timed batches; the matmul peak is measured in the row's process at the
model's typical shape ([tokens, 64] x [64, 256]) in the row's precision.
"""
from __future__ import annotations

import argparse
import dataclasses
import itertools
import json
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import torch
from torch.utils.flop_counter import FlopCounterMode

import datasets
import envs
import stairs
import train

ODIS_3M = Path(__file__).resolve().parent.parent / "shared" / "data" / "odis" / "3m" / "medium" / "part_0.h5"
# SMAC marine sizes (SPEC-NOTES §3): own = 4 move feats + health, ally/enemy blocks of 5, 6 base actions,
# state entities: ally (health, cooldown, x, y), enemy (health, x, y)
MARINE = dict(d_own=5, d_oa=5, d_en=5, n_base_actions=6, d_state_ally=4, d_state_en=3)
# the public code's own token adds a 4-bit agent id, the one-hot last non-attack action (6) and an
# "attacked" bit; each enemy token adds "I attacked it last step" (SPEC-NOTES §3); its mixer's ally
# state entities add the one-hot last action (6) and an "attacked" bit
MARINE_PUBLIC = dict(MARINE, d_own=5 + 4 + 6 + 1, d_en=5 + 1, d_state_ally=4 + 6 + 1)


def params():
    print(f"{'configuration':<42}{'agent':>10}{'mixer':>10}{'total':>10}   paper")
    paper = {"stairs": "220,023", "updet-m": "79,095"}
    for algo, public, sizes in [("stairs", False, MARINE), ("stairs", True, MARINE_PUBLIC),
                                ("updet-m", False, MARINE), *[(a, False, MARINE) for a in stairs.ALGOS[1:-1]]]:
        cfg = stairs.make_config(algo, public, **sizes)
        a, m = stairs.count_parameters(stairs.StairsAgent(cfg)), stairs.count_parameters(stairs.make_mixer(cfg))
        label = algo + (f" (public-code options, {cfg.mixer})" if public else "")
        ref = ("agent 197,190 + mixer 22,833" if public else paper.get(algo, ""))
        print(f"{label:<42}{a:>10,}{m:>10,}{a + m:>10,}   {ref}")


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


def load_batches(kind: str, data_dir: str, device, batch_size: int = 32, window: int = 0, period: int = 1):
    """(first task, a function i -> the i-th batch the way the trainer draws it: `batch_size` episodes,
    with `window` > 0 a window of each starting at a multiple of `period` = T_H, as train.py --window)."""
    rng = np.random.default_rng(0)
    if kind == "3m":
        if not ODIS_3M.is_file():
            raise SystemExit(f"{ODIS_3M} not found: the 3m rows need the real ODIS 3m file")
        task = envs.get_task("3m", env="smac")
        stores = [datasets.EpisodeStore(task, datasets.load_dataset(ODIS_3M, task), device)]
    else:
        args = train.Args(task_set=kind, quality="medium", data_dir=data_dir)
        loaded, _ = train.load_task_data(args, envs.TASK_SETS[kind].env, envs.TASK_SETS[kind], device)
        stores = list(loaded.values())                                      # the source tasks in turn
        task = stores[0].task
    draws = []
    for i in range(64):
        store = stores[i % len(stores)]
        ep = rng.choice(len(store), min(batch_size, len(store)), replace=False)
        draws.append((store, ep, store.windows(ep, window, period, rng) if window else None))
    return task, lambda i: draws[i][0].batch(draws[i][1], draws[i][2], window)


def row(kind: str, config: str, precision: str, threads: int, overlap: bool, n_updates: int, data_dir: str,
        device_name: str, batch_size: int = 32, window: int = 0) -> dict:
    torch.set_num_threads(threads)
    device = torch.device(device_name)
    args = train.Args(task_set="marine_easy" if kind == "3m" else kind, precision=precision, overlap=overlap,
                      public_code=config == "public", batch_size=batch_size, window=window)
    T_H = stairs.StairsConfig.T_H                                            # the paper's (no --cfg here)
    task, batch = load_batches(kind, data_dir, device, batch_size, window, T_H)
    cfg = train.model_config(args, task)
    torch.manual_seed(0)
    nets = train.build_nets(cfg, device)
    if task.continuous:                                                      # TD3+BC: its own two optimisers
        params, opt = None, stairs.td3bc_optimisers(nets)
    else:
        params = [*nets["agent"].parameters(), *nets["mixer"].parameters()]
        opt = torch.optim.Adam(params, lr=cfg.lr)
    gen = torch.Generator(device=device).manual_seed(0)
    warm = 3                                                                 # one batch of each task
    for i in range(warm):
        train.train_update(nets, opt, params, batch(i), gen, i, args)
    sync(device)
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats()
    t0 = time.perf_counter()
    for i in range(warm, warm + n_updates):
        train.train_update(nets, opt, params, batch(i), gen, i, args)
    sync(device)
    dt = (time.perf_counter() - t0) / n_updates
    with FlopCounterMode(display=False) as fc:                              # counts this thread only: no overlap
        for i in range(warm, warm + n_updates):
            train.train_update(nets, opt, params, batch(i), gen, i, dataclasses.replace(args, overlap=False))
    flops = fc.get_total_flops() / n_updates
    out = {"batches": kind, "config": config, "precision": precision, "threads": threads, "overlap": overlap,
           "device": device_name, "batch_size": batch_size, "window": window,
           "s_per_update": dt, "gflop_per_update": flops / 1e9, "matmul_peak_gflops": matmul_gflops(precision, device),
           "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}
    if device.type == "cuda":
        out["peak_gpu_mib"] = torch.cuda.max_memory_allocated() / 2**20
    return out


def run_row(spec: dict, busy: bool) -> dict:
    """Run one row in a fresh process (and, if `busy`, one CPU-bound process beside it)."""
    hog = subprocess.Popen([sys.executable, "-c", "while True: pass"]) if busy else None
    try:
        cmd = [sys.executable, __file__, "row", json.dumps(spec)]
        res = subprocess.run(cmd, capture_output=True, text=True)
    finally:
        if hog is not None:
            hog.kill()
    if res.returncode != 0:
        raise SystemExit(f"row {spec} failed:\n{res.stderr[-3000:]}")
    return {**json.loads(res.stdout.strip().splitlines()[-1]), "busy": busy}


HEADER = (f"{'batches':<12}{'config':<8}{'prec':<6}{'thr':>4}{'ovl':>4}{'B':>4}{'win':>5}{'load':>6}{'s/update':>10}{'upd/s':>8}"
          f"{'GFLOP/upd':>11}{'% matmul':>10}{'RSS MB':>8}{'GPU MiB':>9}")


def format_row(r: dict) -> str:
    share = 100 * r["gflop_per_update"] / r["s_per_update"] / r["matmul_peak_gflops"]
    return (f"{r['batches']:<12}{r['config']:<8}{r['precision']:<6}{r['threads']:>4}{'yes' if r.get('overlap') else '':>4}"
            f"{r.get('batch_size', 32):>4}{r.get('window', 0) or '':>5}"
            f"{'busy' if r['busy'] else 'idle':>6}"
            f"{r['s_per_update']:>10.3f}{1 / r['s_per_update']:>8.2f}{r['gflop_per_update']:>11.1f}{share:>9.1f}%"
            f"{r['peak_rss_mb']:>8.0f}{r.get('peak_gpu_mib', float('nan')):>9.0f}")


def markdown(paths: list[str]):
    """The README's speed table from the JSON files of `speed --json`."""
    print("| batches | episodes per update | configuration | precision | threads | overlap | machine | s/update | updates/s "
          "| GFLOP/update | % of matmul peak | peak RSS (GB) |\n|---|---|---|---|---|---|---|---|---|---|---|---|")
    for path in paths:
        for r in json.loads(Path(path).read_text()):
            share = 100 * r["gflop_per_update"] / r["s_per_update"] / r["matmul_peak_gflops"]
            episodes = f"{r.get('batch_size', 32)}" + (f" x {r['window']} steps" if r.get("window") else "")
            print(f"| {r['batches']} | {episodes} | {r['config']} | {r['precision']} | {r['threads']} | {'yes' if r.get('overlap') else ''} | "
                  f"{'one core busy' if r['busy'] else 'idle'} | {r['s_per_update']:.3f} | {1 / r['s_per_update']:.2f} | "
                  f"{r['gflop_per_update']:.1f} | {share:.1f}% | {r['peak_rss_mb'] / 1024:.1f} |")


def speed(a):
    rows = []
    if "halfcheetah" in a.batches and "public" in a.config:
        raise SystemExit("--batches halfcheetah: the continuous model has no public-code configuration; use --config paper")
    specs = list(itertools.product(a.batches, a.config, a.precision, a.threads, [False, True] if a.overlap else [False],
                                   a.batch_size, a.window, [False, True] if a.busy else [False]))
    print(f"torch {torch.__version__}, {len(specs)} rows, {a.updates} timed updates each, device {a.device}\n{HEADER}")
    for kind, config, precision, threads, overlap, batch_size, window, busy in specs:
        spec = dict(kind=kind, config=config, precision=precision, threads=threads, overlap=overlap, n_updates=a.updates,
                    data_dir=a.data_dir, device_name=a.device, batch_size=batch_size, window=window)
        rows.append(run_row(spec, busy))
        print(format_row(rows[-1]), flush=True)
    if a.json:
        Path(a.json).write_text(json.dumps(rows, indent=1))


def scaling(a):
    """s/update (paper configuration, fp32, this process's threads) against episode length T at
    N = Ke = 5, and against N = Ke at T = 30; synthetic batches of 32 equal-length episodes."""
    torch.set_num_threads(a.threads[0])
    print(f"{'N=Ke':>5}{'T':>5}{'tokens L':>9}{'s/update':>10}{'GFLOP/upd':>11}{'ms per 1k token-steps':>23}")
    for N, T in [(5, 10), (5, 20), (5, 40), (5, 80), (3, 30), (5, 30), (10, 30), (20, 30)]:
        b = synthetic(N, N, np.full(32, T))
        cfg = stairs.make_config("stairs", **MARINE)
        torch.manual_seed(0)
        nets = train.build_nets(cfg, torch.device("cpu"))
        params = [*nets["agent"].parameters(), *nets["mixer"].parameters()]
        opt, gen, args = torch.optim.Adam(params, lr=cfg.lr), torch.Generator().manual_seed(0), train.Args()
        train.train_update(nets, opt, params, b, gen, 0, args)
        t0 = time.perf_counter()
        for i in range(a.updates):
            train.train_update(nets, opt, params, b, gen, i + 1, args)
        dt = (time.perf_counter() - t0) / a.updates
        with FlopCounterMode(display=False) as fc:
            train.train_update(nets, opt, params, b, gen, 0, args)
        L = 2 * N - 1 + 2
        print(f"{N:>5}{T:>5}{L:>9}{dt:>10.3f}{fc.get_total_flops() / 1e9:>11.1f}{1e3 * dt / (32 * T * N * L / 1e3):>23.2f}")


if __name__ == "__main__":
    if len(sys.argv) == 3 and sys.argv[1] == "row":                        # internal: one row, JSON out
        print(json.dumps(row(**json.loads(sys.argv[2]))))
        raise SystemExit(0)
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("what", choices=["params", "speed", "scaling", "markdown"])
    p.add_argument("files", nargs="*", help="markdown: JSON files written by speed --json")
    p.add_argument("--batches", nargs="+", default=["3m", "marine_easy"], choices=["3m", "marine_easy", "halfcheetah"])
    p.add_argument("--config", nargs="+", default=["paper", "public"], choices=["paper", "public"])
    p.add_argument("--precision", nargs="+", default=list(stairs.PRECISIONS), choices=list(stairs.PRECISIONS))
    p.add_argument("--threads", nargs="+", type=int, default=[2])
    p.add_argument("--busy", action="store_true", help="also run every row with one other CPU-bound process")
    p.add_argument("--overlap", action="store_true", help="also run every row with train.py's --overlap")
    p.add_argument("--batch-size", nargs="+", type=int, default=[32], help="episodes per update")
    p.add_argument("--window", nargs="+", type=int, default=[0], help="steps per episode window (0: whole episodes)")
    p.add_argument("--updates", type=int, default=9, help="timed updates per row (a multiple of 3: 3m / 5m / 10m)")
    p.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    p.add_argument("--data-dir", default="data", help="where the marine_easy medium datasets are (generated if missing)")
    p.add_argument("--json", default="", help="also write the rows to this JSON file")
    a = p.parse_args()
    if a.device == "cuda" and not torch.cuda.is_available():
        raise SystemExit("--device cuda: no CUDA device is available here")
    {"params": lambda: params(), "speed": lambda: speed(a), "scaling": lambda: scaling(a),
     "markdown": lambda: markdown(a.files)}[a.what]()
