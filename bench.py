"""Benchmarks that print numbers (not tests).

    python bench.py params       # parameter counts, Marine-Hard-sized (SMAC marine) configurations
    python bench.py speed        # updates/s, peak memory, time per pass, FLOP utilisation
    python bench.py speed --threads 1 --updates 20

Speed is measured on the real ODIS file ../shared/data/odis/3m/medium/part_0.h5 (batch 32 whole
episodes, decoded by the SMAC adapter) and on a synthetic 10m-sized batch (10 agents, 9 + 10
entity tokens, the 3m file's episode lengths), for the paper's configuration and the public code's.
"""
from __future__ import annotations

import argparse
import copy
import resource
import time
from pathlib import Path

import numpy as np
import torch
from torch.utils.flop_counter import FlopCounterMode

import envs
import stairs
import train

ODIS_3M = Path(__file__).resolve().parent.parent / "shared" / "data" / "odis" / "3m" / "medium" / "part_0.h5"
# SMAC marine sizes (SPEC-NOTES §3): own = 4 move feats + health, ally/enemy blocks of 5, 6 base actions,
# state entities: ally (health, cooldown, x, y), enemy (health, x, y)
MARINE = dict(d_own=5, d_oa=5, d_en=5, n_base_actions=6, d_state_ally=4, d_state_en=3)
# the public code's own token adds a 4-bit agent id, the one-hot last non-attack action (6) and an
# "attacked" bit; each enemy token adds "I attacked it last step" (SPEC-NOTES §3); its mixer's ally
# entities add the same last-action one-hot and "attacked" bit (enemy entities: the 3 state features)
MARINE_PUBLIC = dict(MARINE, d_own=5 + 4 + 6 + 1, d_en=5 + 1, d_state_ally=4 + 6 + 1)


def params():
    print(f"{'configuration':<34}{'agent':>10}{'mixer':>10}{'total':>10}   paper")
    paper = {"stairs": "220,023", "updet-m": "79,095"}
    for algo, public, sizes in [("stairs", False, MARINE), ("stairs", True, MARINE_PUBLIC),
                                ("updet-m", False, MARINE), *[(a, False, MARINE) for a in stairs.ALGOS[1:-1]]]:
        cfg = stairs.make_config(algo, public, **sizes)
        a, m = stairs.count_parameters(stairs.StairsAgent(cfg)), stairs.count_parameters(stairs.make_mixer(cfg))
        label = algo + (" (public-code options)" if public else "")
        ref = ("agent 197,190 + mixer 22,833" if public else paper.get(algo, ""))
        print(f"{label:<34}{a:>10,}{m:>10,}{a + m:>10,}   {ref}")


def synthetic_10m(lens: np.ndarray, B: int = 32, seed: int = 0) -> stairs.Batch:
    """A 10m-sized batch (N=10, Ka=9, Ke=10, SMAC marine feature sizes) with given episode lengths."""
    g = torch.Generator().manual_seed(seed)
    N, Ke, A = 10, 10, 6 + 10
    T1 = int(lens.max()) + 1
    filled = torch.as_tensor(np.arange(T1)[None] < lens[:, None])
    terminated = torch.as_tensor(np.arange(T1)[None] == lens[:, None] - 1)
    avail = torch.rand(B, T1, N, A, generator=g) < 0.7
    avail[..., 1] = True
    avail &= torch.as_tensor(np.arange(T1)[None] <= lens[:, None])[..., None, None]
    r = lambda *s: torch.randn(*s, generator=g)
    actions = torch.where(avail, torch.rand(B, T1, N, A, generator=g), -1.0).argmax(-1)
    return stairs.Batch(r(B, T1, N, 5), r(B, T1, N, 9, 5), r(B, T1, N, Ke, 5), r(B, T1, N, 4), r(B, T1, Ke, 3),
                        actions, avail, r(B, T1), terminated, filled)


def matmul_gflops(threads: int) -> float:
    """The CPU's matmul throughput at the model's typical shape ([tokens, 64] x [64, 256])."""
    a, b = torch.randn(8192, 64), torch.randn(64, 256)
    for _ in range(5):
        a @ b
    n, t0 = 100, time.perf_counter()
    for _ in range(n):
        a @ b
    return 2 * 8192 * 64 * 256 * n / (time.perf_counter() - t0) / 1e9


def time_update(cfg, batches, n_updates: int):
    torch.manual_seed(0)
    agent, mixer = stairs.StairsAgent(cfg), stairs.make_mixer(cfg)
    t_agent, t_mixer = copy.deepcopy(agent), copy.deepcopy(mixer)
    for p in [*t_agent.parameters(), *t_mixer.parameters()]:
        p.requires_grad_(False)
    params = [*agent.parameters(), *mixer.parameters()]
    opt = torch.optim.Adam(params, lr=cfg.lr)
    gen = torch.Generator().manual_seed(0)

    def update(b):
        loss, _ = stairs.stairs_loss(agent, mixer, t_agent, t_mixer, b, gen)
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, 10.0)
        opt.step()

    for b in batches[:2]:
        update(b)                                               # warm-up
    t0 = time.perf_counter()
    for i in range(n_updates):
        update(batches[i % len(batches)])
    dt = (time.perf_counter() - t0) / n_updates
    mean_flops = np.mean([_flops(update, b) for b in batches[:n_updates]])
    # time per pass (one batch, averaged): online with dropout, target without autograd, backward
    b = batches[0]
    lens = b.filled.sum(1)
    keep = stairs.token_keep_mask(b.actions.shape, b.oa.shape[-2], b.en.shape[-2], cfg.p_drop, None, gen)
    parts = {}
    for _ in range(3):
        t = time.perf_counter()
        q = stairs.unroll(agent, b.own, b.oa, b.en, lens, keep if cfg.p_drop else None)
        parts.setdefault("online pass", []).append(time.perf_counter() - t)
        t = time.perf_counter()
        with torch.no_grad():
            stairs.unroll(t_agent, b.own, b.oa, b.en, (lens + 1).clamp(max=b.own.shape[1]))
        parts.setdefault("target pass (no autograd)", []).append(time.perf_counter() - t)
        t = time.perf_counter()
        q.sum().backward()
        parts.setdefault("backward of online pass", []).append(time.perf_counter() - t)
    return dt, mean_flops, {k: float(np.median(v)) for k, v in parts.items()}


def _flops(update, b) -> int:
    with FlopCounterMode(display=False) as fc:
        update(b)
    return fc.get_total_flops()


def speed(threads: int, n_updates: int):
    torch.set_num_threads(threads)
    if not ODIS_3M.is_file():
        raise SystemExit(f"{ODIS_3M} not found: the speed benchmark needs the real ODIS 3m file")
    task = envs.get_task("3m", env="smac")
    store = train.EpisodeStore(task, envs.load_dataset(ODIS_3M, task), torch.device("cpu"))
    rng = np.random.default_rng(0)
    eps = [rng.choice(len(store), 32, replace=False) for _ in range(8)]
    b3 = [store.batch(e) for e in eps]
    b10 = [synthetic_10m(store.len[e]) for e in eps]
    peak = matmul_gflops(threads)
    print(f"torch {torch.__version__}, {threads} thread(s); matmul throughput {peak:.0f} GFLOP/s")
    print(f"3m batches: mean padded length {np.mean([b.own.shape[1] for b in b3]):.1f}, "
          f"mean episode length {np.mean([store.len[e].mean() for e in eps]):.1f}")
    print(f"{'batch':<6}{'configuration':<22}{'s/update':>10}{'updates/s':>11}{'GFLOP/upd':>11}{'GFLOP/s':>9}"
          f"{'% matmul':>10}   time per pass (s)")
    for name, batches, sizes in (("3m", b3, train.task_sizes(task)), ("10m", b10, MARINE)):
        for label, cfg in (("paper", stairs.make_config("stairs", **sizes)),
                           ("public-code options", stairs.make_config("stairs", True, **sizes))):
            dt, fl, parts = time_update(cfg, batches, n_updates)
            print(f"{name:<6}{label:<22}{dt:>10.3f}{1 / dt:>11.2f}{fl / 1e9:>11.2f}{fl / dt / 1e9:>9.1f}"
                  f"{100 * fl / dt / 1e9 / peak:>9.1f}%   " + ", ".join(f"{k} {v:.3f}" for k, v in parts.items()))
    print(f"peak RSS {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MB")
    print("anchor (authors' public code, same file/batch/machine): 0.52-0.56 updates/s, 1.5 GB peak RSS")


if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("what", choices=["params", "speed"])
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--updates", type=int, default=10)
    a = p.parse_args()
    params() if a.what == "params" else speed(a.threads, a.updates)
