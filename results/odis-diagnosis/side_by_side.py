"""ODIS's skill discovery side by side: the authors' code (LAMDA-RL/ODIS, run from an unpacked copy
outside this project) and this project's models/odis.py, each pre-trained for the same number of updates on
the real SMAC 3m medium file (../shared/data/odis/3m/medium/part_0.h5), then the same diagnostics of
the skill encoder's labels and the decoder's use of its skill on the same fixed episodes.

    git -C /work/.mirror/LAMDA-RL+ODIS/repo archive HEAD src | tar -x -C /tmp/odis-authors
    python results/odis-diagnosis/side_by_side.py authors /tmp/odis-authors/src --updates 200 --seed 0
    python results/odis-diagnosis/side_by_side.py ours . --updates 200 --seed 0

Both: one task (3m), batches of 32 episodes drawn at random, one Adam step (lr 5e-4, grad-norm clip
10) per batch, depth 2 (the STAIRS-Former repository's odis.yaml and this project's trials; --depth 1
is the original repository's), skill_dim 3, beta 0.001, Gumbel-softmax tau 1. The authors' run
needs no StarCraft II: their offline learner imports smac / pysc2 / s2clientprotocol only for names
(map parameters, enums), which stub modules give here; their learner, controller, agent, mixer and
offline buffer run unchanged. Their agent always carries the agent id; ours is run with the trials'
default (off) unless --agent-id.

Diagnostics (odis.skill_diagnostics's definitions) on episodes 0 .. --episodes-1 of the file, over
their real (step, agent) rows (ours: filled[:, :-1] of stairs.Batch; theirs: their learners' mask,
filled less the slot after a terminal step: the same rows): the label shares and their entropy /
log 3; dec_skill_sens, the share of rows where some one-hot skill other than the label gives
another greedy available action of the decoder than the label's; dec_skill_tv, the mean of max_k TV
between the decoder's distributions over available actions given skill k and given the label. Measured at
updates 0 and at every --every updates. Prints one JSON object (and writes it to --out if given).
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
import types

import numpy as np
import torch

HERE = os.path.dirname(os.path.abspath(__file__))
DATA = os.path.join(HERE, "..", "..", "..", "shared", "data", "odis", "3m", "medium", "part_0.h5")


def diagnostics(labels, greedy, probs, real, Z):
    """labels [B, T, N] long, greedy [Z, B, T, N] long, probs [Z, B, T, N, A], real [B, T] bool -> dict."""
    m = real[..., None].expand_as(labels)
    counts = torch.bincount(labels[m], minlength=Z).double()
    shares = counts / counts.sum()
    entropy = float(-torch.xlogy(shares, shares).sum() / math.log(Z))
    at = greedy.gather(0, labels[None]).squeeze(0)
    changed = (greedy != at).any(0)
    p_label = probs.gather(0, labels[None, ..., None].expand(1, *probs.shape[1:]))
    tv = 0.5 * (probs - p_label).abs().sum(-1).max(0).values
    return {"label_share": [round(float(s), 4) for s in shares], "label_entropy": round(entropy, 4),
            "dec_skill_sens": round(float(changed[m].float().mean()), 4), "dec_skill_tv": round(float(tv[m].mean()), 4),
            "rows": int(m.sum())}


# ----------------------------------------------------------------------------------------------
# the authors' code


def stub_starcraft():
    """Modules whose names the authors' decomposer imports (no StarCraft II here)."""
    class Anything(types.ModuleType):
        def __getattr__(self, name):
            if name.startswith("__"):
                raise AttributeError(name)
            return name

    maps = types.ModuleType("smac.env.starcraft2.maps")
    maps.get_map_params = lambda name: {"3m": dict(n_agents=3, n_enemies=3, limit=60, a_race="T", b_race="T",
                                                   unit_type_bits=0, map_type="marines")}[name]
    mae = types.ModuleType("smac.env.multiagentenv")
    mae.MultiAgentEnv = object
    for name in ("smac", "smac.env", "smac.env.starcraft2"):
        sys.modules[name] = types.ModuleType(name)
    sys.modules["smac.env.starcraft2.maps"], sys.modules["smac.env.multiagentenv"] = maps, mae
    for name in ("pysc2", "pysc2.maps", "pysc2.run_configs", "pysc2.lib", "pysc2.lib.protocol", "s2clientprotocol",
                 "s2clientprotocol.common_pb2", "s2clientprotocol.sc2api_pb2", "s2clientprotocol.raw_pb2",
                 "s2clientprotocol.debug_pb2"):
        sys.modules[name] = Anything(name)
    for name, module in list(sys.modules.items()):                             # packages hold their submodules
        if name.startswith(("pysc2.", "s2clientprotocol.")):
            parent, _, child = name.rpartition(".")
            setattr(sys.modules[parent], child, module)


def authors(src: str, a) -> dict:
    stub_starcraft()
    sys.path.insert(0, src)
    import yaml
    from components.offline_buffer import OfflineBufferH5, OfflineSample
    from controllers.multi_task.mt_odis_controller import ODISMAC
    from learners.multi_task.odis_learner import ODISLearner

    cfg = {}
    for f in ("default.yaml", "envs/sc2_offline.yaml", "algs/odis.yaml"):   # later files override, as their main
        with open(os.path.join(src, "config", f)) as fh:
            cfg.update(yaml.safe_load(fh))
    cfg.update(depth=a.depth, device="cpu", use_cuda=False)
    main_args = types.SimpleNamespace(**cfg)
    task_args = types.SimpleNamespace(**{**cfg, "env_args": {**cfg["env_args"], "map_name": "3m"}, "n_agents": 3,
                                         "n_actions": 9})
    scheme = {"obs": {"vshape": 30}, "actions_onehot": {"vshape": (9,)}, "state": {"vshape": 48}}

    class Logger:
        def log_stat(self, key, value, t):
            pass
    mac = ODISMAC(["3m"], {"3m": scheme}, {"3m": task_args}, main_args)
    learner = ODISLearner(mac, Logger(), main_args)
    buf = OfflineBufferH5([[a.data]], offline_data_size=2000, device="cpu", random_sample=False)
    fixed = OfflineSample({k: torch.tensor(v[:a.episodes]) for k, v in buf.data.items()}, a.episodes,
                          int(buf.data["filled"][:a.episodes].sum(1).max()), device="cpu")
    Z = main_args.skill_dim

    @torch.no_grad()
    def measure():
        b = fixed
        T, N = b.max_seq_length, 3
        mac.init_hidden(b.batch_size, "3m")
        labels = torch.stack([mac.forward_skill(b, t=t, task="3m", actions=b["actions"][:, t]).argmax(-1)
                              for t in range(T)], 1)                                # [B, T, N]
        logits = []
        for k in range(Z):
            skill = torch.zeros(b.batch_size, N, Z)
            skill[..., k] = 1
            mac.init_hidden(b.batch_size, "3m")
            logits.append(torch.stack([mac.forward_seq_action(b, skill, t, task="3m")[:, 0] for t in range(T)], 1))
        logits = torch.stack(logits)                                                # [Z, B, T, N, A]
        avail = b["avail_actions"].bool()[None].expand_as(logits)
        greedy = logits.masked_fill(~avail, -float("inf")).argmax(-1)
        probs = logits.masked_fill(~avail, torch.finfo(logits.dtype).min).softmax(-1)
        real = b["filled"][..., 0].bool()                                           # their learners' mask: filled, less
        real[:, 1:] &= ~b["terminated"][:, :-1, 0].bool()                          #   the slot after a terminal step
        return diagnostics(labels, greedy, probs, real, Z)

    rows, t0 = [], time.process_time()
    for u in range(a.updates + 1):
        if u % a.every == 0 or u == a.updates:
            rows.append({"update": u, **measure()})
        if u == a.updates:
            break
        batch = buf.sample(a.batch_size)
        learner.pretrain(batch, u, 0, "3m")                  # loss.backward(), as their train_sequential
        learner.update(pretrain=True)                        # clip, pre-optimiser step, once per round of tasks
    return {"code": "LAMDA-RL/ODIS (authors)", "depth": a.depth, "agent_id": True, "rows": rows,
            "cpu_s_incl_measure": round(time.process_time() - t0, 1)}


# ----------------------------------------------------------------------------------------------
# this project's


def ours(root: str, a) -> dict:
    sys.path.insert(0, os.path.abspath(root))
    import dataclasses

    import envs
    from models import odis
    from training import baselines, learners
    from worlds import datasets

    task = envs.get_task("3m", "smac")
    store = datasets.EpisodeStore(task, datasets.load_dataset(a.data, task), torch.device("cpu"))
    args = types.SimpleNamespace(public_code=False, obs_norm=False, overlap=False, grad_clip=10.0,
                                 target_interval=80, precision="fp32", batch_size=a.batch_size,
                                 cfg=[f"pretrain_steps={a.updates + 1}", f"depth={a.depth}",
                                      f"agent_id={str(a.agent_id).lower()}"])
    cfg = baselines.ODISLearner.config(args, task)
    learner = baselines.ODISLearner(cfg, learners.TrainingConfig.of(args), torch.device("cpu"))
    learner.DIAGNOSE_EVERY = 10 ** 9                                          # measured below, on the fixed episodes
    fixed = store.batch(np.arange(a.episodes))
    rng, gen = np.random.default_rng(a.seed), torch.Generator().manual_seed(a.seed)
    agent = learner.nets["agent"]

    def measure():
        d = {k: float(v) for k, v in odis.skill_diagnostics(agent, fixed, policy=False).items()}
        shares = [round(d.pop(f"label_share{k}"), 4) for k in range(cfg.skill_dim)]
        return {"label_share": shares, **{k: round(v, 4) for k, v in d.items()},
                "rows": int(fixed.filled[:, :-1].sum()) * task.n_agents}

    rows, t0 = [], time.process_time()
    for u in range(a.updates + 1):
        if u % a.every == 0 or u == a.updates:
            rows.append({"update": u, **measure()})
        if u == a.updates:
            break
        learner.update(store.batch(rng.choice(len(store), a.batch_size, replace=False)), gen, u)
    return {"code": "this project's models/odis.py", "depth": a.depth, "agent_id": a.agent_id, "rows": rows,
            "config": {k: v for k, v in dataclasses.asdict(cfg).items()
                       if k in ("skill_dim", "beta", "gumbel_tau", "lr", "state_last_action", "embed_dim")},
            "cpu_s_incl_measure": round(time.process_time() - t0, 1)}


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("which", choices=["authors", "ours"])
    p.add_argument("path", help="the authors' src folder, or this project's root")
    p.add_argument("--updates", type=int, default=200)
    p.add_argument("--every", type=int, default=50)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--depth", type=int, default=2)
    p.add_argument("--agent-id", action="store_true", help="ours: the agent id in the own token (the authors' input)")
    p.add_argument("--episodes", type=int, default=128, help="the fixed episodes 0 .. n-1 the diagnostics read")
    p.add_argument("--batch-size", type=int, default=32)
    p.add_argument("--data", default=DATA)
    p.add_argument("--out", default="")
    a = p.parse_args()
    torch.set_num_threads(1)
    np.random.seed(a.seed), torch.manual_seed(a.seed)
    res = {"command": "python results/odis-diagnosis/side_by_side.py " + " ".join(sys.argv[1:]), "seed": a.seed,
           "updates": a.updates, "data": os.path.relpath(a.data, os.path.join(HERE, "..", "..")),
           "fixed_episodes": a.episodes,
           **(authors(a.path, a) if a.which == "authors" else ours(a.path, a))}
    text = json.dumps(res, indent=1)
    print(text)
    if a.out:
        with open(a.out, "w") as f:
            f.write(text + "\n")


if __name__ == "__main__":
    main()
