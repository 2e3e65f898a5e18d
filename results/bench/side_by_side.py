"""Side-by-side timing of one update of two checkouts of this project on identical batches.

    git worktree add ../stairs-old d1cc8cb
    for i in 1 2 3; do for r in ../stairs-old .; do python results/bench/side_by_side.py $r 1 3m; done; done
    python results/bench/side_by_side.py . 1 10m        # synthetic 10m-sized batches

Times stairs_loss + backward + clip + Adam (the same work in both versions) with the given torch
threads, on the real ODIS 3m file (32-episode batches, fixed draws) or on 10-agent synthetic batches.
Set OVERLAP=1 to pass overlap=True (versions that have it). Output: results/bench/side_by_side_*.txt.
"""
import copy
import os
import sys
import time

root, threads, kind = sys.argv[1], int(sys.argv[2]), sys.argv[3]
sys.path.insert(0, os.path.abspath(root))
import importlib  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402

import envs  # noqa: E402
import stairs  # noqa: E402


def found(name: str, *modules: str):
    """`name` from the first of `modules` that has it: the checkouts compared lay the project out
    differently (the episode store and dataset loader moved from train / envs to datasets, then into
    worlds/; the tools into tools/)."""
    for m in modules:
        try:
            return getattr(importlib.import_module(m), name)
        except (ImportError, AttributeError):
            pass
    raise ImportError(f"{name} is in none of {', '.join(modules)} of {root}")



torch.set_num_threads(threads)
g = np.random.default_rng(0)
if kind == "3m":
    task = envs.get_task("3m", env="smac")
    path = os.path.join(os.path.dirname(__file__), "..", "..", "..", "shared", "data", "odis", "3m", "medium",
                        "part_0.h5")
    store = found("EpisodeStore", "worlds.datasets", "datasets", "train")(
        task, found("load_dataset", "worlds.datasets", "datasets", "envs")(path, task), torch.device("cpu"))
    batches = [store.batch(g.choice(len(store), 32, replace=False)) for _ in range(6)]
    sizes = (stairs.TaskSizes.of(task) if hasattr(stairs, "TaskSizes")
             else found("task_sizes", "learners", "train")(task))
else:                                            # 10 agents, 9 + 10 entity tokens, SMAC marine features
    sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", ".."))
    synthetic, sizes = found("synthetic", "tools.bench", "bench"), found("MARINE", "tools.bench", "bench")
    batches = [synthetic(10, 10, g.integers(20, 45, 32), seed=i) for i in range(3)]
cfg = stairs.make_config("stairs", **sizes)
torch.manual_seed(0)
agent = stairs.StairsAgent(cfg)
mixer = stairs.make_mixer(cfg) if hasattr(stairs, "make_mixer") else stairs.QattenMixer(cfg)
t_agent, t_mixer = copy.deepcopy(agent), copy.deepcopy(mixer)
params = [*agent.parameters(), *mixer.parameters()]
opt, gen = torch.optim.Adam(params, lr=cfg.lr), torch.Generator().manual_seed(0)
kw = {"overlap": True} if os.environ.get("OVERLAP") else {}


def update(b):
    loss, _ = stairs.stairs_loss(agent, mixer, t_agent, t_mixer, b, gen, **kw)
    opt.zero_grad()
    loss.backward()
    torch.nn.utils.clip_grad_norm_(params, 10.0)
    opt.step()


update(batches[0])
n = 12 if kind == "3m" else 3
t, c = time.perf_counter(), time.process_time()
for i in range(n):
    update(batches[i % len(batches)])
print(f"{root:<14} {kind} thr={threads}: wall {(time.perf_counter() - t) / n:.3f} s/update, "
      f"cpu {(time.process_time() - c) / n:.3f}")
