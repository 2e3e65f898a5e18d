"""Offline datasets: files in the ODIS / PyMARL HDF5 layout, their generation and properties, and
the episode store that turns a dataset into training batches (``stairs.Batch``, or ``JointBatch``
for MaMuJoCo's continuous joints).

A file holds the keys of ``envs.DATA_KEYS`` (continuous tasks: ``envs.CONTINUOUS_KEYS``, float
actions and no one-hot / available actions), each [E, T+1, ...]: slots 0..len of an episode are
``filled`` (its transitions and the observation after the last one), everything later is zero.
Generated files (:func:`ensure_dataset`: cached, deterministic, atomic) carry attributes saying what
made them; the ODIS files carry none.  The paper's dataset figures are data,
``results/paper_datasets.json`` (:func:`paper_datasets`).

:class:`EpisodeStore` cuts a dataset into tokens once, through its task (``Task.split_obs`` /
``split_state``), and keeps them packed (no padding); a batch is then only a gather of rows.
"""
from __future__ import annotations

import functools
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

import stairs
from models import stairs_td3bc
from worlds import core, registry
from worlds.core import Task
from worlds.files import atomic_write_with
from worlds.mamujoco import HC_JOINTS

PAPER_DATASETS_FILE = Path(__file__).resolve().parents[1] / "results" / "paper_datasets.json"


# ----------------------------------------------------------------------------------------------
# files (ODIS / PyMARL HDF5 layout)
# ----------------------------------------------------------------------------------------------
def save_dataset(path, episodes: dict, attrs: dict | None = None, keys: tuple[str, ...] = core.DATA_KEYS) -> None:
    """Write ``episodes`` (the ``keys``: ``envs.DATA_KEYS``, or a continuous task's
    ``envs.CONTINUOUS_KEYS``) as gzip HDF5, atomically (``checkpoint.atomic_write_with``: a failure
    leaves no partial file behind). ``attrs`` (metadata such as per-episode wins) go to the file's
    HDF5 attributes."""
    import h5py

    def write(tmp: Path):
        with h5py.File(tmp, "w") as f:
            for k in keys:
                f.create_dataset(k, data=np.asarray(episodes[k]), compression="gzip")
            for k, v in (attrs or {}).items():
                f.attrs[k] = v
    atomic_write_with(Path(path), write)


def _data_shapes(task: Task, E: int, T1: int) -> dict[str, tuple[int, ...]]:
    """The array shapes a dataset of ``E`` episodes, ``T1`` slots long, has for ``task`` (continuous:
    obs zero-padded to the largest agent's, one action per own joint padded to the most joints)."""
    N, A = task.n_agents, task.n_actions
    if task.continuous:
        return {"actions": (E, T1, N, A), "obs": (E, T1, N, task.obs_dim), "state": (E, T1, task.state_dim)}
    return {"obs": (E, T1, N, task.obs_dim), "state": (E, T1, task.state_dim), "avail_actions": (E, T1, N, A),
            "actions_onehot": (E, T1, N, A), "actions": (E, T1, N, 1)}


def load_dataset(path, task: Task | None = None) -> dict[str, np.ndarray]:
    """Read an ODIS-layout file (or its continuous-action form, ``envs.CONTINUOUS_KEYS``).  With
    ``task``, refuse a file of another world or size: one whose observation size, agent count, action
    count or state size differs from the task's (ValueError naming both shapes and the tasks the file
    would fit), whose episodes outlast the task's limit, or that this project generated for another
    simulator or task; for a continuous task also one whose actions are not float or do not match the
    partition (another partition stored, or an action on a joint slot the agent does not own)."""
    import h5py

    with h5py.File(path, "r") as f:
        float_actions = "actions" in f and f["actions"].dtype.kind == "f"     # without a task: the actions tell
        keys = task.data_keys if task is not None else core.CONTINUOUS_KEYS if float_actions else core.DATA_KEYS
        for k in keys:
            if k not in f:
                raise KeyError(f"{path}: dataset has no key {k!r} (needs {', '.join(keys)})")
        data = {k: f[k][()] for k in keys}
        made = {k: f.attrs[k] for k in ("env", "task", "partition") if k in f.attrs}
    E, T1 = data["filled"].shape[:2]
    for k, v in data.items():
        if v.shape[:2] != (E, T1):
            raise ValueError(f"{path}: {k} has shape {v.shape}, expected [episodes, time] = {(E, T1)} like 'filled'")
    if task is None:
        return data
    N, D, A = task.n_agents, task.obs_dim, task.n_actions
    for k, shape in _data_shapes(task, E, T1).items():
        if data[k].shape != shape:
            fits = [f"{name} ({env})" for env in registry.env_names() for name in registry.task_names(env)
                    if all(j in data and data[j].shape == s
                           for j, s in _data_shapes(registry.get_task(name, env), E, T1).items())]
            dims = f", per-agent action dims {', '.join(str(len(g)) for g in task.groups)}" if task.continuous else ""
            raise ValueError(f"{path}: {k} has shape {data[k].shape} but task {task.name} ({task.env}) needs "
                             f"{shape} (n_agents={N}, obs_dim={D}, n_actions={A}{dims}, state_dim={task.state_dim}); "
                             f"the file fits {', '.join(fits) or 'no task of any simulator'}")
    if task.continuous:
        task.check_actions(path, data["actions"], made.get("partition"))
    if made.keys() & {"env", "task"} and (made.get("env"), made.get("task")) != (task.env, task.name):
        raise ValueError(f"{path}: generated for task {made.get('task')} ({made.get('env')}), "
                         f"not {task.name} ({task.env})")
    longest = int(episode_lengths(data).max(initial=0))
    if 0 < task.episode_limit < longest:
        raise ValueError(f"{path}: an episode lasts {longest} steps, but task {task.name} ({task.env}) ends "
                         f"after {task.episode_limit}")
    check_values(path, task, data)
    return data


def check_values(path, task: Task, data: dict) -> None:
    """ValueError naming the file, the field and the first bad entry where a value is not finite (NaN,
    inf) or a discrete action is not one of the task's n_actions."""
    for k, v in data.items():
        if v.dtype.kind == "f" and not np.isfinite(v).all():
            where = tuple(int(i) for i in np.argwhere(~np.isfinite(v))[0])
            raise ValueError(f"{path}: {k} holds a non-finite value ({v[where]}) at index {where} (episode {where[0]}, "
                             f"step {where[1]}); the dataset is damaged: regenerate it or fix its source")
    if not task.continuous:
        a = data["actions"]
        bad = (a < 0) | (a >= task.n_actions)
        if bad.any():
            where = tuple(int(i) for i in np.argwhere(bad)[0])
            raise ValueError(f"{path}: actions holds {a[where]} at index {where} "
                             f"(episode {where[0]}, step {where[1]}), "
                             f"not an action of task {task.name} (0 ... {task.n_actions - 1})")



def read_attrs(path) -> dict:
    """The metadata :func:`save_dataset` stored (empty for the ODIS files)."""
    import h5py

    with h5py.File(path, "r") as f:
        return dict(f.attrs)


def readable_attrs(path: Path, task: Task, quality: str, data_dir) -> dict:
    """read_attrs of an existing dataset file; a file h5py cannot open (cut short, empty, a folder at its
    path) is a ValueError naming it and how to make it again."""
    try:
        return read_attrs(path)
    except OSError as e:
        raise ValueError(unreadable(path, task, quality, data_dir, e)) from None


def unreadable(path: Path, task: Task, quality: str, data_dir, e: Exception) -> str:
    """The message of a dataset file that cannot be read: the file, why, and how to make it again."""
    why = "a folder, not a file" if Path(path).is_dir() else str(e).splitlines()[0] if str(e) else type(e).__name__
    again = (f"python -m tools.hc_behaviour record ... --data-dir {data_dir}" if task.continuous else
             f"python envs.py --task-set <its task set> --quality {quality} --data-dir {data_dir}")
    return f"{path}: not a readable dataset ({why}); delete it and make it again ({again}, or any run that needs it)"


def dataset_path(data_dir, task_name: str, quality: str, env: str) -> Path:
    """``<data_dir>/<env>/<task>/<quality>/part_0.h5`` (the ODIS layout under an env folder)."""
    env, quality = core.one_of(env, registry.env_names(), "env"), core.one_of(quality, core.QUALITIES, "quality")
    return Path(data_dir) / env / task_name / quality / "part_0.h5"


def ensure_dataset(data_dir, task: Task, quality: str, n_episodes: int = 2000, seed: int = 0,
                   progress: bool = True) -> Path:
    """Path of the dataset, generating it first if the file is missing (else it is reused, unless this
    project made it with other behaviour settings than today's, ``envs.behaviour_tag``: then it is
    generated again; a file without our attributes, an ODIS file, is always reused).

    expert / medium / medium-replay: ``n_episodes`` episodes of ``envs.behaviour_policy``, seed
    ``seed + 1000 * core.QUALITIES.index(quality)`` (distinct episodes per quality).  medium-expert:
    the union of the expert and medium files (2 x n_episodes), as in the paper.
    """
    path = dataset_path(data_dir, task.name, core.one_of(quality, registry.task_qualities(task),
                                                         f"quality for {task.name} ({task.env})"), task.env)
    if task.continuous and not path.exists():
        raise ValueError(f"{path}: no dataset; {task.env} data come from a trained behaviour policy, not a scripted "
                         f"one: python -m tools.hc_behaviour train --out runs/hc-td3, then "
                         f"python -m tools.hc_behaviour record --policy runs/hc-td3 --data-dir {data_dir}")
    if task.continuous:
        return path
    tag = registry.behaviour_tag(task, quality)
    if path.exists():
        made = readable_attrs(path, task, quality, data_dir)
        wanted = 2 * n_episodes if quality == "medium-expert" else n_episodes
        if "env" in made and made.get("behaviour") == tag and len(made["wins"]) != wanted:
            have = len(made["wins"]) // (2 if quality == "medium-expert" else 1)
            raise ValueError(f"{path}: made with {have} episodes, but --episodes asks for {n_episodes}; pass "
                             f"--episodes {have} to use it, or another --data-dir to generate {n_episodes}")
        if "env" not in made or made.get("behaviour") == tag:      # an ODIS file, or made by today's policy
            return path
        print(f"{path}: made by another behaviour policy ({made.get('behaviour', 'an older version')}), "
              f"generating it again", file=sys.stderr)
    elif progress:
        print(f"{path}: not there yet, generating it ({task.env} {task.name}, scripted {quality} policy)",
              file=sys.stderr)
    start = time.perf_counter()
    if quality == "medium-expert":
        parts = [ensure_dataset(data_dir, task, q, n_episodes, seed, progress) for q in ("expert", "medium")]
        episodes = core.concat_episodes([load_dataset(p, task) for p in parts])
        wins = np.concatenate([read_attrs(p)["wins"] for p in parts])
        seconds = sum(float(read_attrs(p)["generation_seconds"]) for p in parts)
    else:
        q_seed = seed + 1000 * core.QUALITIES.index(quality)
        policy = registry.behaviour_policy(task, quality, q_seed)
        episodes, stats = task.rollout(policy, n_episodes, q_seed, progress=progress,
                                       n_envs=256 if task.env in ("smax", "grid") else 32)
        wins, seconds = stats["wins"], time.perf_counter() - start
    save_dataset(path, episodes, {"task": task.name, "env": task.env, "quality": quality, "seed": seed,
                                  "behaviour": tag, "wins": wins.astype(np.uint8), "generation_seconds": seconds})
    return path


def episode_lengths(episodes: dict) -> np.ndarray:
    """Transitions per episode, [E]. PyMARL/ODIS mark the slot after the last transition as filled
    too (it holds the next observation), so len = filled.sum() - 1."""
    return episodes["filled"][..., 0].sum(1).astype(np.int64) - 1


def real_steps(episodes: dict) -> np.ndarray:
    """bool [E, T+1]: slots holding a transition (t < len)."""
    T1 = episodes["filled"].shape[1]
    return np.arange(T1)[None, :] < episode_lengths(episodes)[:, None]


def dataset_wins(path, task: Task, episodes: dict) -> np.ndarray | None:
    """Per-episode wins of a dataset file: those stored at generation; for a file without them (an
    ODIS file) of the grid world, where the only reward is the success reward, whether the episode
    earned a reward; else None (unknown)."""
    wins = read_attrs(path).get("wins")
    if wins is None and task.env == "grid":
        wins = (episodes["reward"][..., 0] * real_steps(episodes)).sum(1) > 0
    return wins


def dataset_properties(episodes: dict, wins: np.ndarray | None = None) -> dict:
    """Trajectories, mean return, win rate (NaN without ``wins``: the arrays alone do not say who
    won) and mean length, as in the paper's table of dataset properties."""
    returns = (episodes["reward"][..., 0] * real_steps(episodes)).sum(1)
    return {"trajectories": int(returns.shape[0]), "return": float(returns.mean()),
            "win_rate": float(np.mean(wins)) if wins is not None else float("nan"),
            "length": float(episode_lengths(episodes).mean())}


@functools.lru_cache(maxsize=None)
def paper_datasets() -> dict:
    """The paper's dataset tables (``results/paper_datasets.json``): task -> quality -> [# trajectories,
    average return, average win rate], None where the paper says N/A or has no such column."""
    return json.loads(PAPER_DATASETS_FILE.read_text())["tasks"]


def stream_quarters(wins: np.ndarray | None) -> str:
    """Win rate of each quarter of a dataset's episodes, in stream order ("0.00/0.02/0.20/0.45")."""
    if wins is None or len(wins) < 4:
        return "-"
    return "/".join(f"{np.mean(q):.2f}" for q in np.array_split(np.asarray(wins, float), 4))


# ----------------------------------------------------------------------------------------------
# the episode store: episodes packed (no padding), batches padded to the longest sampled episode
# ----------------------------------------------------------------------------------------------
class EpisodeStore:
    """All episodes of one task's dataset as tokens, packed row-wise: episode e owns rows
    start[e] .. start[e] + len[e] (its len[e] real steps and the bootstrap step).  The task cuts the
    observations and states into tokens once, here (S rows: ``own`` [S, N, d_own], ``oa``
    [S, N, N-1, d_oa], ``en`` [S, N, K_e, d_en], ``ally`` [S, N, d_sa], ``enemy`` [S, K_e, d_se]); a
    batch gathers rows.  A continuous task's (MaMuJoCo) store has joint tokens ``own`` [S, N, Ko, 2],
    ``other`` [S, N, Kx, 2] with their masks, float actions, no available actions, and gives
    stairs_td3bc.JointBatch batches.  ``norm`` (obs_stats): observations and states are normalised first."""

    def __init__(self, task: core.Task, data: dict, device, norm: dict | None = None):
        self.task, self.device, self.norm = task, device, norm
        self.continuous = task.continuous
        self.len = episode_lengths(data)                                          # [E] transitions
        keep = data["filled"][..., 0].astype(bool)                                 # [E, T1] slots 0..len
        self.start = np.concatenate([[0], np.cumsum(self.len + 1)[:-1]])
        t = lambda x, dt: torch.as_tensor(np.ascontiguousarray(x[keep]), dtype=dt, device=device)
        obs = t(data["obs"], torch.float32)                                       # [S, N, obs_dim]
        state = t(data["state"], torch.float32)                                   # [S, state_dim]
        if norm is not None:
            obs, state = normalise_obs(obs, norm), normalise_state(state, norm)
        if task.continuous:
            self.own, self.other = task.split_obs(obs)                             # [S, N, Ko | Kx, 2]
            self.own_mask, self.other_mask = (torch.as_tensor(m, device=device)
                                              for m in (task.own_mask, task.other_mask))
            self.actions, self.avail = t(data["actions"], torch.float32), None     # [S, N, Ko]
        else:
            self.own, self.oa, self.en = task.split_obs(obs)                       # [S, N, ...]
            self.actions = t(data["actions"][..., 0], torch.long)                 # [S, N]
            self.avail = t(data["avail_actions"], torch.bool)                     # [S, N, A]
        self.ally, self.enemy = task.split_state(state)                           # [S, N, d_sa], [S, K_e, d_se]
        self.reward = t(data["reward"][..., 0], torch.float32)                    # [S]
        self.terminated = t(data["terminated"][..., 0], torch.bool)               # [S]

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

    def batch(self, ep: np.ndarray, offset: np.ndarray | None = None,
              window: int = 0) -> stairs.Batch | stairs_td3bc.JointBatch:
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
        if self.continuous:
            mask = lambda m: m.expand(len(ep), *m.shape)                          # [N, K] -> [B, N, K]
            return stairs_td3bc.JointBatch(self.own[flat], self.other[flat], mask(self.own_mask), mask(self.other_mask),
                                     self.ally[flat], self.enemy[flat], self.actions[flat] * filled[..., None, None],
                                     self.reward[flat] * filled, self.terminated[flat] & filled, filled, stored)
        return stairs.Batch(self.own[flat], self.oa[flat], self.en[flat], self.ally[flat], self.enemy[flat],
                            self.actions[flat] * filled[..., None], self.avail[flat] & stored[..., None, None],
                            self.reward[flat] * filled, self.terminated[flat] & filled, filled)


def obs_stats(task: core.Task, datas: list[dict]) -> dict:
    """TD3+BC's normalisation statistics of a continuous task set over its source datasets' real
    steps: "token" [2, 2] = mean and std of a joint's (qpos, qvel), pooled over the six joints (one
    pair for every joint, so a normalised token is still the same function of its joint whatever the
    partition: the model's equivariance over joints holds); "state" [2, state_dim] = mean and std of
    each state feature (the mixer's input). Stds get + 1e-3, as in TD3+BC."""
    steps = [d["filled"][..., 0].astype(bool) for d in datas]
    state = np.concatenate([d["state"][keep] for d, keep in zip(datas, steps)])  # [S, state_dim]
    _, ent = task.split_state(state)                                           # [S, 9, 2]: 6 joints, then the root
    joints = ent[:, :len(HC_JOINTS)].reshape(-1, 2)                       # [S * 6, 2]
    pair = lambda x: torch.tensor(np.stack([x.mean(0), x.std(0) + 1e-3]), dtype=torch.float32)
    return {"token": pair(joints), "state": pair(state)}


def normalise_obs(obs: torch.Tensor, norm: dict) -> torch.Tensor:
    """obs [..., obs_dim] of a MaMuJoCo agent, (qpos, qvel) pairs token after token (mamujoco's layout),
    each pair scaled by norm["token"]. Padded slots become non-zero; split_obs zeroes them again."""
    mean, std = norm["token"].to(obs.device)                                    # [2], [2]
    pairs = obs.unflatten(-1, (-1, 2))                                         # [..., obs_dim] -> [..., obs_dim / 2, 2]
    return ((pairs - mean) / std).flatten(-2)                                  # -> [..., obs_dim]


def normalise_state(state: torch.Tensor, norm: dict) -> torch.Tensor:
    mean, std = norm["state"].to(state.device)                                  # [state_dim] each
    return (state - mean) / std

def load_stores(task_set: core.TaskSet, env: str, quality: str, data_dir, episodes: int, obs_norm: bool,
                device) -> tuple[dict, dict]:
    """The training data of a task set in simulator ``env``: each source task's dataset of ``quality``,
    generated on first use (``episodes`` episodes, seed 0), as an :class:`EpisodeStore` on ``device``,
    and its :func:`dataset_properties`.  With ``obs_norm`` every store holds normalised observations
    and the statistics of all the source datasets (:func:`obs_stats`, ``store.norm``)."""
    datas, props = {}, {}
    for name in task_set.train:
        task = registry.get_task(name, env)
        path = ensure_dataset(data_dir, task, quality, n_episodes=episodes, seed=0)
        try:
            datas[name] = load_dataset(path, task)
        except (OSError, KeyError) as e:                                   # cut short, empty, a key missing
            raise ValueError(unreadable(path, task, quality, data_dir, e)) from None
        props[name] = dataset_properties(datas[name], dataset_wins(path, task, datas[name]))
    norm = obs_stats(registry.get_task(task_set.train[0], env), list(datas.values())) if obs_norm else None
    stores = {name: EpisodeStore(registry.get_task(name, env), data, device, norm) for name, data in datas.items()}
    return stores, props
