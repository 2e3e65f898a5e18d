"""What every world shares: the :class:`Task` interface (tokens, state entities, batched rollouts),
task sets, the dataset keys and the behaviour-policy helpers. The simulators (one file each beside this
one) subclass :class:`Task`; the registry (``worlds/registry.py``) knows them all."""
from __future__ import annotations

import dataclasses
import re
from typing import Protocol

import numpy as np

QUALITIES = ("expert", "medium", "medium-expert", "medium-replay")
DATA_KEYS = ("obs", "state", "actions", "actions_onehot", "avail_actions", "reward", "terminated", "filled")
# continuous actions (MaMuJoCo): no one-hot, no available actions; actions [E, T1, N, Ko] float
CONTINUOUS_KEYS = ("obs", "state", "actions", "reward", "terminated", "filled")


@dataclasses.dataclass(frozen=True)
class TaskSet:
    name: str
    train: tuple[str, ...]
    eval: tuple[str, ...]
    env: str  # default simulator


# SMAC-v2 (paper appendix "SMAC-V2"): one task set per race, train on 3, 5 and 10 per side, evaluate
# on 3-12; the maps run on SMAX (smax: the unit types, n_vs_n only)
SMACV2_SETS = ("terran", "protoss", "zerg")
SMACV2_NAME = re.compile(r"(terran|protoss|zerg)_(\d+)_vs_(\d+)")
def one_of(value, valid, what: str):
    """Return ``value`` if it is one of ``valid``, else raise a ValueError listing the valid ones."""
    if value not in valid:
        raise ValueError(f"unknown {what} {value!r}; valid: {', '.join(map(str, valid))}")
    return value


def gather(x, idx: np.ndarray):
    """``x[..., idx]`` for numpy arrays and torch tensors alike."""
    if isinstance(x, np.ndarray):
        return x[..., idx]
    import torch
    return x[..., torch.as_tensor(idx, device=x.device)]


# ----------------------------------------------------------------------------------------------
# Tasks
# ----------------------------------------------------------------------------------------------
class Task:
    """One map / scenario.  Subclasses (one per simulator module) set the sizes and index maps and
    give :meth:`split_state` and a batched simulator; :meth:`rollout` is shared.

    Token layout (the paper's entity tokens): ``own_idx`` [d_own], ``oa_idx`` [N-1, d_oa] (other
    agents in index order, skipping self), ``en_idx`` [K_e, d_en] (entity j is row j and, when
    ``entity_actions``, the target of action ``n_base_actions + j``).
    """

    name: str
    env: str
    race: str | None = None     # SMAC-v2 maps: the race whose unit types are drawn per episode
    n_agents: int
    n_entities: int
    n_base_actions: int
    entity_actions: bool
    obs_dim: int
    state_dim: int
    episode_limit: int
    own_idx: np.ndarray
    oa_idx: np.ndarray
    en_idx: np.ndarray
    d_state_ally: int
    d_state_en: int
    continuous = False
    data_keys = DATA_KEYS

    @property
    def n_actions(self) -> int:
        return self.n_base_actions + (self.n_entities if self.entity_actions else 0)

    @property
    def d_own(self) -> int:
        return self.own_idx.shape[0]

    @property
    def d_oa(self) -> int:
        return self.oa_idx.shape[1]

    @property
    def d_en(self) -> int:
        return self.en_idx.shape[1]

    def split_obs(self, obs):
        """obs [..., obs_dim] -> own [..., d_own], oa [..., N-1, d_oa], en [..., K_e, d_en] (pure gather)."""
        return gather(obs, self.own_idx), gather(obs, self.oa_idx), gather(obs, self.en_idx)

    def split_state(self, state):
        raise NotImplementedError

    def _simulator(self, n_envs: int) -> "Simulator":
        raise NotImplementedError

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.name!r}, N={self.n_agents}, K_e={self.n_entities}, A={self.n_actions})"

    def rollout(self, policy: "Policy", n_episodes: int, seed: int, progress: bool = True, n_envs: int = 32):
        """Run ``n_episodes`` episodes, ``n_envs`` at a time, and record them in the ODIS layout.

        Returns ``(episodes, stats)``.  ``episodes`` has the keys of :data:`DATA_KEYS`, each
        ``[E, T+1, ...]`` with T the longest episode: step t < len holds the transition taken at t;
        index len holds the observation, state and available actions after the last step so a
        timed-out episode can bootstrap; everything later is zero. As in PyMARL/ODIS files,
        ``filled`` is 1 on slots 0..len (the transitions and that last slot): see ``datasets.real_steps``.
        ``terminated`` is 1 only on a true end (win or loss), never on a timeout (except in the grid
        world, whose files mark the timeout too: ``grid.GRID_TIMEOUT_TERMINATES``).  ``stats`` has
        the mean return, win rate (CN: success rate) and length, plus the per-episode arrays.
        Episode e uses the simulator seed ``(seed, e)``; same seed and n_envs give identical arrays.
        """
        from tqdm import tqdm

        sim = self._simulator(min(n_envs, n_episodes))
        batches, returns, wins, lengths = [], [], [], []
        bar = tqdm(total=n_episodes, desc=f"{self.env}:{self.name}", unit="ep", disable=not progress, leave=False)
        for first in range(0, n_episodes, sim.n_envs):
            ids = np.arange(first, first + sim.n_envs)
            policy.reset(sim.n_envs)
            batch, ret, won, length = _run_batch(self, sim, policy, seed, ids)
            keep = ids < n_episodes
            batches.append({k: v[keep] for k, v in batch.items()})
            for acc, x in ((returns, ret), (wins, won), (lengths, length)):
                acc.append(x[keep])
            bar.update(int(keep.sum()))
        bar.close()
        sim.close()
        episodes = concat_episodes(batches)
        returns, wins, lengths = np.concatenate(returns), np.concatenate(wins), np.concatenate(lengths)
        stats = {"return": float(returns.mean()), "win_rate": float(wins.mean()), "length": float(lengths.mean()),
                 "episodes": int(len(returns)), "returns": returns, "wins": wins, "lengths": lengths}
        return episodes, stats


class Simulator(Protocol):
    """Batched simulator used by :meth:`Task.rollout` (numpy in, numpy out)."""
    n_envs: int

    def reset(self, seed: int, ids: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]: ...
    # -> obs [E,N,D], state [E,S], avail [E,N,A]

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, ...]: ...
    # -> obs, state, avail, reward [E], done [E], ended [E] (recorded as terminated), won [E]

    def close(self) -> None: ...


def _run_batch(task: Task, sim: Simulator, policy: "Policy", seed: int, ids: np.ndarray):
    """One lock-step batch of episodes; steps only until the longest one ends (no fixed padding).
    A continuous task's policy returns float actions [E, N, Ko] (avail: the agents' real action
    slots) and the batch has the keys of :data:`CONTINUOUS_KEYS`."""
    E, A = sim.n_envs, task.n_actions
    obs, state, avail = sim.reset(seed, ids)
    rec = {k: [] for k in ("obs", "state", "avail_actions", "actions", "reward", "terminated")}
    active = np.ones(E, bool)
    length = np.zeros(E, np.int64)
    ret = np.zeros(E, np.float64)
    won = np.zeros(E, bool)
    t = 0
    while active.any() and t < task.episode_limit:
        actions = np.asarray(policy.act(obs, state, avail, t, active.copy()),
                             np.float32 if task.continuous else np.int64)
        if task.continuous:
            if not (np.abs(actions[active]) <= 1).all() or (actions * (avail == 0))[active].any():
                raise RuntimeError(f"{task.name}: policy gave an action outside [-1, 1] or on a padded slot "
                                   f"at step {t}")
        elif not (np.take_along_axis(avail, actions[..., None], -1)[..., 0][active] > 0).all():
            raise RuntimeError(f"{task.name}: policy chose an unavailable action at step {t}")
        for k, x in (("obs", obs), ("state", state), ("avail_actions", avail), ("actions", actions)):
            rec[k].append(x)
        obs, state, avail, reward, done, ended, win = sim.step(actions)
        reward = np.where(active, reward, 0.0)
        rec["reward"].append(reward)
        rec["terminated"].append(active & ended)
        ret += reward
        t += 1
        finished = active & (done | (t >= task.episode_limit))
        length[finished], won[finished] = t, win[finished]
        active &= ~finished
    for k, x in (("obs", obs), ("state", state), ("avail_actions", avail)):
        rec[k].append(x)                                  # what follows the last step
    steps = np.arange(t + 1)[None, :]
    real = steps < length[:, None]                     # [E, T+1] transitions t < len
    upto = steps <= length[:, None]                    # observations t <= len
    stack = {k: np.stack(v, 1) for k, v in rec.items()}
    pad1 = lambda x: np.concatenate([x, np.zeros_like(x[:, :1])], 1)   # actions etc. have T entries
    if task.continuous:                                # float actions [E, T+1, N, Ko]; no one-hot, no avail
        return {"obs": np.where(upto[..., None, None], stack["obs"], 0).astype(np.float32),
                "state": np.where(upto[..., None], stack["state"], 0).astype(np.float32),
                "actions": np.where(real[..., None, None], pad1(stack["actions"]), 0).astype(np.float32),
                "reward": (pad1(stack["reward"]) * real)[..., None].astype(np.float32),
                "terminated": (pad1(stack["terminated"]) & real)[..., None].astype(np.uint8),
                "filled": upto[..., None].astype(np.int64)}, ret, won, length
    actions = np.where(real[..., None], pad1(stack["actions"]), 0)
    batch = {
        "obs": np.where(upto[..., None, None], stack["obs"], 0).astype(np.float32),
        "state": np.where(upto[..., None], stack["state"], 0).astype(np.float32),
        "actions": actions[..., None].astype(np.int64),
        "actions_onehot": (np.eye(A, dtype=np.float32)[actions] * real[..., None, None]).astype(np.float32),
        "avail_actions": np.where(upto[..., None, None], stack["avail_actions"], 0).astype(np.int32),
        "reward": (pad1(stack["reward"]) * real)[..., None].astype(np.float32),
        "terminated": (pad1(stack["terminated"]) & real)[..., None].astype(np.uint8),
        "filled": upto[..., None].astype(np.int64),
    }
    return batch, ret, won, length


def concat_episodes(parts: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """Concatenate episode dicts along episodes, zero-padding time to the longest (filled=0 there)."""
    T = max(p["filled"].shape[1] for p in parts)
    out = {}
    for k in parts[0]:
        arrs = [p[k] for p in parts]
        arrs = [np.pad(a, [(0, 0), (0, T - a.shape[1])] + [(0, 0)] * (a.ndim - 2)) for a in arrs]
        out[k] = np.concatenate(arrs, 0)
    return out

# ----------------------------------------------------------------------------------------------
# Behaviour policies
# ----------------------------------------------------------------------------------------------
class Policy(Protocol):
    def reset(self, n_envs: int) -> None: ...

    def act(self, obs: np.ndarray, state: np.ndarray, avail: np.ndarray, t: int, active: np.ndarray) -> np.ndarray: ...


REPLAY_EPISODES = 2000


class EpsilonPolicy:
    """A base policy (``expert``: the medium tactic, or the MPE expert) mixed with uniformly random
    available actions: each agent acts randomly with probability eps(episode index); ``eps`` maps the
    indices of the episodes started at ``reset`` to their epsilon (a constant for medium, a
    decreasing schedule for medium-replay)."""

    def __init__(self, expert, eps, seed: int):
        self.expert, self.eps, self.rng, self.started = expert, eps, np.random.default_rng(seed), 0

    def reset(self, n_envs: int) -> None:
        self.expert.reset(n_envs)
        self.episode_eps = self.eps(np.arange(self.started, self.started + n_envs))
        self.started += n_envs

    def act(self, obs, state, avail, t, active):
        E, N, A = avail.shape
        actions = (self.expert.act(obs, state, avail, t, active) if (self.episode_eps < 1).any()
                   else np.zeros((E, N), int))
        random = (self.rng.random((E, N, A)) * (avail > 0)).argmax(-1)
        explore = self.rng.random((E, N)) < self.episode_eps[:, None]
        return np.where(explore, random, actions)


def with_exploration(base: Policy, quality: str, eps: float, seed: int) -> Policy:
    """``base`` for expert; else :class:`EpsilonPolicy` with the schedule of ``quality``: medium a
    constant ``eps``, random eps = 1, medium-replay falling from 1 to ``eps`` (:func:`behaviour_policy`)."""
    if quality == "expert":
        return base
    schedule = {
        "medium": lambda ids: np.full(len(ids), eps),
        "random": lambda ids: np.ones(len(ids)),
        "medium-replay": lambda ids: 1.0 - (1.0 - eps) * np.minimum(ids / (REPLAY_EPISODES - 1), 1.0),
    }[quality]
    return EpsilonPolicy(base, schedule, seed)


def knobs_quality(quality: str) -> str:
    """The quality whose behaviour knobs a dataset quality is made with: expert its own, the others
    (medium, medium-replay, random) the medium's."""
    return "expert" if quality == "expert" else "medium"

