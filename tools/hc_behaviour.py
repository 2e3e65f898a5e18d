"""Behaviour data of the MaMuJoCo HalfCheetah task set: a single-agent TD3 (Fujimoto et al. 2018)
on Gymnasium's HalfCheetah-v5, its "medium" checkpoint, and trajectories of that policy recorded
through every partition's local observations.

The paper (appendix "MaMuJoCo", table "Properties of offline datasets on 'HalfCheetah'") collects 100
medium trajectories per source task with HAPPO, one policy per partition (returns 5043 / 5074 / 4077).
Here one single-agent policy drives the robot and its trajectories are cut into each partition's
observations (`mamujoco.MamujocoTask.record`), so every partition sees the same robot behaviour; the
policy is the same multi-agent policy for any partition (each agent applies its joints' entries).
"Medium": the checkpoint whose evaluation return is closest to half of the best evaluation return
of the run; its actions get Gaussian exploration noise (std `--noise`, 0.1) while recording, so the
100 episodes differ (seed per episode).

    python -m tools.hc_behaviour train --steps 1000000 --out runs/hc-td3        # hours on a CPU: not run here
    python -m tools.hc_behaviour record --policy runs/hc-td3 --data-dir data      # 100 trajectories per source task

TD3's published settings: MLPs 256-256, Adam 3e-4, batch 256, gamma 0.99, Polyak 0.005, target
smoothing 0.2 clipped at 0.5 (`stairs_td3bc.smoothing_noise`), actor every 2 updates, exploration noise
0.1, the first 25,000 steps random. Checkpoints and datasets are written atomically (training/checkpoint.py).
"""
from __future__ import annotations

import argparse
import json
import types
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
from tqdm import tqdm

import envs
from models import stairs_td3bc
from training.checkpoint import load_checkpoint, save_checkpoint
from worlds import datasets, mamujoco
from worlds.files import RunError, atomic_write, command_line

OBS, ACT = 17, 6                       # HalfCheetah-v5 observation and action sizes
TD3 = types.SimpleNamespace(policy_noise=0.2, noise_clip=0.5)   # what stairs_td3bc.smoothing_noise reads


def mlp(d_in: int, d_out: int, hidden: int = 256) -> nn.Sequential:
    return nn.Sequential(nn.Linear(d_in, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(),
                         nn.Linear(hidden, d_out))


class Actor(nn.Module):
    """pi(s) = tanh(MLP(s)) in [-1, 1]^6 (HalfCheetah's action bounds)."""
    def __init__(self):
        super().__init__()
        self.net = mlp(OBS, ACT)

    def forward(self, s):
        return torch.tanh(self.net(s))

    @torch.no_grad()
    def act(self, s: np.ndarray) -> np.ndarray:
        return self(torch.as_tensor(s, dtype=torch.float32)).numpy()


class TwinCritic(nn.Module):
    """Q_1(s, a), Q_2(s, a): two MLPs on [s, a]."""
    def __init__(self):
        super().__init__()
        self.q1, self.q2 = mlp(OBS + ACT, 1), mlp(OBS + ACT, 1)

    def forward(self, s, a):
        x = torch.cat([s, a], -1)
        return self.q1(x).squeeze(-1), self.q2(x).squeeze(-1)


def make_env(episode_steps: int = 1000):
    import gymnasium as gym
    return gym.make("HalfCheetah-v5", max_episode_steps=episode_steps)


def td3_update(nets: dict, opts: dict, batch, it: int, gen: torch.Generator, gamma: float = 0.99) -> None:
    """One TD3 update on (s, a, r, s', not_done) [M, ...] tensors; the actor and the targets every 2nd."""
    s, a, r, s2, not_done = batch
    with torch.no_grad():
        a2 = (nets["target_actor"](s2) + stairs_td3bc.smoothing_noise(a.shape, TD3, gen)).clamp(-1, 1)
        y = r + gamma * not_done * torch.minimum(*nets["target_critic"](s2, a2))
    q1, q2 = nets["critic"](s, a)
    opts["critic"].zero_grad()
    (F.mse_loss(q1, y) + F.mse_loss(q2, y)).backward()
    opts["critic"].step()
    if it % 2 == 1:
        opts["actor"].zero_grad()
        (-nets["critic"](s, nets["actor"](s))[0].mean()).backward()
        opts["actor"].step()
        for name in ("actor", "critic"):
            stairs_td3bc.polyak_update(nets[f"target_{name}"], nets[name], 0.005)


def evaluate(actor: Actor, episodes: int, seed: int, episode_steps: int) -> float:
    """Mean return of the deterministic policy over `episodes` episodes."""
    env, total = make_env(episode_steps), 0.0
    for e in range(episodes):
        s, _ = env.reset(seed=seed + e)
        done = False
        while not done:
            s, r, term, trunc, _ = env.step(actor.act(s))
            total, done = total + r, term or trunc
    env.close()
    return total / episodes


def train(out: Path, steps: int, seed: int = 0, start_steps: int = 25_000, eval_every: int = 5_000,
          eval_episodes: int = 5, batch_size: int = 256, episode_steps: int = 1000, progress: bool = True) -> list:
    """Train TD3 for `steps` environment steps; every `eval_every` steps save `ckpt_<step>.pt` (actor)
    and append its evaluation return to `evals.json`. Returns the evaluations [(step, return, file)]."""
    torch.manual_seed(seed)
    rng, gen = np.random.default_rng(seed), torch.Generator().manual_seed(seed)
    nets = {"actor": Actor(), "critic": TwinCritic()}
    for name in ("actor", "critic"):
        nets[f"target_{name}"] = type(nets[name])().requires_grad_(False)
        nets[f"target_{name}"].load_state_dict(nets[name].state_dict())
    opts = {k: torch.optim.Adam(nets[k].parameters(), 3e-4) for k in ("actor", "critic")}
    buf = {k: np.zeros((steps, d), np.float32) for k, d in (("s", OBS), ("a", ACT), ("s2", OBS))}
    buf.update(r=np.zeros(steps, np.float32), not_done=np.zeros(steps, np.float32))
    env, evals = make_env(episode_steps), []
    s, _ = env.reset(seed=seed)
    for t in tqdm(range(steps), desc="TD3 HalfCheetah", disable=not progress):
        a = (rng.uniform(-1, 1, ACT) if t < start_steps
             else np.clip(nets["actor"].act(s) + rng.normal(0, 0.1, ACT), -1, 1))
        s2, r, term, trunc, _ = env.step(a)
        for k, v in (("s", s), ("a", a), ("s2", s2), ("r", r), ("not_done", not term)):
            buf[k][t] = v
        s = env.reset()[0] if term or trunc else s2
        if t >= start_steps:
            idx = rng.integers(0, t + 1, batch_size)
            td3_update(nets, opts, [torch.as_tensor(buf[k][idx]) for k in ("s", "a", "r", "s2", "not_done")], t, gen)
        if (t + 1) % eval_every == 0:
            ret = evaluate(nets["actor"], eval_episodes, 10_000 + seed, episode_steps)
            name = f"ckpt_{t + 1}.pt"
            save_checkpoint(out / name, nets["actor"].state_dict())
            evals.append((t + 1, ret, name))
            atomic_write(out / "evals.json", json.dumps(evals))
    env.close()
    return evals


def medium_checkpoint(policy_dir: Path) -> tuple[Path, float, float]:
    """The checkpoint whose evaluation return is closest to half of the run's best: (file, its return, best)."""
    path = policy_dir / "evals.json"
    if not path.is_file():
        raise RunError(f"{path} does not exist: --policy takes the folder that "
                       "`python -m tools.hc_behaviour train --out` wrote")
    evals = json.loads(path.read_text())
    if not evals:
        raise RunError(f"{path} lists no checkpoint")
    best = max(ret for _, ret, _ in evals)
    _, ret, name = min(evals, key=lambda e: abs(e[1] - best / 2))
    return policy_dir / name, ret, best


def rollouts(actor: Actor, n_episodes: int, seed: int, noise: float = 0.1, episode_steps: int = 1000,
             progress: bool = True):
    """Episodes of the policy with Gaussian action noise, for `MamujocoTask.record`: states [E, T1, 17]
    (slot len: the observation after the last step), actions [E, T1, 6], rewards [E, T1], lengths [E]."""
    env, rng = make_env(episode_steps), np.random.default_rng(seed)
    T1 = episode_steps + 1
    S, A, R = np.zeros((n_episodes, T1, OBS)), np.zeros((n_episodes, T1, ACT)), np.zeros((n_episodes, T1))
    lens = np.zeros(n_episodes, np.int64)
    for e in tqdm(range(n_episodes), desc="recording", disable=not progress):
        S[e, 0], _ = env.reset(seed=seed + e)
        for t in range(episode_steps):
            A[e, t] = np.clip(actor.act(S[e, t]) + rng.normal(0, noise, ACT), -1, 1)
            S[e, t + 1], R[e, t], term, trunc, _ = env.step(A[e, t])
            if term or trunc:
                break
        lens[e] = t + 1
    env.close()
    return S, A, R, lens


def record(policy_dir: Path, data_dir: Path, n_episodes: int = 100, seed: int = 0, noise: float = 0.1,
           episode_steps: int = 1000, tasks=None, progress: bool = True) -> list[Path]:
    """Record `n_episodes` trajectories of the medium checkpoint once and write them through every
    task's partition (default: the halfcheetah source tasks) as `<data_dir>/mamujoco/<task>/medium/part_0.h5`."""
    ckpt, ret, best = medium_checkpoint(policy_dir)
    actor = Actor()
    actor.load_state_dict(load_checkpoint(ckpt))
    S, A, R, lens = rollouts(actor, n_episodes, seed, noise, episode_steps, progress)
    tag = f"td3 {ckpt.name} (eval return {ret:.1f}, best {best:.1f}), noise {noise}"
    paths = []
    for name in tasks or envs.TASK_SETS["halfcheetah"].train:
        task = envs.get_task(name, "mamujoco")
        path = datasets.dataset_path(data_dir, name, "medium", "mamujoco")
        datasets.save_dataset(path, task.record(S, A, R, lens), {
            "task": name, "env": "mamujoco", "quality": "medium", "seed": seed, "behaviour": tag,
            "partition": mamujoco.partition_tag(task)}, keys=task.data_keys)
        paths.append(path)
    return paths


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)
    t = sub.add_parser("train", help="train the single-agent TD3 behaviour policy")
    t.add_argument("--out", type=Path, required=True)
    t.add_argument("--steps", type=int, default=1_000_000)
    t.add_argument("--start-steps", type=int, default=25_000)
    t.add_argument("--eval-every", type=int, default=5_000)
    t.add_argument("--eval-episodes", type=int, default=5)
    r = sub.add_parser("record", help="record medium trajectories through every source partition")
    r.add_argument("--policy", type=Path, required=True, help="the folder `train` wrote")
    r.add_argument("--data-dir", type=Path, default=Path("data"))
    r.add_argument("--episodes", type=int, default=100)
    r.add_argument("--noise", type=float, default=0.1)
    for q in (t, r):
        q.add_argument("--seed", type=int, default=0)
        q.add_argument("--episode-steps", type=int, default=1000, help="HalfCheetah's 1000; less only for tests")
        q.add_argument("--threads", type=int, default=1)
    args = p.parse_args(argv)
    with command_line():
        run(args)


def run(args: argparse.Namespace) -> None:
    """The command line's work: `train` or `record`."""
    torch.set_num_threads(args.threads)
    if args.cmd == "train":
        if not 0 < args.eval_every <= args.steps:
            raise RunError(f"--eval-every {args.eval_every}: must be an integer in [1, --steps={args.steps}]")
        for step, ret, name in train(args.out, args.steps, args.seed, args.start_steps, args.eval_every,
                                     args.eval_episodes, episode_steps=args.episode_steps):
            print(f"step {step:>8}  eval return {ret:9.1f}  {name}")
    else:
        paths = record(args.policy, args.data_dir, args.episodes, args.seed, args.noise, args.episode_steps)
        for path in paths:
            data = datasets.load_dataset(path, envs.get_task(path.parts[-3], "mamujoco"))
            props = datasets.dataset_properties(data)
            print(f"{path}: {props['trajectories']} trajectories, mean return {props['return']:.1f}, "
                  f"length {props['length']:.0f}")


if __name__ == "__main__":
    main()
