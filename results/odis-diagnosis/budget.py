"""How ODIS's skills form with the pre-training budget: one trial's skill-discovery stage, run by the
trainer's own step (train.train_step: the same task order, batches and Gumbel draws as a trial of
that seed), with odis.skill_diagnostics of the networks on fixed batches (the first --episodes
episodes of each training task) after each budget of --at.

    python results/odis-diagnosis/budget.py --task-set marine_easy --seed 0 --at 0 200 500 1000 \\
        --out results/odis-diagnosis/budget.json

The stage's first u updates do not depend on the stage's length (pretrain_steps), so one run of
max(--at) updates gives the state of every shorter budget: the trial with `--cfg pretrain_steps=u`
has these networks when its main stage starts. Each checkpoint row: per task the label shares over
the Z skills, label_entropy (/ log Z), dec_skill_sens, dec_skill_tv (definitions: odis.skill_diagnostics),
and the CPU seconds of the updates so far (diagnostics excluded), measured with --threads 1.
"""
from __future__ import annotations

import argparse
import json
import resource
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))
import train  # noqa: E402
from models import odis  # noqa: E402


def by_action(agent, b, n_base: int) -> dict:
    """What the labels split: over the real rows of batch b, for each kind of data action (base action
    k, an attack; and rows with one available action, i.e. dead agents) its share of the rows and the
    label shares among its rows."""
    with torch.no_grad():
        labels = odis.skill_labels(agent, b)[:, :-1]                            # [B, T, N]
    real = b.filled[:, :-1, None].expand_as(labels)
    a, one = b.actions[:, :-1], b.avail[:, :-1].sum(-1) == 1
    kinds = {**{f"action{k}": (a == k) & ~one for k in range(n_base)}, "attack": (a >= n_base) & ~one,
             "one_available_action": one}
    out = {}
    for name, sel in kinds.items():
        sel = sel & real
        if sel.any():
            shares = torch.bincount(labels[sel], minlength=agent.cfg.skill_dim).float() / sel.sum()
            out[name] = {"rows": round(float(sel.sum() / real.sum()), 4),
                         "label_share": [round(float(x), 4) for x in shares]}
    return out


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--task-set", default="marine_easy")
    p.add_argument("--quality", default="medium")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--at", type=int, nargs="+", default=[0, 200, 500, 1000])
    p.add_argument("--episodes", type=int, default=32)
    p.add_argument("--data-dir", default=str(ROOT / "data"))
    p.add_argument("--by-action", action="store_true", help="also the label shares by the kind of the data's action")
    p.add_argument("--out", default="")
    a = p.parse_args()
    at = sorted(set(a.at))
    argv = ["--task-set", a.task_set, "--quality", a.quality, "--algo", "odis", "--seed", str(a.seed),
            "--cfg", f"pretrain_steps={max(at)}", "--threads", "1", "--data-dir", a.data_dir]
    args = train.parse_args(argv)
    torch.set_num_threads(1)
    task_set, env = train.check_args(args)
    device = torch.device("cpu")
    stores, props = train.load_task_data(args, env, task_set, device)
    fixed = {name: s.batch(np.arange(min(a.episodes, len(s)))) for name, s in stores.items()}
    rows = []
    with tempfile.TemporaryDirectory() as out:
        run = train.start_run(args, a.seed, Path(out) / "seed", env, task_set, stores, props, None, device)
        run.learner.DIAGNOSE_EVERY = 10 ** 9                                   # measured below, on the fixed batches
        agent, cpu = run.learner.nets["agent"], 0.0
        for u in at:
            t0 = time.process_time()
            while run.update < u:
                train.train_step(run)
            cpu += time.process_time() - t0
            per_task = {}
            for name, b in fixed.items():
                d = {k: float(v) for k, v in odis.skill_diagnostics(agent, b, policy=False).items()}
                per_task[name] = {"label_share": [round(d.pop(f"label_share{k}"), 4)
                                                  for k in range(agent.cfg.skill_dim)],
                                  **{k: round(v, 4) for k, v in d.items()}}
                if a.by_action:
                    per_task[name]["by_action"] = by_action(agent, b, agent.cfg.n_base_actions)
            mean = {k: round(float(np.mean([t[k] for t in per_task.values()])), 4)
                    for k in ("label_entropy", "dec_skill_sens", "dec_skill_tv")}
            rows.append({"pretrain_updates": u, "cpu_s": round(cpu, 1), "mean_over_tasks": mean, "tasks": per_task})
            print(json.dumps(rows[-1]), flush=True)
    res = {"command": "python results/odis-diagnosis/budget.py " + " ".join(sys.argv[1:]),
           "trainer_args": " ".join(argv[:-2]), "datasets": props, "fixed_episodes": a.episodes,
           "authors_pretrain_steps": 15000, "rows": rows,
           "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)}
    if a.out:
        Path(a.out).write_text(json.dumps(res, indent=1) + "\n")


if __name__ == "__main__":
    main()
