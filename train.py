"""Multi-task offline training and evaluation of STAIRS-Former (and its ablations / UPDeT-m).

    python train.py --task-set marine_easy                 # paper budget, SMAX, medium data
    python train.py --task-set marine_easy --quality expert --steps 100 --eval-interval 50   # quick run, ~15 min
    python train.py --eval-only runs/<run>/seed0/ckpt.pt   # evaluate a checkpoint

The loop is the public code's (SPEC-NOTES §2): every iteration shuffles the training tasks and
makes one Adam update per task on 32 whole episodes of that task (gradient-norm clip 10, hard
target copy every `target_interval` updates). Missing datasets are generated through `envs.py`.
Evaluation is greedy with unavailable actions masked, on every seen and unseen task of the set.
One torch thread by default (`--threads`; see bench.py for why), fp32 by default (`--precision bf16`
runs the agents under bf16 autocast; mixers and losses stay fp32).
Ctrl-C or SIGTERM (kill, a SLURM time limit) stops after the current update with a checkpoint and
prints the command that resumes it exactly (exit status 128 + signal number: 130, 143).
A run directory holds config.json, metrics.jsonl, ckpt.pt, results.{md,csv,json},
learning_curve.png and attention.png.

`--task-set halfcheetah` (MaMuJoCo, continuous actions) trains the TD3+BC actor-critic of
stairs.make_td3bc_config instead (`--algo updet-bc` for the UPDeT + TD3+BC baseline): one
`stairs.td3bc_update` per task per step (critics every update, actor and Polyak targets every second;
--grad-clip and --target-interval do not apply), evaluation of the deterministic actor
(`ActorPolicy`), results as episode returns; its datasets come from hc_behaviour.py, no attention.png.
`--obs-norm` adds TD3+BC's state normalisation (`obs_stats`; off by default: the paper does not say).
"""
from __future__ import annotations

import argparse
import copy
import json
import os
import random
import resource
import shlex
import signal
import sys
import threading
import time
from dataclasses import MISSING, asdict, dataclass, field, fields
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

import envs
import report
import stairs


@dataclass
class Args:
    """Command-line arguments (each field is a flag: `task_set` -> `--task-set`)."""
    task_set: str = field(default="marine_easy", metadata={"help": "task set: " + ", ".join(envs.TASK_SETS)})
    quality: str = field(default="medium", metadata={"help": "dataset quality: " + ", ".join(envs.QUALITIES)})
    algo: str = field(default="stairs", metadata={"help": "stairs, a Table-4 ablation or the baseline: " + ", ".join(stairs.ALGOS)
                                                   + " (halfcheetah: updet-bc = UPDeT + TD3+BC instead of updet-m)"})
    seed: list = field(default_factory=lambda: [0], metadata={"help": "one or more seeds; several give mean +- std"})
    steps: int = field(default=30000, metadata={"help": "training steps; one step = one update per training task "
                                                "(paper: 30,000; the public code's total of 30,000 updates = 10,000 here)"})
    env: str = field(default="", metadata={"help": "simulator: smax (default for StarCraft sets), smac (needs StarCraft II), grid (default for cn), mpe (cn in mpe2)"})
    data_dir: str = field(default="data", metadata={"help": "where datasets are cached (generated on first use)"})
    episodes: int = field(default=2000, metadata={"help": "trajectories per task and quality when generating a dataset"})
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
    eval_interval: int = field(default=500, metadata={"help": "training steps between evaluations (0: only at the end)"})
    eval_episodes: int = field(default=32, metadata={"help": "greedy episodes per task per evaluation"})
    public_code: bool = field(default=False, metadata={"help": "the authors' public-code options (a)-(f), see stairs.py"})
    cfg: list = field(default_factory=list, metadata={"help": "override a StairsConfig field, KEY=VALUE (repeatable), e.g. T_H=5"})
    attention_task: str = field(default="", metadata={"help": "task of attention.png (default: first training task and first unseen task)"})
    threads: int = field(default=1, metadata={"help": "torch threads (0: all cores). 1 is robust: beside one other busy process "
                                                  "2 threads made a 3m update 12x slower; idle, 2 threads gain 1.25-1.4x "
                                                  "(bench.py, README Speed)"})
    overlap: bool = field(default=False, metadata={"help": "run the target pass on a second thread during the online pass "
                                                     "(1.27x on 10m-sized batches at --threads 1; slower on 3m-sized ones)"})
    precision: str = field(default="fp32", metadata={"help": "compute precision of the agents: fp32 (paper) or bf16 "
                                                       "(autocast: AMX on recent x86 CPUs, tensor cores on CUDA)"})
    save_interval: int = field(default=250, metadata={"help": "training steps between checkpoints"})
    obs_norm: bool = field(default=False, metadata={"help": "continuous task sets: TD3+BC's state normalisation "
                                                    "(Fujimoto & Gu 2021, sec. 5; the paper does not say): joint tokens' "
                                                    "(qpos, qvel) and the mixer's state to zero mean and unit std over "
                                                    "the source datasets (obs_stats)"})


def add_args(p: argparse.ArgumentParser, several=(), skip=()) -> None:
    """One flag per Args field (`task_set` -> `--task-set`); the fields named in `several` take one
    or more values (sweep.py's grid), those in `skip` get no flag."""
    choices = {"task_set": list(envs.TASK_SETS), "quality": list(envs.QUALITIES),
               "algo": list(stairs.ALL_ALGOS),
               "precision": list(stairs.PRECISIONS),
               "env": ["", *envs.ENVS], "device": ["auto", "cpu", "cuda"]}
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
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_args(p)
    return Args(**vars(p.parse_args(argv)))


def fail(msg: str):
    print(f"error: {msg}", file=sys.stderr)
    raise SystemExit(2)


# ----------------------------------------------------------------------------------------------
# configuration


def parse_overrides(items: list[str]) -> dict:
    """KEY=VALUE strings -> typed StairsConfig overrides; unknown keys name the valid ones."""
    valid = {f.name: f for f in fields(stairs.StairsConfig)}
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or key not in valid:
            fail(f"--cfg {item!r}: expected KEY=VALUE with KEY one of {', '.join(valid)}")
        default = stairs.StairsConfig.__dataclass_fields__[key].default
        try:
            if isinstance(default, bool):
                if value.lower() not in ("true", "false", "1", "0"):
                    raise ValueError
                out[key] = value.lower() in ("true", "1")
            elif isinstance(default, tuple):
                out[key] = tuple(int(v) for v in value.split(","))
            else:
                out[key] = type(default)(value) if default is not None else value
        except ValueError:
            fail(f"--cfg {item!r}: cannot read {value!r} as {type(default).__name__}")
    return out


def task_sizes(task: envs.Task) -> dict:
    """The StairsConfig fields a task set fixes: token and state-entity feature sizes, action layout."""
    return dict(d_own=task.d_own, d_oa=task.d_oa, d_en=task.d_en, n_base_actions=task.n_base_actions,
                entity_actions=task.entity_actions, d_state_ally=task.d_state_ally, d_state_en=task.d_state_en)


def model_config(args: Args, task: envs.Task) -> stairs.StairsConfig:
    """The model of --algo for the task set: the discrete Q-network, or for a continuous task
    (MaMuJoCo) the TD3+BC actor-critic of stairs.make_td3bc_config."""
    try:
        if task.continuous:
            if args.public_code:
                fail("--public-code: the authors' public code has no MaMuJoCo model (stairs.py docstring)")
            return stairs.make_td3bc_config(args.algo, d_state_ally=task.d_state_ally, d_state_en=task.d_state_en,
                                            **parse_overrides(args.cfg))
        return stairs.make_config(args.algo, args.public_code, **task_sizes(task), **parse_overrides(args.cfg))
    except ValueError as e:
        fail(str(e))


def pick_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        fail("--device cuda: no CUDA device is available here; valid here: auto, cpu")
    return torch.device(name)


# ----------------------------------------------------------------------------------------------
# data: episodes stored packed (no padding), batches padded to the longest sampled episode


class EpisodeStore:
    """All episodes of one task's dataset, packed row-wise: episode e owns rows
    start[e] .. start[e] + len[e] (its len[e] real steps and the bootstrap step). A continuous task's
    (MaMuJoCo) store has float actions, no available actions, and gives stairs.JointBatch batches."""

    def __init__(self, task: envs.Task, data: dict, device, norm: dict | None = None):
        self.task, self.device, self.norm = task, device, norm
        self.len = envs.episode_lengths(data)                                     # [E] transitions
        keep = data["filled"][..., 0].astype(bool)                                 # [E, T1] slots 0..len
        self.start = np.concatenate([[0], np.cumsum(self.len + 1)[:-1]])
        t = lambda x, dt: torch.as_tensor(np.ascontiguousarray(x[keep]), dtype=dt, device=device)
        self.obs = t(data["obs"], torch.float32)                                  # [S, N, obs_dim]
        self.state = t(data["state"], torch.float32)                              # [S, state_dim]
        if task.continuous:
            self.actions, self.avail = t(data["actions"], torch.float32), None     # [S, N, Ko]
        else:
            self.actions = t(data["actions"][..., 0], torch.long)                 # [S, N]
            self.avail = t(data["avail_actions"], torch.bool)                     # [S, N, A]
        self.reward = t(data["reward"][..., 0], torch.float32)                    # [S]
        self.terminated = t(data["terminated"][..., 0], torch.bool)               # [S]
        if norm is not None:
            self.obs, self.state = normalise_obs(self.obs, norm), normalise_state(self.state, norm)

    def __len__(self):
        return len(self.len)

    def windows(self, ep: np.ndarray, window: int, period: int, rng: np.random.Generator) -> np.ndarray:
        """One window start per episode for `batch(ep, offset, window)`: uniform over the multiples of
        `period` (T_H) before the episode's end, so the T_H-periodic history updates (eq. 4) fall on
        the same steps of the episode as in a whole-episode batch. [B] long."""
        if window <= 0 or period <= 0:
            raise ValueError(f"window and period must be positive, got window={window}, period={period}")
        n_starts = -(-self.len[ep] // period)                                      # ceil(len / T_H) >= 1
        return period * (rng.random(len(ep)) * n_starts).astype(np.int64)

    def batch(self, ep: np.ndarray, offset: np.ndarray | None = None, window: int = 0) -> stairs.Batch | stairs.JointBatch:
        """Episodes `ep` padded to the longest; with `offset` [B] and `window`, only steps offset[b] ..
        offset[b] + window - 1 of each (and the slot after them for the TD bootstrap), as a batch whose
        step 0 is the window's first step."""
        lens, start = self.len[ep], self.start[ep]
        if offset is not None:
            if window <= 0 or offset.shape != lens.shape or (offset < 0).any() or (offset >= np.maximum(lens, 1)).any():
                raise ValueError(f"offset must be [B={len(ep)}] steps inside the episodes and window positive, "
                                 f"got offset {offset.tolist()}, window {window}, lengths {lens.tolist()}")
            lens, start = np.minimum(window, lens - offset), start + offset   # the window's transitions
        T1 = int(lens.max()) + 1
        t = np.arange(T1)[None, :]
        flat = torch.as_tensor(start[:, None] + np.minimum(t, lens[:, None]), device=self.device)  # [B, T1]
        stored = torch.as_tensor(t <= lens[:, None], device=self.device)         # [B, T1] slot holds data
        filled = torch.as_tensor(t < lens[:, None], device=self.device)          # [B, T1] real step
        if self.task.continuous:
            own, other = self.task.split_obs(self.obs[flat])                      # [B, T1, N, Ko | Kx, 2]
            ally, joints = self.task.split_state(self.state[flat])                # [B, T1, N, d_sa], [B, T1, Ke, d_se]
            mask = lambda m: torch.as_tensor(m, device=self.device).expand(len(ep), *m.shape)  # [N, K] -> [B, N, K]
            return stairs.JointBatch(own, other, mask(self.task.own_mask), mask(self.task.other_mask), ally, joints,
                                     self.actions[flat] * filled[..., None, None], self.reward[flat] * filled,
                                     self.terminated[flat] & filled, filled, stored)
        own, oa, en = self.task.split_obs(self.obs[flat])                         # [B, T1, N, ...]
        ally, enemy = self.task.split_state(self.state[flat])                     # [B, T1, N, d_sa], [B, T1, Ke, d_se]
        return stairs.Batch(own, oa, en, ally, enemy, self.actions[flat] * filled[..., None],
                            self.avail[flat] & stored[..., None, None], self.reward[flat] * filled,
                            self.terminated[flat] & filled, filled)


def obs_stats(task: envs.Task, datas: list[dict]) -> dict:
    """TD3+BC's normalisation statistics of a continuous task set over its source datasets' real
    steps: "token" [2, 2] = mean and std of a joint's (qpos, qvel), pooled over the six joints (one
    pair for every joint, so a normalised token is still the same function of its joint whatever the
    partition: the model's equivariance over joints holds); "state" [2, state_dim] = mean and std of
    each state feature (the mixer's input). Stds get + 1e-3, as in TD3+BC."""
    steps = [d["filled"][..., 0].astype(bool) for d in datas]
    state = np.concatenate([d["state"][keep] for d, keep in zip(datas, steps)])  # [S, state_dim]
    _, ent = task.split_state(state)                                           # [S, 9, 2]: 6 joints, then the root
    joints = ent[:, :len(envs.HC_JOINTS)].reshape(-1, 2)                       # [S * 6, 2]
    pair = lambda x: torch.tensor(np.stack([x.mean(0), x.std(0) + 1e-3]), dtype=torch.float32)
    return {"token": pair(joints), "state": pair(state)}


def normalise_obs(obs: torch.Tensor, norm: dict) -> torch.Tensor:
    """obs [..., obs_dim] of a MaMuJoCo agent, (qpos, qvel) pairs token after token (envs' layout),
    each pair scaled by norm["token"]. Padded slots become non-zero; split_obs zeroes them again."""
    mean, std = norm["token"].to(obs.device)                                    # [2], [2]
    pairs = obs.unflatten(-1, (-1, 2))                                         # [..., obs_dim] -> [..., obs_dim / 2, 2]
    return ((pairs - mean) / std).flatten(-2)                                  # -> [..., obs_dim]


def normalise_state(state: torch.Tensor, norm: dict) -> torch.Tensor:
    mean, std = norm["state"].to(state.device)                                  # [state_dim] each
    return (state - mean) / std


def load_task_data(args: Args, env: str, task_set: envs.TaskSet, device) -> tuple[dict, dict]:
    """Generate (first use) and load the training datasets; returns stores and dataset properties
    (with --obs-norm every store holds normalised observations and the statistics, `store.norm`)."""
    data_dir = Path(args.data_dir)
    try:
        data_dir.mkdir(parents=True, exist_ok=True)
        probe = data_dir / ".write-test"
        probe.write_text("ok")
        probe.unlink()
    except OSError as e:
        fail(f"--data-dir {data_dir}: cannot write there ({e.strerror}); choose a writable folder")
    datas, props = {}, {}
    for name in task_set.train:
        task = envs.get_task(name, env)
        try:
            path = envs.ensure_dataset(data_dir, task, args.quality, n_episodes=args.episodes, seed=0)
        except ValueError as e:                                 # MaMuJoCo: no dataset and no scripted policy
            fail(str(e))
        datas[name] = envs.load_dataset(path, task)
        props[name] = envs.dataset_properties(datas[name], envs.dataset_wins(path, task, datas[name]))
    norm = obs_stats(envs.get_task(task_set.train[0], env), list(datas.values())) if args.obs_norm else None
    stores = {name: EpisodeStore(envs.get_task(name, env), data, device, norm) for name, data in datas.items()}
    return stores, props


# ----------------------------------------------------------------------------------------------
# evaluation


class GreedyPolicy:
    """The trained agent as an envs.Policy: greedy over available actions, histories carried."""

    def __init__(self, agent: stairs.StairsAgent, task: envs.Task, device, record_attn: bool = False):
        self.agent, self.task, self.device = agent, task, device
        self.record_attn, self.attn = record_attn, []

    def reset(self, n_envs: int):
        self.h_L, self.h_H = self.agent.initial_history(n_envs * self.task.n_agents, self.device)
        self.attn = []

    @torch.no_grad()
    def act(self, obs, state, avail, t, active):
        E, N = obs.shape[:2]
        x = torch.as_tensor(obs, device=self.device).reshape(E * N, -1)          # [E, N, obs] -> [E*N, obs]
        own, oa, en = self.task.split_obs(x)                                      # envs' token layout
        out = self.agent(own, oa, en, self.h_L, self.h_H, t, want_attn=self.record_attn)
        self.h_L, self.h_H = out.h_L, out.h_H
        if self.record_attn and active[0]:
            self.attn.append(out.attn[-1].view(E, N, *out.attn[-1].shape[1:])[0, 0, 0].cpu())  # env 0, agent 0, head 0
        mask = torch.as_tensor(avail, device=self.device).reshape(E * N, -1).bool()
        _, a = stairs.masked_max(out.q, mask)
        return a.view(E, N).cpu().numpy()                                          # [E*N] -> [E, N]


class ActorPolicy:
    """A JointNet actor as an envs.Policy of a continuous task: one action per own joint (padded slots
    0, padded tokens masked), histories carried; the online counterpart of stairs.joint_unroll."""

    def __init__(self, actor: stairs.JointNet, task: envs.Task, device, norm: dict | None = None):
        self.actor, self.task, self.device, self.norm = actor, task, device, norm
        pad = np.concatenate([task.own_mask, task.other_mask], -1)                # [N, Ko + Kx]
        self.keep, self.own_mask = (torch.as_tensor(m, device=device) for m in (pad, task.own_mask))

    def reset(self, n_envs: int):
        self.h_L, self.h_H = self.actor.initial_history(n_envs * self.task.n_agents, self.device)

    @torch.no_grad()
    def act(self, obs, state, avail, t, active):
        E, N = obs.shape[:2]
        x = torch.as_tensor(obs, device=self.device)                              # [E, N, obs_dim]
        own, other = self.task.split_obs(x if self.norm is None else normalise_obs(x, self.norm))  # [E, N, Ko | Kx, 2]
        out = self.actor(own.flatten(0, 1), other.flatten(0, 1), self.h_L, self.h_H, t,   # [E*N, K, 2]
                         self.keep.repeat(E, 1))
        self.h_L, self.h_H = out.h_L, out.h_H
        return (out.q.view(E, N, -1) * self.own_mask).cpu().numpy()                # [E*N, Ko] -> [E, N, Ko]


def evaluate(agent, env: str, task_names, n_episodes: int, seed: int, device, norm: dict | None = None) -> dict:
    """Greedy win rate and return per task (`agent`: the Q-network, or a continuous task's actor,
    which sees observations normalised by `norm`, obs_stats, if given); deterministic for a seed."""
    agent.eval()
    threads = torch.get_num_threads()
    torch.set_num_threads(1)          # small batches; leaves the other core to the simulator
    out = {}
    try:
        for k, name in enumerate(task_names):
            task = envs.get_task(name, env)
            torch.manual_seed(seed + k)
            policy = ActorPolicy(agent, task, device, norm) if task.continuous else GreedyPolicy(agent, task, device)
            _, stats = task.rollout(policy, n_episodes, seed=seed * 1000 + k, progress=False)
            out[name] = {"win_rate": float(stats["win_rate"]), "return": float(stats["return"]),
                         "length": float(stats["length"])}
    finally:
        torch.set_num_threads(threads)
        agent.train()
    return out


# ----------------------------------------------------------------------------------------------
# training state, checkpoints


def rng_state(np_rng, gen):
    return {"numpy": np_rng.bit_generator.state, "torch": torch.get_rng_state(), "python": random.getstate(),
            "dropout": gen.get_state()}


def field_defaults(cls) -> dict:
    """A dataclass's fields that have a plain default, with it: what a run saved before a field
    existed ran with."""
    return {f.name: f.default for f in fields(cls) if f.default is not MISSING}


def comparable(cfg: dict) -> dict:
    """The arguments that must agree to resume a run (`field_defaults` for those saved before they existed)."""
    return {k: v for k, v in {**field_defaults(Args), **cfg}.items() if k not in ("steps", "eval_only", "resume", "out", "eval_interval",
                                                                      "save_interval", "threads", "device", "seed")}


def save_checkpoint(path: Path, nets, opt, args: dict, cfg, update, order, np_rng, gen, history, norm=None):
    """The run's state; a continuous model's (TD3+BC) keeps all its networks under "nets", its actor
    also as "model" (what --eval-only reads), its two optimisers under "optimizer" and, with
    --obs-norm, the statistics its actor needs (obs_stats) under "obs_norm"."""
    tmp = path.with_suffix(".tmp")
    if cfg.action_space == "continuous":
        weights = {"model": nets["actor"].state_dict(), "mixer": nets["mixer"].state_dict(), "nets": nets.state_dict(),
                   "optimizer": {k: o.state_dict() for k, o in opt.items()}, "obs_norm": norm}
    else:
        weights = {"model": nets["agent"].state_dict(), "mixer": nets["mixer"].state_dict(),
                   "target_model": nets["target_agent"].state_dict(),
                   "target_mixer": nets["target_mixer"].state_dict(), "optimizer": opt.state_dict()}
    try:
        torch.save({**weights, "args": args, "config": asdict(cfg), "update": update, "order": order,
                    "rng": rng_state(np_rng, gen), "history": history}, tmp)
    except BaseException:                                                          # also a second Ctrl-C / SIGTERM
        tmp.unlink(missing_ok=True)
        raise
    os.replace(tmp, path)                                                          # never a half-written checkpoint


def resume_command(args: Args, ckpt: Path) -> str:
    """The command that continues this run from `ckpt`: the flags of `args` that differ from their
    defaults (not --seed and --out: a checkpoint is one seed and knows its run directory), --resume."""
    words = ["python", "train.py"]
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


class StopRequest:
    """Ctrl-C (SIGINT) and SIGTERM (kill, a SLURM time limit, Ray) during training: the first asks the
    loop to stop before the next update, where model, optimiser, RNG streams and task order agree, so
    its checkpoint resumes exactly; a second one stops at once (KeyboardInterrupt). `restore()` puts
    the previous handlers back (train.main also runs in-process, e.g. in the tests)."""

    def __init__(self):
        self.signum, self.previous = None, {}
        if threading.current_thread() is threading.main_thread():         # only it receives signals
            self.previous = {s: signal.signal(s, self._handle) for s in (signal.SIGINT, signal.SIGTERM)}

    def _handle(self, signum, frame):
        if self.signum is not None:
            raise KeyboardInterrupt
        self.signum = signum
        os.write(2, f"\n{self.name}: stopping after this update (send it again to stop at once)\n".encode())

    @property
    def name(self) -> str:
        return signal.Signals(self.signum or signal.SIGINT).name

    def restore(self):
        for s, handler in self.previous.items():
            signal.signal(s, signal.SIG_DFL if handler is None else handler)


def train_update(nets: dict, opt, params: list, batch: stairs.Batch, gen, update: int, args: Args):
    """Update number `update` (0-based) on one batch: the loss (§3.4), one clipped Adam step, and the
    hard target copy every `target_interval` updates. With `EpisodeStore.batch` this is the whole
    per-update work of the training loop; bench.py times exactly `train_update(.., store.batch(ep), ..)`.
    A continuous model (TD3+BC) makes `stairs.td3bc_update` instead (its own target schedule, no
    gradient clipping, as TD3+BC); its gradient norm is reported as NaN."""
    if isinstance(batch, stairs.JointBatch):
        info = stairs.td3bc_update(nets, opt, batch, update, gen, precision=args.precision)
        return info, float("nan")
    loss, info = stairs.stairs_loss(nets["agent"], nets["mixer"], nets["target_agent"], nets["target_mixer"],
                                    batch, gen, precision=args.precision, overlap=args.overlap)
    opt.zero_grad(set_to_none=True)
    loss.backward()
    gnorm = torch.nn.utils.clip_grad_norm_(params, args.grad_clip)
    opt.step()
    if (update + 1) % args.target_interval == 0:
        nets["target_agent"].load_state_dict(nets["agent"].state_dict())
        nets["target_mixer"].load_state_dict(nets["mixer"].state_dict())
    return info, gnorm


def build_nets(cfg, device):
    if cfg.action_space == "continuous":                    # actor, twin critics + mixers, their targets
        return stairs.build_td3bc(cfg).to(device)
    agent, mixer = stairs.StairsAgent(cfg).to(device), stairs.make_mixer(cfg).to(device)
    target_agent, target_mixer = copy.deepcopy(agent), copy.deepcopy(mixer)
    for p in [*target_agent.parameters(), *target_mixer.parameters()]:
        p.requires_grad_(False)
    return {"agent": agent, "mixer": mixer, "target_agent": target_agent, "target_mixer": target_mixer}


def load_checkpoint(path: str, device):
    if not Path(path).is_file():
        fail(f"checkpoint {path!r} does not exist")
    ckpt = torch.load(path, map_location=device, weights_only=False)
    missing = {"model", "mixer", "config", "args"} - set(ckpt)
    if missing:
        fail(f"{path}: not a stairs checkpoint (missing {', '.join(sorted(missing))})")
    return ckpt


def dormant_ratio(agent, store: EpisodeStore, ep, tau: float = 0.05) -> float:
    """Fraction of dormant FFN neurons (Sokar et al. 2023): s_i = E|h_i| / mean_j E|h_j| <= tau."""
    acts = []
    hooks = [m.register_forward_hook(lambda mod, i, o: acts.append((mod, o.detach().abs().flatten(0, -2).mean(0))))
             for m in agent.modules() if isinstance(m, torch.nn.ReLU)]
    b = store.batch(ep)
    with torch.no_grad():
        if isinstance(b, stairs.JointBatch):
            stairs.joint_unroll(agent, b, b.filled.sum(1))
        else:
            stairs.unroll(agent, b.own, b.oa, b.en, b.filled.sum(1))
    for h in hooks:
        h.remove()
    per_mod = {}
    for mod, a in acts:
        per_mod.setdefault(mod, []).append(a)
    dormant = total = 0
    for a_list in per_mod.values():
        s = torch.stack(a_list).mean(0)
        s = s / s.mean().clamp(min=1e-12)
        dormant += int((s <= tau).sum())
        total += s.numel()
    return dormant / max(total, 1)


# ----------------------------------------------------------------------------------------------
# one seed


def run_seed(args: Args, seed: int, run_dir: Path, env: str, task_set, stores: dict, props: dict,
             resume: dict | None, device) -> dict:
    """Train one seed on the loaded datasets (from `resume`, a checkpoint dict, if given), evaluate, plot."""
    run_dir.mkdir(parents=True, exist_ok=True)
    random.seed(seed), np.random.seed(seed), torch.manual_seed(seed)
    first = next(iter(stores.values())).task
    cfg = model_config(args, first)
    nets = build_nets(cfg, device)
    continuous = cfg.action_space == "continuous"
    policy = nets["actor"] if continuous else nets["agent"]                   # what acts in evaluation
    params = [*policy.parameters(), *nets["mixer"].parameters()]
    opt = stairs.td3bc_optimisers(nets) if continuous else torch.optim.Adam(params, lr=cfg.lr)
    what = report.task_metric(first)
    key, _, scale = what
    np_rng, gen = np.random.default_rng(seed), torch.Generator(device=device).manual_seed(seed)
    update, order, history = 0, [], []
    names = list(task_set.train)
    if resume is not None:
        saved = {**field_defaults(stairs.StairsConfig), **resume["config"]}
        if comparable(resume["args"]) != comparable(asdict(args) | {"seed": seed}) or saved != asdict(cfg):
            diff = sorted(k for k in set(saved) | set(asdict(cfg)) if saved.get(k) != asdict(cfg).get(k))
            diff += sorted(k for k, v in comparable(resume["args"]).items() if comparable(asdict(args)).get(k) != v)
            fail(f"--resume {args.resume}: checkpoint was made with another configuration (differs in: {', '.join(diff)})")
        if continuous:
            nets.load_state_dict(resume["nets"])
            for k, o in opt.items():
                o.load_state_dict(resume["optimizer"][k])
        else:
            for k, ck in (("agent", "model"), ("mixer", "mixer"), ("target_agent", "target_model"), ("target_mixer", "target_mixer")):
                nets[k].load_state_dict(resume[ck])
            opt.load_state_dict(resume["optimizer"])
        update, order, history = resume["update"], resume["order"], resume["history"]
        np_rng.bit_generator.state = resume["rng"]["numpy"]
        torch.set_rng_state(resume["rng"]["torch"]), random.setstate(resume["rng"]["python"])
        gen.set_state(resume["rng"]["dropout"])
    (run_dir / "config.json").write_text(json.dumps({"args": asdict(args) | {"seed": seed}, "model": asdict(cfg),
                                                     "parameters": {"agent": stairs.count_parameters(policy),
                                                                    "mixer": stairs.count_parameters(nets["mixer"])},
                                                     "datasets": props}, indent=2, default=str))
    ckpt_path, total = run_dir / "ckpt.pt", args.steps * len(names)
    eval_every = args.eval_interval * len(names)
    log = open(run_dir / "metrics.jsonl", "a")
    bar = tqdm(total=total, initial=update, desc=f"train seed {seed}", unit="upd", dynamic_ncols=True)
    t_last, u_last = time.perf_counter(), update
    norm = next(iter(stores.values())).norm                                    # --obs-norm: obs_stats, else None
    save = lambda: save_checkpoint(ckpt_path, nets, opt, asdict(args) | {"seed": seed}, cfg, update, order,
                                   np_rng, gen, history, norm)
    stop = StopRequest()
    try:
        while update < total:
            if stop.signum is not None:                                        # between two updates
                save()
                print(f"\n{stop.name} at update {update}/{total}: checkpoint saved to {ckpt_path}; resume with\n"
                      f"  {resume_command(args, ckpt_path)}")
                raise SystemExit(128 + stop.signum)
            if update % len(names) == 0:
                order = [names[i] for i in np_rng.permutation(len(names))]        # shuffle tasks each iteration
            name = order[update % len(names)]
            store = stores[name]
            ep = np_rng.choice(len(store), size=min(args.batch_size, len(store)), replace=False)
            batch = store.batch(ep, store.windows(ep, args.window, cfg.T_H, np_rng), args.window) if args.window \
                else store.batch(ep)
            info, gnorm = train_update(nets, opt, params, batch, gen, update, args)
            update += 1
            bar.update(1)
            if update % 20 == 0 or update == total:
                now = time.perf_counter()
                ups = (update - u_last) / (now - t_last)
                t_last, u_last = now, update
                rec = {"update": update, "task": name, **{k: float(v) for k, v in info.items()},
                       "grad_norm": float(gnorm), "updates_per_s": ups}
                log.write(json.dumps(rec) + "\n")
                bar.set_postfix(loss=f"{rec['loss']:.3f}", td=f"{rec['td']:.3f}", ups=f"{ups:.2f}")
            if (eval_every and update % eval_every == 0) or update == total:
                t_eval = time.perf_counter()
                res = evaluate(policy, env, task_set.eval, args.eval_episodes, seed, device, norm)
                t_eval = time.perf_counter() - t_eval
                t_last += t_eval                                                   # updates/s excludes evaluation
                eps = args.eval_episodes * len(task_set.eval) / t_eval
                history.append({"update": update, "results": res})
                log.write(json.dumps({"update": update, "eval": res, "eval_episodes_per_s": eps}) + "\n")
                log.flush()
                src = np.mean([res[n][key] for n in task_set.train])
                uns = [res[n][key] for n in task_set.eval if n not in task_set.train]
                word, pct = ("win", "%") if key == "win_rate" else (key, "")
                bar.write(f"[eval {update}/{total}] source {word} {scale * src:.1f}{pct}  unseen {word} "
                          f"{scale * np.mean(uns) if uns else float('nan'):.1f}{pct}  "
                          + " ".join(f"{n}:{scale * res[n][key]:.0f}" for n in task_set.eval)
                          + f"  ({eps:.1f} episodes/s)")
            if update % (args.save_interval * len(names)) == 0:
                save()
        save()
    except KeyboardInterrupt:                                                  # a second signal, inside an update
        last = (f"resume from the last checkpoint with\n  {resume_command(args, ckpt_path)}"
                if ckpt_path.is_file() else "no checkpoint was saved yet")
        print(f"\nsecond signal during update {update + 1}: that update is not saved; {last}")
        raise SystemExit(128 + (stop.signum or signal.SIGINT))
    finally:
        stop.restore()
        bar.close()
        log.close()
    final = history[-1]["results"]
    any_store = next(iter(stores.values()))
    extras = {"dormant_ratio": dormant_ratio(policy, any_store, np.arange(min(64, len(any_store)))),
              "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}
    report.plot_learning_curve(history, task_set, run_dir / "learning_curve.png", run_dir / "metrics.jsonl", what)
    if not continuous:                                  # attention pictures: the discrete model's token layout only
        report.plot_attention(attention_maps(policy, env, attention_tasks(args, task_set), device),
                              run_dir / "attention.png")
    (run_dir / "summary.json").write_text(json.dumps({"results": final, **extras}, indent=2))
    print(f"seed {seed}: dormant-neuron ratio (tau=0.05) {extras['dormant_ratio']:.3f}, peak RSS {extras['peak_rss_mb']:.0f} MB")
    return {"results": final, **extras}


def attention_tasks(args: Args, task_set) -> list[str]:
    if args.attention_task:
        if args.attention_task not in task_set.eval:
            fail(f"--attention-task {args.attention_task!r} is not in {task_set.name}: {', '.join(task_set.eval)}")
        return [args.attention_task]
    unseen = [n for n in task_set.eval if n not in task_set.train]
    return [task_set.train[0]] + unseen[:1]


# ----------------------------------------------------------------------------------------------
# attention pictures' data


def attention_maps(agent, env: str, task_names, device) -> dict[str, tuple[list[np.ndarray], list[str]]]:
    """Per task, the last Spatial-Former layer's attention (queries x keys) of agent 0 at every step
    of one greedy episode, tokens reordered own / enemy / ally / h_L / h_H, and those token labels
    (for report.plot_attention)."""
    maps = {}
    for name in task_names:
        task = envs.get_task(name, env)
        pol = GreedyPolicy(agent, task, device, record_attn=True)
        agent.eval()
        task.rollout(pol, 32, seed=0, progress=False)   # the evaluation's batch shape: no new JIT compile
        agent.train()
        Ka, Ke = task.n_agents - 1, task.n_entities
        his = ["h_L", "h_H"][:agent.cfg.n_his]
        order = [0, *range(1 + Ka, 1 + Ka + Ke), *range(1, 1 + Ka), *range(1 + Ka + Ke, 1 + Ka + Ke + len(his))]
        labels = ["own", *[f"en{j}" for j in range(Ke)], *[f"al{j}" for j in range(Ka)], *his]
        maps[name] = [a[order][:, order].numpy() for a in pol.attn], labels
    return maps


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
                                    seed=10_000 + k, progress=False)
            ref[name] = float(stats["win_rate"])
    return ref


# ----------------------------------------------------------------------------------------------


def check_args(args: Args) -> tuple[envs.TaskSet, str]:
    """Fail fast, before any data or training, on a quality the set's simulator lacks, an --env that
    cannot run the set, a bad --cfg or --attention-task; returns (task set, simulator)."""
    task_set = envs.TASK_SETS[args.task_set]
    env = args.env or task_set.env
    if args.window < 0:
        fail(f"--window {args.window}: must be 0 (whole episodes) or a positive number of steps")
    try:
        first = envs.get_task(task_set.train[0], env)
    except ValueError as e:
        fail(f"--env {env} does not run {task_set.name}: {e}")
    if args.obs_norm and not first.continuous:
        fail(f"--obs-norm: TD3+BC's normalisation is for the continuous task sets "
             f"({', '.join(n for n, ts in envs.TASK_SETS.items() if ts.env == 'mamujoco')}), not {task_set.name}")
    qualities = envs.task_qualities(first)
    if args.quality not in qualities:
        fail(f"--quality {args.quality}: {task_set.name} datasets come in {', '.join(qualities)}")
    model_config(args, first)
    attention_tasks(args, task_set)
    return task_set, env


def main(argv=None):
    args = parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    device = pick_device(args.device)
    if args.eval_only:
        ckpt = load_checkpoint(args.eval_only, device)
        saved = Args(**ckpt["args"])
        task_set = envs.TASK_SETS[saved.task_set]
        env = args.env or saved.env or task_set.env
        cfg = stairs.StairsConfig(**{**ckpt["config"], "nu": tuple(ckpt["config"]["nu"])})
        agent = (stairs.JointNet(cfg) if cfg.action_space == "continuous" else stairs.StairsAgent(cfg)).to(device)
        agent.load_state_dict(ckpt["model"])
        res = evaluate(agent, env, task_set.eval, args.eval_episodes, args.seed[0], device, ckpt.get("obs_norm"))
        md, rows = report.results_table([{"results": res}], task_set, {},
                                 f"{saved.algo} on {task_set.name} ({saved.quality}), {args.eval_only}",
                                 report.task_metric(envs.get_task(task_set.train[0], env)))
        print(md)
        return
    task_set, env = check_args(args)
    resume = load_checkpoint(args.resume, device) if args.resume else None
    if resume is not None:
        args.seed = [resume["args"]["seed"]]                                      # a checkpoint is one seed
        run_root = Path(args.resume).resolve().parent.parent
    else:
        run_root = Path(args.out) / f"{task_set.name}-{args.quality}-{args.algo}-{time.strftime('%Y%m%d-%H%M%S')}"
    stores, props = load_task_data(args, env, task_set, device)                  # once, shared by all seeds
    per_seed = [run_seed(args, s, run_root / f"seed{s}", env, task_set, stores, props, resume, device)
                for s in args.seed]
    reference = behaviour_reference(args, env, task_set, props)
    title = f"{args.algo} on {task_set.name}, {args.quality} data, {args.steps} steps, seeds {args.seed} ({env})"
    md, rows = report.results_table(per_seed, task_set, reference, title, report.task_metric(envs.get_task(task_set.train[0], env)))
    report.write_results(run_root, md, rows, {"args": asdict(args), "dormant_ratio": [r["dormant_ratio"] for r in per_seed]})
    print("\n" + md + f"\n\nrun directory: {run_root}")


if __name__ == "__main__":
    main()
