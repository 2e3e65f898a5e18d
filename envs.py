"""Environments, scripted behaviour policies and offline datasets for STAIRS-Former.

The paper (ICLR 2026, appendix "Dataset Properties" and the task tables of appendix "Detail
descriptions of Task") trains on the ODIS datasets of SMAC and evaluates on seen and unseen maps of
three StarCraft task sets, plus cooperative navigation (CN).  This module gives the trainer, with
one interface for every simulator (the trainer never branches on it):

* ``TASK_SETS`` / ``get_task``: the task sets and one :class:`Task` per map.  A task knows how to cut
  an agent's observation into tokens -- own, other agents, entities (enemies or landmarks) -- and the
  global state into ally / entity vectors for the mixer, and it runs batched episodes.
* five adapters: **SMAX** (jaxmarl, the embedded StarCraft stand-in, default), **SMAC** (the real
  StarCraft II, decomposition of the ODIS files; needs ``smac``), **grid** CN (the paper's and the
  ODIS files' grid world, SPEC-NOTES sec. 5; numpy, default for ``cn``), **MPE** CN (mpe2's
  continuous ``simple_spread``) and **MaMuJoCo** HalfCheetah (gymnasium_robotics; the task set
  ``halfcheetah`` of joint partitions, continuous actions, :class:`MamujocoTask`; its tokens are
  joints and it has its own ``split_obs`` / ``split_state`` signatures, for stairs.JointBatch).
* scripted behaviour policies (expert, medium, medium-replay) replacing the paper's QMIX policies.
* datasets in the ODIS/PyMARL HDF5 layout: generation (cached, deterministic, atomic), loading,
  and the dataset-properties table; continuous tasks store float actions and no one-hot / available
  actions (:data:`CONTINUOUS_KEYS`), recorded from single-agent trajectories (``MamujocoTask.record``).

Where the public code (the ODIS/STAIRS grid world) is followed rather than the paper, which is
silent on it: grid CN marks the timeout step ``terminated`` too (``GRID_TIMEOUT_TERMINATES``; PyMARL's
runner gets no ``episode_limit`` flag from that world, so its files do), while SMAX / SMAC / MPE
record only true ends.  Where this project differs from the public grid world: a layout in which the
landmarks cannot all be placed is drawn again (the public world fails on it); the last filled slot
of a generated episode holds no action (PyMARL stores the policy's choice at the final state there).

SMAC-v2 (paper appendix "SMAC-V2"; task sets ``terran``, ``protoss``, ``zerg``: train on 3, 5 and 10 per
side, evaluate on 3-12) runs on SMAX's SMAC-v2 scenario, with these deviations from the paper's
StarCraft II SMAC-v2: each race has only its two SMAX units (Terran marine / marauder, Protoss
stalker / zealot, Zerg zergling / hydralisk), drawn 0.5 / 0.5 -- the paper's 0.45 / 0.45 renormalised,
as SMAX has no medivac, colossus or baneling (the paper's 0.10 units) -- and no shields or healing;
the enemies get the allies' types (SMAX's rule; n_vs_n only, ``SMACV2_NVSM``); start positions are
SMAX's surround-or-reflect (p = 0.5, as the paper's); the enemy is SMAX's heuristic; episodes last at
most SMAX's 100 steps of 0.5 s game time (what SMAX's own smacv2 scenarios use; SMAC-v2's StarCraft
limit is not followed).  Behaviour data: medium and medium-replay only, from scripted tactics
(``SMAX_POLICY``), not QMIX: ``python envs.py --task-set terran protoss zerg --quality medium medium-replay``.

CLI: ``python envs.py --task-set marine_easy marine_hard stalker_zealot --quality expert medium medium-replay``
(generates the missing files under ``--data-dir``, then prints the dataset table beside the paper's).
"""
from __future__ import annotations

import argparse
import contextlib
import dataclasses
import functools
import json
import os
import re
import sys
import tempfile
import time
from pathlib import Path
from typing import Protocol

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

QUALITIES = ("expert", "medium", "medium-expert", "medium-replay")
ENVS = ("smax", "smac", "grid", "mpe", "mamujoco")
CN_ENVS = ("grid", "mpe")           # the two cooperative-navigation worlds
DATA_KEYS = ("obs", "state", "actions", "actions_onehot", "avail_actions", "reward", "terminated", "filled")
# continuous actions (MaMuJoCo): no one-hot, no available actions; actions [E, T1, N, Ko] float
CONTINUOUS_KEYS = ("obs", "state", "actions", "reward", "terminated", "filled")


@dataclasses.dataclass(frozen=True)
class TaskSet:
    name: str
    train: tuple[str, ...]
    eval: tuple[str, ...]
    env: str  # default simulator


TASK_SETS: dict[str, TaskSet] = {
    "marine_easy": TaskSet("marine_easy", ("3m", "5m", "10m"), tuple(f"{n}m" for n in range(3, 13)), "smax"),
    "marine_hard": TaskSet(
        "marine_hard", ("3m", "5m_vs_6m", "9m_vs_10m"),
        ("3m", "4m", "5m", "10m", "12m", "5m_vs_6m", "7m_vs_8m", "8m_vs_9m", "9m_vs_10m", "10m_vs_11m",
         "10m_vs_12m", "13m_vs_15m"), "smax"),
    "stalker_zealot": TaskSet(
        "stalker_zealot", ("2s3z", "2s4z", "3s5z"),
        tuple(f"{s}s{z}z" for s in range(1, 5) for z in range(3, 6)) + ("4s6z",), "smax"),
    "cn": TaskSet("cn", ("cn-2", "cn-4"), ("cn-2", "cn-3", "cn-4", "cn-5"), "grid"),
    # appendix "MaMuJoCo": joint partitions of HalfCheetah, sources then the unseen ones (MamujocoTask)
    "halfcheetah": TaskSet(
        "halfcheetah", ("hc-3-3", "hc-2-2-2", "hc-1-1-1-1-1-1"),
        ("hc-3-3", "hc-2-2-2", "hc-1-1-1-1-1-1", "hc-6", "hc-2-4", "hc-1-2-3", "hc-1-1-4", "hc-1-1-2-2", "hc-1-1-1-3"),
        "mamujoco"),
}
CN_QUALITIES = ("expert", "medium")
MAMUJOCO_QUALITIES = ("medium",)    # the paper's HalfCheetah data: 100 medium trajectories per source task


def env_family(env: str) -> str:
    """The kind of world a simulator is: "starcraft" (smax, smac), "cn" (grid, mpe) or "mamujoco";
    simulators of one family run the same task names."""
    return "cn" if env in CN_ENVS else "mamujoco" if env == "mamujoco" else "starcraft"

# SMAC-v2 on SMAX (paper appendix "SMAC-V2", tables tab:smacv2_race_configs and tab:smacv2): a race's
# unit types drawn per episode with these weights, the same types for the enemies, SMAX's
# surround-or-reflect start positions (p = 0.5, as the paper's).  The paper's weights are 0.45 / 0.45
# plus 0.10 of a unit SMAX lacks (medivac, colossus, baneling; SMAX has no shields or healing either):
# the two SMAX units of each race, renormalised to 0.5 / 0.5 (module docstring).
SMACV2_RACES = {"terran": {"marine": 0.5, "marauder": 0.5}, "protoss": {"stalker": 0.5, "zealot": 0.5},
                "zerg": {"zergling": 0.5, "hydralisk": 0.5}}
SMACV2_NAME = re.compile(r"(terran|protoss|zerg)_(\d+)_vs_(\d+)")
SMACV2_QUALITIES = ("medium", "medium-replay")          # the paper's SMAC-v2 datasets (tab:smacv2_dataset_quality)
SMACV2_NVSM = ("SMAC-v2 maps on SMAX must be n_vs_n: SMAX's unit-type generator copies the allies' types to the "
               "enemies and leaves any extra enemy a marine (its `.at[].set()` result is discarded), so {name} "
               "would not draw its extra enemies from the race; the paper's SMAC-v2 tasks are all n_vs_n")
TASK_SETS.update({race: TaskSet(race, tuple(f"{race}_{n}_vs_{n}" for n in (3, 5, 10)),
                                tuple(f"{race}_{n}_vs_{n}" for n in range(3, 13)), "smax") for race in SMACV2_RACES})


def env_qualities(env: str) -> tuple[str, ...]:
    """The dataset qualities of a simulator: CN worlds have expert and medium only (paper, CN table),
    MaMuJoCo medium only (paper, HalfCheetah data table)."""
    return {"cn": CN_QUALITIES, "mamujoco": MAMUJOCO_QUALITIES}.get(env_family(env), QUALITIES)


def task_qualities(task: "Task") -> tuple[str, ...]:
    """The dataset qualities of a task: its simulator's, SMAC-v2 maps medium and medium-replay only."""
    return SMACV2_QUALITIES if task.race else env_qualities(task.env)


def _choice(value, valid, what: str):
    """Return ``value`` if it is one of ``valid``, else raise a ValueError listing the valid ones."""
    if value not in valid:
        raise ValueError(f"unknown {what} {value!r}; valid: {', '.join(map(str, valid))}")
    return value


def _starcraft_units(name: str) -> tuple[list[str], list[str]]:
    """Unit lists (allies, enemies) of a map name: ``3m``, ``5m_vs_6m``, ``2s3z``."""
    if m := re.fullmatch(r"(\d+)m(?:_vs_(\d+)m)?", name):
        return ["marine"] * int(m[1]), ["marine"] * int(m[2] or m[1])
    m = re.fullmatch(r"(\d+)s(\d+)z", name)
    units = ["stalker"] * int(m[1]) + ["zealot"] * int(m[2])
    return units, list(units)


def _gather(x, idx: np.ndarray):
    """``x[..., idx]`` for numpy arrays and torch tensors alike."""
    if isinstance(x, np.ndarray):
        return x[..., idx]
    import torch
    return x[..., torch.as_tensor(idx, device=x.device)]


# ----------------------------------------------------------------------------------------------
# Tasks
# ----------------------------------------------------------------------------------------------
class Task:
    """One map / scenario.  Subclasses set the sizes and index maps; :meth:`rollout` is shared.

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
        return _gather(obs, self.own_idx), _gather(obs, self.oa_idx), _gather(obs, self.en_idx)

    def split_state(self, state):
        raise NotImplementedError

    def _simulator(self, n_envs: int) -> "_Simulator":
        raise NotImplementedError

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.name!r}, N={self.n_agents}, K_e={self.n_entities}, A={self.n_actions})"

    def rollout(self, policy: "Policy", n_episodes: int, seed: int, progress: bool = True, n_envs: int = 32):
        """Run ``n_episodes`` episodes, ``n_envs`` at a time, and record them in the ODIS layout.

        Returns ``(episodes, stats)``.  ``episodes`` has the keys of :data:`DATA_KEYS`, each
        ``[E, T+1, ...]`` with T the longest episode: step t < len holds the transition taken at t;
        index len holds the observation, state and available actions after the last step so a
        timed-out episode can bootstrap; everything later is zero. As in PyMARL/ODIS files,
        ``filled`` is 1 on slots 0..len (the transitions and that last slot): see :func:`real_steps`.
        ``terminated`` is 1 only on a true end (win or loss), never on a timeout (except in the grid
        world, whose files mark the timeout too: ``GRID_TIMEOUT_TERMINATES``).  ``stats`` has the
        mean return, win rate (CN: success rate) and length, plus the per-episode arrays.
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
        episodes = _concat(batches)
        returns, wins, lengths = np.concatenate(returns), np.concatenate(wins), np.concatenate(lengths)
        stats = {"return": float(returns.mean()), "win_rate": float(wins.mean()), "length": float(lengths.mean()),
                 "episodes": int(len(returns)), "returns": returns, "wins": wins, "lengths": lengths}
        return episodes, stats


class _Simulator(Protocol):
    """Batched simulator used by :meth:`Task.rollout` (numpy in, numpy out)."""
    n_envs: int

    def reset(self, seed: int, ids: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]: ...
    # -> obs [E,N,D], state [E,S], avail [E,N,A]

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, ...]: ...
    # -> obs, state, avail, reward [E], done [E], ended [E] (recorded as terminated), won [E]

    def close(self) -> None: ...


def _run_batch(task: Task, sim: _Simulator, policy: "Policy", seed: int, ids: np.ndarray):
    """One lock-step batch of episodes; steps only until the longest one ends (no fixed padding).
    A continuous task's policy returns float actions [E, N, Ko] (avail: the agents' real action
    slots) and the batch has the keys of :data:`CONTINUOUS_KEYS`."""
    E, N, A = sim.n_envs, task.n_agents, task.n_actions
    obs, state, avail = sim.reset(seed, ids)
    rec = {k: [] for k in ("obs", "state", "avail_actions", "actions", "reward", "terminated")}
    active = np.ones(E, bool)
    length = np.zeros(E, np.int64)
    ret = np.zeros(E, np.float64)
    won = np.zeros(E, bool)
    t = 0
    while active.any() and t < task.episode_limit:
        actions = np.asarray(policy.act(obs, state, avail, t, active.copy()), np.float32 if task.continuous else np.int64)
        if task.continuous:
            if not (np.abs(actions[active]) <= 1).all() or (actions * (avail == 0))[active].any():
                raise RuntimeError(f"{task.name}: policy gave an action outside [-1, 1] or on a padded slot at step {t}")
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


def _concat(parts: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """Concatenate episode dicts along episodes, zero-padding time to the longest (filled=0 there)."""
    T = max(p["filled"].shape[1] for p in parts)
    out = {}
    for k in parts[0]:
        arrs = [p[k] for p in parts]
        arrs = [np.pad(a, [(0, 0), (0, T - a.shape[1])] + [(0, 0)] * (a.ndim - 2)) for a in arrs]
        out[k] = np.concatenate(arrs, 0)
    return out


# ---- StarCraft: SMAX and SMAC ----------------------------------------------------------------
# SMAX unit constants (jaxmarl 0.2.0 smax_env.SMAX defaults; a test checks they match), by type id.
SMAX_TYPES = ("marine", "marauder", "stalker", "zealot", "zergling", "hydralisk")
SMAX_UNITS = {
    "attack": np.array([9.0, 10.0, 13.0, 8.0, 5.0, 12.0]),
    "range": np.array([5.0, 6.0, 6.0, 2.0, 2.0, 5.0]),
    "sight": np.array([9.0, 10.0, 10.0, 9.0, 8.0, 9.0]),
    "health": np.array([45.0, 125.0, 160.0, 150.0, 35.0, 80.0]),
    "cooldown": np.array([0.61, 1.07, 1.87, 0.86, 0.5, 0.59]),
    "speed": np.array([3.15, 2.25, 4.13, 3.15, 4.13, 3.15]),
}
SMAX_MAP_SIZE = 32.0
SMAX_REWARD_SCALE = 10.0  # SMAX's return is at most 2 (damage 1 + win 1); x10 puts it on SMAC's 0-20 scale


class SmaxTask(Task):
    """A StarCraft map in SMAX (jaxmarl ``HeuristicEnemySMAX``: allies learn, enemies scripted).

    Observation of ally i (stored as-is): other allies (13 features each, index order skipping i),
    enemies 0..K-1 (13 each: health, dx/sight, dy/sight, last move x/y, last attack, cooldown,
    6 type bits; zeros when unseen or dead), own features (10: health, x/32, y/32, cooldown,
    6 type bits).  Actions: 0-3 moves (+y, +x, -y, -x), 4 stop, 5+j attack enemy j.
    State (12 per unit): [health, x, y, cooldown (s), 6 type bits] of every unit (allies, then
    enemies) followed by the team ids and type ids of all units; :meth:`split_state` gathers the
    12 values of each unit and rescales x, y by 1/32 and clips the cooldown at 0 (SMAX lets it run
    negative), the only arithmetic.  Rewards are scaled by ``SMAX_REWARD_SCALE``.

    SMAC-v2 maps ``<race>_<n>_vs_<n>`` (``race`` set, ``unit_types`` None): SMAX's SMAC-v2 scenario
    (surround-or-reflect start positions) with the unit types drawn per episode from
    ``SMACV2_RACES[race]`` (:func:`race_unit_types`), the same for both teams.  Tokens and state are laid
    out as above -- every unit's 6 type bits are in the observation, its type id in the state -- so the
    same decomposition serves; :meth:`unit_kinds` reads an episode's types from its state.  Episode
    limit: SMAX's 100 steps (50 s of game time), as SMAX's own smacv2 scenarios use.
    """

    env = "smax"
    n_base_actions = 5
    entity_actions = True
    episode_limit = 100
    d_state_ally = d_state_en = 12

    def __init__(self, name: str):
        if m := SMACV2_NAME.fullmatch(name):
            if m[2] != m[3]:
                raise ValueError(SMACV2_NVSM.format(name=name))
            self.race, self.unit_types = m[1], None
            self.n_agents = self.n_entities = int(m[2])
        else:
            allies, enemies = _starcraft_units(name)
            self.n_agents, self.n_entities = len(allies), len(enemies)
            self.unit_types = np.array([SMAX_TYPES.index(u) for u in allies + enemies], np.uint8)
        self.name = name
        N, K, M = self.n_agents, self.n_entities, self.n_agents + self.n_entities
        self.obs_dim = 13 * (N - 1) + 13 * K + 10
        self.state_dim = 12 * M
        self.oa_idx = np.arange(13 * (N - 1)).reshape(N - 1, 13)
        self.en_idx = 13 * (N - 1) + np.arange(13 * K).reshape(K, 13)
        self.own_idx = np.arange(self.obs_dim - 10, self.obs_dim)
        unit = np.arange(M)[:, None]
        self._state_idx = np.concatenate([10 * unit + np.arange(10), 10 * M + unit, 11 * M + unit], 1)

    def split_state(self, state):
        units = _gather(state, self._state_idx)                     # [..., M, 12]
        scale = np.ones(12, np.float32)
        scale[1:3] = 1.0 / SMAX_MAP_SIZE
        lower = np.full(12, -np.inf, np.float32)
        lower[3] = 0.0
        if isinstance(units, np.ndarray):
            units = np.maximum(units * scale, lower)
        else:
            import torch
            units = torch.maximum(units * torch.as_tensor(scale, device=units.device),
                                  torch.as_tensor(lower, device=units.device))
        return units[..., : self.n_agents, :], units[..., self.n_agents:, :]

    def unit_kinds(self, state: np.ndarray) -> np.ndarray:
        """state [..., state_dim] -> the type id of every unit (allies, then enemies), int [..., M];
        SMAX keeps a dead unit's type id in the state."""
        M = self.n_agents + self.n_entities
        return np.rint(state[..., 11 * M:]).astype(np.int64)

    def _simulator(self, n_envs: int):
        return _SmaxSimulator(self, n_envs)


def race_unit_types(race: str, n_allies: int, n_enemies: int):
    """A jaxmarl ``Distribution`` for ``SMAX.unit_type_generator``: ``generate(key)`` draws the allies'
    types from ``SMACV2_RACES[race]`` and gives the enemies the same (uint8 [n_allies + n_enemies]);
    n_vs_n only (``SMACV2_NVSM``)."""
    if n_allies != n_enemies:
        raise ValueError(SMACV2_NVSM.format(name=f"{race}_{n_allies}_vs_{n_enemies}"))
    jax, _ = _jax()
    import jax.numpy as jnp
    from jaxmarl.environments.smax.distributions import Distribution

    weights = SMACV2_RACES[_choice(race, tuple(SMACV2_RACES), "race")]
    types = jnp.array([SMAX_TYPES.index(u) for u in weights], jnp.uint8)
    p = jnp.array(list(weights.values()), jnp.float32)

    class RaceUnitTypes(Distribution):
        def generate(self, key):
            allies = jax.random.choice(key, types, (self.n_allies,), p=p)
            return jnp.concatenate([allies, allies]).astype(jnp.uint8)

    return RaceUnitTypes(n_allies, n_enemies, SMAX_MAP_SIZE, SMAX_MAP_SIZE)


@contextlib.contextmanager
def _quiet_stdout():
    """Silence stdout at the file-descriptor level (an import inside jaxmarl resets sys.stdout,
    so contextlib.redirect_stdout does not catch its prints)."""
    sys.stdout.flush()
    saved = os.dup(1)
    with open(os.devnull, "w") as null:
        os.dup2(null.fileno(), 1)
    try:
        yield
    finally:
        sys.stdout.flush()
        os.dup2(saved, 1)
        os.close(saved)


def _jax():
    """Import jax + jaxmarl on first use (silencing jaxmarl's import prints), with a persistent
    compilation cache in ``$STAIRS_JAX_CACHE`` (default ``~/.cache/stairs/jax``)."""
    with _quiet_stdout():
        import jax
        import jaxmarl
    if not getattr(_jax, "configured", False):
        cache = os.environ.get("STAIRS_JAX_CACHE", str(Path.home() / ".cache" / "stairs" / "jax"))
        jax.config.update("jax_compilation_cache_dir", cache)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
        _jax.configured = True
    return jax, jaxmarl


@functools.lru_cache(maxsize=None)
def _smax_functions(name: str):
    """jit(vmap(.)) reset and step for one map, compiled once per batch shape."""
    jax, jaxmarl = _jax()
    import jax.numpy as jnp
    from jaxmarl.environments.smax import Scenario

    task = get_task(name, "smax")
    N, M, smacv2 = task.n_agents, task.n_agents + task.n_entities, task.race is not None
    types = jnp.zeros(M, jnp.uint8) if smacv2 else jnp.asarray(task.unit_types)
    env = jaxmarl.make("HeuristicEnemySMAX", scenario=Scenario(types, N, task.n_entities, smacv2, smacv2))
    if smacv2:   # read when reset is first traced (jit below), so it must be in place before
        env._env.unit_type_generator = race_unit_types(task.race, N, task.n_entities)

    def view(obs, state):
        avail = env.get_avail_actions(state)
        return (jnp.stack([obs[a] for a in env.agents]), obs["world_state"],
                jnp.stack([avail[a] for a in env.agents]).astype(jnp.int32))

    def reset(key):
        obs, state = env.reset(key)
        return view(obs, state), state

    def step(key, state, actions):
        obs, state, reward, dones, _ = env.step_env(key, state, {a: actions[i] for i, a in enumerate(env.agents)})
        alive = state.state.unit_alive
        ally_alive, enemy_alive = alive[:N].any(), alive[N:].any()
        won = ally_alive & ~enemy_alive
        ended = ~ally_alive | ~enemy_alive
        return view(obs, state) + (reward[env.agents[0]] * SMAX_REWARD_SCALE, dones["__all__"], ended, won), state

    keys = lambda seed, ids, t: jax.vmap(lambda i: jax.random.fold_in(jax.random.fold_in(jax.random.PRNGKey(seed), i), t))(ids)
    return jax, jax.jit(jax.vmap(reset)), jax.jit(jax.vmap(step)), jax.jit(keys)


class _SmaxSimulator:
    def __init__(self, task: SmaxTask, n_envs: int):
        self.n_envs = n_envs
        self.jax, self._reset, self._step, self._keys = _smax_functions(task.name)

    def reset(self, seed, ids):
        self.seed, self.ids, self.t = seed, self.jax.numpy.asarray(ids), 0
        view, self.state = self._reset(self._keys(seed, self.ids, 0))
        return tuple(np.array(x) for x in self.jax.device_get(view))

    def step(self, actions):
        self.t += 1
        out, self.state = self._step(self._keys(self.seed, self.ids, self.t), self.state, actions.astype(np.int32))
        return tuple(np.array(x) for x in self.jax.device_get(out))

    def close(self):
        pass


# SMAC episode limits of the maps shipped with smac (smac_maps.py); other maps (the ODIS extra
# maps) take theirs from the simulator once StarCraft II runs.
SMAC_LIMITS = {"3m": 60, "8m": 120, "25m": 150, "5m_vs_6m": 70, "8m_vs_9m": 120, "10m_vs_11m": 150,
               "27m_vs_30m": 180, "2s3z": 120, "3s5z": 150}
SMAC_INSTALL = ("the SMAC adapter needs the real StarCraft II: `pip install pysc2 "
                "git+https://github.com/oxwhirl/smac.git`, StarCraft II (4.10) with the SMAC maps, and "
                "SC2PATH pointing at it; or use env='smax', the embedded stand-in")


class SmacTask(Task):
    """A map of the real SMAC (StarCraft II), with the observation layout of the ODIS files
    (SPEC-NOTES sec. 3): ``[move 4 | K_e enemies x nf | N-1 allies x nf | own]``, nf = 5 for marines
    (visible/available, distance, rel x, rel y, health), 8 on stalker-zealot maps (+ shield, 2 type
    bits), own = health (+ shield, type bits).  Own token = move feats + own feats.  Actions: 0 no-op,
    1 stop, 2-5 moves, 6+j attack enemy j.

    State: ``[N x ally (health, cooldown, rel x, rel y [, shield, types]) | K_e x enemy (health,
    rel x, rel y [, shield, types]) | N x n_actions last actions]``.  The last-action one-hots depend
    on K_e, so :meth:`split_state` folds them into set-wide sizes: an ally gets its 6 non-attack
    bits plus one "attacked" bit (the sum of its attack bits); enemy j gets the number of allies that
    attacked it (a sum).  Those two sums are the only arithmetic; who attacked whom is dropped.
    Decomposition and loading need nothing installed; only :meth:`rollout` needs StarCraft II.
    """

    env = "smac"
    n_base_actions = 6
    entity_actions = True

    def __init__(self, name: str):
        allies, enemies = _starcraft_units(name)
        self.name, self.n_agents, self.n_entities = name, len(allies), len(enemies)
        N, K = self.n_agents, self.n_entities
        extra = 0 if set(allies + enemies) == {"marine"} else 3      # shield + 2 unit-type bits
        nf, own = 5 + extra, 1 + extra
        self.obs_dim = 4 + K * nf + (N - 1) * nf + own
        self.en_idx = 4 + np.arange(K * nf).reshape(K, nf)
        self.oa_idx = 4 + K * nf + np.arange((N - 1) * nf).reshape(N - 1, nf)
        self.own_idx = np.concatenate([np.arange(4), np.arange(self.obs_dim - own, self.obs_dim)])
        self._ally_f, self._en_f = 4 + extra, 3 + extra
        self.state_dim = N * self._ally_f + K * self._en_f + N * self.n_actions
        self.d_state_ally, self.d_state_en = self._ally_f + 7, self._en_f + 1
        self.episode_limit = SMAC_LIMITS.get(name, 0)  # 0: unknown until the simulator runs

    def split_state(self, state):
        N, K, A, B = self.n_agents, self.n_entities, self.n_actions, self.n_base_actions
        a_end = N * self._ally_f
        e_end = a_end + K * self._en_f
        ally = _gather(state, np.arange(a_end).reshape(N, self._ally_f))
        enemy = _gather(state, a_end + np.arange(K * self._en_f).reshape(K, self._en_f))
        last = _gather(state, e_end + np.arange(N * A).reshape(N, A))   # [..., N, A]
        attacked = last[..., B:]                                         # [..., N, K]
        cat = np.concatenate if isinstance(state, np.ndarray) else __import__("torch").cat
        ally = cat([ally, last[..., :B], attacked.sum(-1, keepdims=True)], -1)
        enemy = cat([enemy, attacked.sum(-2)[..., None]], -1)
        return ally, enemy

    def _simulator(self, n_envs: int):
        return _SmacSimulator(self, n_envs)


class _SmacSimulator:
    """Sequential StarCraft II instances behind the batched interface."""

    def __init__(self, task: SmacTask, n_envs: int):
        try:
            from smac.env import StarCraft2Env
        except ImportError as e:
            raise RuntimeError(f"{task.name}: {SMAC_INSTALL} ({e})") from e
        self.task, self.n_envs, self.make, self.envs = task, n_envs, StarCraft2Env, None
        self.done = np.zeros(n_envs, bool)

    def _view(self):
        return (np.stack([np.stack(e.get_obs()) for e in self.envs]).astype(np.float32),
                np.stack([e.get_state() for e in self.envs]).astype(np.float32),
                np.stack([np.array(e.get_avail_actions()) for e in self.envs]).astype(np.int32))

    def reset(self, seed, ids):
        if self.envs is None:  # smac seeds a game once, at launch: one seed per instance, not per episode
            self.envs = [self.make(map_name=self.task.name, seed=seed * 1000 + k) for k in range(self.n_envs)]
            self.task.episode_limit = self.envs[0].episode_limit
        for env in self.envs:
            env.reset()
        self.done[:] = False
        return self._view()

    def step(self, actions):
        out = np.zeros((4, self.n_envs))
        for k, env in enumerate(self.envs):
            if not self.done[k]:
                reward, terminated, info = env.step(actions[k].tolist())
                timeout = bool(info.get("episode_limit", False))
                out[:, k] = reward, terminated, terminated and not timeout, info.get("battle_won", False)
                self.done[k] |= bool(terminated)
        obs, state, avail = self._view()
        return obs, state, avail, out[0], out[1] > 0, out[2] > 0, out[3] > 0

    def close(self):
        for env in self.envs or []:
            env.close()


# ---- MPE cooperative navigation ---------------------------------------------------------------
class MpeTask(Task):
    """cn-N: ``mpe2.simple_spread_v3`` with N agents and N landmarks, 25 steps, discrete actions
    (0 no-op, 1 -x, 2 +x, 3 -y, 4 +y), reward = mean of the agents' rewards (local_ratio 0.5).

    Observation (6N): own velocity, own position, landmarks minus own position (N x 2), other agents
    minus own position (N-1 x 2), their communication (N-1 x 2, always 0).  Tokens: own = velocity +
    position (4); landmark j = its relative position (2); other agent k = its relative position and
    its communication slot (4).  State = ``env.state()`` (all agents' observations concatenated);
    :meth:`split_state` gives agent i its own velocity and position (4, gathered) and landmark j its
    absolute position (2: agent 0's relative position plus agent 0's position, the one sum).
    A "win" is a success: every landmark has an agent within 0.1 at the end of the episode.
    """

    env = "mpe"
    n_base_actions = 5
    entity_actions = False
    episode_limit = 25
    d_state_ally, d_state_en = 4, 2

    def __init__(self, name: str):
        N = int(name.split("-")[1])
        self.name, self.n_agents, self.n_entities = name, N, N
        self.obs_dim, self.state_dim = 6 * N, 6 * N * N
        self.own_idx = np.arange(4)
        self.en_idx = 4 + np.arange(2 * N).reshape(N, 2)
        k = np.arange(N - 1)[:, None]
        self.oa_idx = np.concatenate([4 + 2 * N + 2 * k + np.arange(2), 4 * N + 2 + 2 * k + np.arange(2)], 1)

    def split_state(self, state):
        N = self.n_agents
        ally = _gather(state, 6 * N * np.arange(N)[:, None] + np.arange(4))
        landmarks = _gather(state, self.en_idx) + _gather(state, np.array([2, 3]))[..., None, :]
        return ally, landmarks

    def make_env(self):
        from mpe2 import simple_spread_v3
        return simple_spread_v3.parallel_env(N=self.n_agents, max_cycles=self.episode_limit,
                                             continuous_actions=False, local_ratio=0.5)

    def _simulator(self, n_envs: int):
        return _MpeSimulator(self, n_envs)


def cn_success(task: MpeTask, obs: np.ndarray) -> np.ndarray:
    """obs [E, N, obs_dim] -> [E] bool: every landmark within 0.1 of some agent."""
    _, _, landmarks = task.split_obs(obs)                        # [E, N(agents), K, 2] relative
    return (np.linalg.norm(landmarks, axis=-1).min(1) < 0.1).all(-1)


class _MpeSimulator:
    """A list of PettingZoo parallel envs stepped in lock-step (pure-Python physics)."""

    def __init__(self, task: MpeTask, n_envs: int):
        self.task, self.n_envs = task, n_envs
        self.envs = [task.make_env() for _ in range(n_envs)]
        self.agents = self.envs[0].possible_agents

    def _view(self, obs_dicts):
        obs = np.stack([np.stack([o[a] for a in self.agents]) for o in obs_dicts]).astype(np.float32)
        state = np.stack([env.state() for env in self.envs]).astype(np.float32)
        return obs, state, np.ones((self.n_envs, self.task.n_agents, self.task.n_actions), np.int32)

    def reset(self, seed, ids):
        self.last = [env.reset(seed=int(seed * 1_000_003 + i) % 2**31)[0] for env, i in zip(self.envs, ids)]
        return self._view(self.last)

    def step(self, actions):
        reward, done = np.zeros(self.n_envs), np.zeros(self.n_envs, bool)
        for k, env in enumerate(self.envs):
            if env.agents:
                obs, rew, term, trunc, _ = env.step({a: int(actions[k, i]) for i, a in enumerate(self.agents)})
                self.last[k] = obs
                reward[k] = np.mean([rew[a] for a in self.agents])
                done[k] = all(term[a] or trunc[a] for a in self.agents)
        obs, state, avail = self._view(self.last)
        return obs, state, avail, reward, done, np.zeros(self.n_envs, bool), cn_success(self.task, obs)

    def close(self):
        for env in self.envs:
            env.close()


# ---- grid cooperative navigation (the paper's CN) -----------------------------------------------
# SPEC-NOTES sec. 5 (the public code's map table): task -> (grid side, sight, episode limit).
GRID_TASKS = {"cn-2": (6, 5, 50), "cn-3": (8, 7, 50), "cn-4": (10, 9, 50), "cn-5": (12, 11, 50),
              "cn-6": (15, 14, 50), **{f"cn-{n}": (15, 14, 70) for n in range(7, 11)},
              "cn-11": (18, 17, 70), "cn-12": (18, 17, 70), "cn-15": (20, 19, 80)}
GRID_REACH = 2                                          # Chebyshev distance at which an agent covers a landmark
GRID_MOVES = np.array([[0, 0], [-1, 0], [1, 0], [0, -1], [0, 1]])   # none, north, south, west, east; (row, col)
GRID_TIMEOUT_TERMINATES = True                          # as in the ODIS CN files (module docstring)


class GridTask(Task):
    """cn-N in the grid world of the paper's CN table and the ODIS CN files (SPEC-NOTES sec. 5).

    N agents and N landmarks on a ``size`` x ``size`` grid of (row, col) cells.  Reset
    (:meth:`random_layout`): agents on distinct uniform cells, then landmarks on distinct uniform
    cells out of every agent's reach (Chebyshev distance > ``GRID_REACH``).  Actions: 0 none,
    1 north (row - 1), 2 south, 3 west (col - 1), 4 east; a move off the grid is unavailable (sent
    anyway, it acts as none, as in the public world).  Moves are simultaneous and resolved in one
    pass over the target cells: a staying agent targets its own cell, and every cell targeted by two
    or more agents blocks all of them (they stay).  Nothing else blocks, which the data confirm: an
    agent enters a cell its occupant leaves in the same step (116 steps of the cn-2 expert file, which
    the tests replay), two agents may swap cells, and an agent may enter the cell of a blocked agent,
    after which the two share it (the authors' cn-2 medium, cn-4 expert and cn-4 medium files hold
    3,337 / 7,230 / 127,648 swaps and 0 / 5,050 / 57,592 shared-cell steps; all of their steps are
    reproduced by this world).

    Observation of agent i (4N): ``[own (row, col), other agents (index order, skipping i),
    landmarks]``, each coordinate + 1; an entity farther than ``sight`` (Chebyshev) reads (0, 0).
    State (4N): all agents' then all landmarks' (row + 1, col + 1).  Tokens, pure gathers: own (2),
    other agent k (2), landmark j (2); :meth:`split_state` gives the mixer agent i and landmark j (2).
    Success ("win"): the landmarks can be matched one-to-one to agents within reach
    (:func:`grid_success`); reward 1 on that step, else 0.  The episode ends on success or after
    ``episode_limit`` steps; both are recorded as ``terminated`` (``GRID_TIMEOUT_TERMINATES``).
    """

    env = "grid"
    n_base_actions = 5
    entity_actions = False
    d_state_ally = d_state_en = 2

    def __init__(self, name: str):
        self.size, self.sight, self.episode_limit = GRID_TASKS[name]
        N = int(name.split("-")[1])
        self.name, self.n_agents, self.n_entities = name, N, N
        self.obs_dim = self.state_dim = 4 * N
        self.own_idx = np.arange(2)
        self.oa_idx = 2 + np.arange(2 * (N - 1)).reshape(N - 1, 2)
        self.en_idx = 2 * N + np.arange(2 * N).reshape(N, 2)

    def split_state(self, state):
        N = self.n_agents
        return _gather(state, np.arange(2 * N).reshape(N, 2)), _gather(state, 2 * N + np.arange(2 * N).reshape(N, 2))

    def positions(self, state: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """state [..., 4N] -> 0-based cells of the agents and of the landmarks, int [..., N, 2] each."""
        cells = np.rint(state).astype(np.int64).reshape(*state.shape[:-1], 2 * self.n_agents, 2) - 1
        return cells[..., : self.n_agents, :], cells[..., self.n_agents:, :]

    def random_layout(self, rng: np.random.Generator) -> np.ndarray:
        """One reset state [4N].  Drawing without replacement is the public world's rejection
        sampling of empty cells; a layout leaving fewer than N cells out of reach is drawn again."""
        G, N = self.size, self.n_agents
        cells = np.stack(np.divmod(np.arange(G * G), G), -1)                     # [G*G, 2] (row, col)
        while True:
            agents = cells[rng.choice(G * G, N, replace=False)]
            free = np.flatnonzero((np.abs(cells[:, None] - agents).max(-1) > GRID_REACH).all(1))
            if len(free) >= N:
                landmarks = cells[rng.choice(free, N, replace=False)]
                return (np.concatenate([agents, landmarks]).ravel() + 1).astype(np.float32)

    def make_env(self) -> "GridParallelEnv":
        return GridParallelEnv(self)

    def _simulator(self, n_envs: int):
        return _GridSimulator(self, n_envs)


def grid_success(agents: np.ndarray, landmarks: np.ndarray) -> np.ndarray:
    """agents, landmarks [E, N, 2] -> [E] bool: a one-to-one matching of landmarks to agents within
    reach exists (maximum matching on the within-reach matrix, as the public world's Munkres)."""
    from scipy.optimize import linear_sum_assignment

    near = np.abs(agents[:, :, None] - landmarks[:, None]).max(-1) <= GRID_REACH   # [E, N agents, K]
    won = near.any(1).all(1) & near.any(2).all(1)                                   # necessary: all covered
    for e in np.flatnonzero(won):
        rows, cols = linear_sum_assignment(near[e], maximize=True)
        won[e] = near[e, rows, cols].all()
    return won


class _GridSimulator:
    """The grid world for ``n_envs`` episodes at once, on int arrays [E, N, 2] of cells."""

    def __init__(self, task: GridTask, n_envs: int):
        self.task, self.n_envs = task, n_envs
        N = task.n_agents       # entity order of agent i's observation: itself, the other agents, the landmarks
        self._order = np.array([[i, *(k for k in range(N) if k != i), *range(N, 2 * N)] for i in range(N)])

    def reset(self, seed, ids):
        return self.reset_to(np.stack([self.task.random_layout(np.random.default_rng((seed, int(i)))) for i in ids]))

    def reset_to(self, state: np.ndarray):
        """Start every episode in a given state [E, 4N] (a dataset's first states, say)."""
        self.agents, self.landmarks = self.task.positions(np.asarray(state))
        self.t = 0
        return self._view()

    def _avail(self) -> np.ndarray:
        ahead = self.agents[:, :, None, :] + GRID_MOVES                               # [E, N, 5, 2]
        return ((ahead >= 0) & (ahead < self.task.size)).all(-1).astype(np.int32)

    def _view(self):
        E, N = self.agents.shape[:2]
        cells = np.concatenate([self.agents, self.landmarks], 1)                      # [E, 2N, 2]
        seen = cells[:, self._order]                                                   # [E, N, 2N, 2]
        near = np.abs(seen - self.agents[:, :, None]).max(-1) <= self.task.sight       # [E, N, 2N]
        obs = ((seen + 1) * near[..., None]).reshape(E, N, 4 * N)
        return obs.astype(np.float32), (cells.reshape(E, 4 * N) + 1).astype(np.float32), self._avail()

    def step(self, actions):
        moves = np.where(np.take_along_axis(self._avail(), actions[..., None], -1)[..., 0] > 0, actions, 0)
        target = self.agents + GRID_MOVES[moves]                                      # [E, N, 2]
        shared = (target[:, :, None] == target[:, None]).all(-1).sum(-1) > 1          # [E, N]: cell targeted twice
        self.agents = np.where(shared[..., None], self.agents, target)
        self.t += 1
        won = grid_success(self.agents, self.landmarks)
        done = won | (self.t >= self.task.episode_limit)
        return (*self._view(), won.astype(np.float64), done, done if GRID_TIMEOUT_TERMINATES else won, won)

    def close(self):
        pass


class GridParallelEnv(ParallelEnv):
    """The grid world as a PettingZoo ``ParallelEnv`` (one episode; ``parallel_api_test`` passes):
    agents ``agent_0 ..``, Box observations (the 4N vector), Discrete(5) actions with
    ``infos[agent]["action_mask"]``, ``state()``.  The shared reward goes to every agent; success
    terminates all agents, the episode limit truncates them (PettingZoo keeps the two apart)."""

    metadata = {"name": "grid_cn_v0", "render_modes": []}

    def __init__(self, task: GridTask):
        self.task, self.render_mode = task, None
        self.possible_agents = [f"agent_{i}" for i in range(task.n_agents)]
        self.agents = []
        self._obs_space = spaces.Box(0.0, float(task.size), (task.obs_dim,), np.float32)
        self._act_space = spaces.Discrete(task.n_actions)
        self._sim, self._rng = _GridSimulator(task, 1), np.random.default_rng()

    def observation_space(self, agent):
        return self._obs_space

    def action_space(self, agent):
        return self._act_space

    def _dicts(self, obs, avail):
        return ({a: obs[0, i] for i, a in enumerate(self.agents)},
                {a: {"action_mask": avail[0, i].astype(np.int8)} for i, a in enumerate(self.agents)})

    def reset(self, seed=None, options=None):
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        self.agents = list(self.possible_agents)
        obs, self._state, avail = self._sim.reset_to(self.task.random_layout(self._rng)[None])
        return self._dicts(obs, avail)

    def step(self, actions):
        act = np.array([[int(actions.get(a, 0)) for a in self.possible_agents]])
        obs, self._state, avail, reward, done, _, won = self._sim.step(act)
        rewards = {a: float(reward[0]) for a in self.agents}
        terms = {a: bool(won[0]) for a in self.agents}
        truncs = {a: bool(done[0] and not won[0]) for a in self.agents}
        observations, infos = self._dicts(obs, avail)
        if done[0]:
            self.agents = []
        return observations, rewards, terms, truncs, infos

    def state(self):
        return self._state[0]


# ---- MaMuJoCo HalfCheetah (the paper's appendix "MaMuJoCo") -----------------------------------
# The six joints in the paper's order ('bfoot', 'bshin', 'bthigh', 'ffoot', 'fshin', 'fthigh'), which is
# also the order of assignment: a task (a, b, ...) gives agent 0 the first a joints, agent 1 the next b,
# ... This order (not the robot's chain bthigh, bshin, bfoot, fthigh, fshin, ffoot) is the one whose
# observation sizes are the paper's task table for all nine partitions (a test checks it; the chain
# order would give (2,4) 8, 12 and (1,2,3) 6, 6, 8 where the paper has 6, 10 and 4, 8, 8).
HC_JOINTS = ("bfoot", "bshin", "bthigh", "ffoot", "fshin", "fthigh")
# the kinematic graph of gymnasium_robotics' HalfCheetah (get_parts_and_edges; a test checks it matches)
HC_EDGES = (("bfoot", "bshin"), ("bshin", "bthigh"), ("bthigh", "fthigh"), ("fthigh", "fshin"), ("fshin", "ffoot"))
HC_CHAIN = ("bthigh", "bshin", "bfoot", "fthigh", "fshin", "ffoot")   # the robot's order: actuators 0..5
HC_QPOS = {j: 2 + i for i, j in enumerate(HC_CHAIN)}
# index of a joint's qpos in HalfCheetah-v5's observation (qpos without root x: 8, then qvel: 9);
# its qvel is at HC_QPOS[j] + 9. Root entities of the state: (qpos, qvel) of root z and root angle
# and, for root x, whose position the observation leaves out, (0, qvel).
HC_ROOT = (("root_x", None, 8), ("root_z", 0, 9), ("root_y", 1, 10))


def hc_partition(groups) -> tuple[tuple[str, ...], ...]:
    """Validate a HalfCheetah partition: one tuple of joint names per agent, every joint of
    ``HC_JOINTS`` in exactly one of them. Each agent's joints come back in ``HC_JOINTS`` order (the
    order in which MaMuJoCo lists them in its observation, so own token j carries action j).
    ValueError naming an unknown joint, a joint given twice, a joint given to nobody or an empty agent."""
    seen = {}
    for i, group in enumerate(groups):
        if not group:
            raise ValueError(f"agent {i} of the partition has no joint; each agent needs at least one")
        for j in group:
            _choice(j, HC_JOINTS, "HalfCheetah joint")
            if j in seen:
                raise ValueError(f"joint {j!r} is in the partition twice (agents {seen[j]} and {i})")
            seen[j] = i
    if missing := [j for j in HC_JOINTS if j not in seen]:
        raise ValueError(f"joints {', '.join(missing)} belong to no agent; a partition covers all of {', '.join(HC_JOINTS)}")
    return tuple(tuple(j for j in HC_JOINTS if j in group) for group in groups)


def hc_groups(name: str) -> tuple[tuple[str, ...], ...]:
    """The partition of a task name ``hc-a-b-...``: agents get a, b, ... joints in ``HC_JOINTS`` order."""
    m = re.fullmatch(r"hc((?:-[1-6])+)", name)
    sizes = [int(x) for x in m[1][1:].split("-")] if m else []
    if not m or sum(sizes) != len(HC_JOINTS):
        raise ValueError(f"{name!r} is not a HalfCheetah partition name hc-a-b-... with sizes summing to 6")
    ends = np.cumsum(sizes)
    return hc_partition([HC_JOINTS[e - n:e] for n, e in zip(sizes, ends)])


class MamujocoTask(Task):
    """hc-a-b-...: gymnasium_robotics ``mamujoco_v1`` HalfCheetah (Gymnasium MuJoCo v5, 1000 steps,
    no termination) with the joints split among agents as the name says (``hc_groups``), agent_obsk = 1.

    Observation of agent i (``make_env``: local_categories (qpos, qvel) at both depths, no global
    categories): (qpos, qvel) of each own joint, then of each joint one edge away, each group in
    ``HC_JOINTS`` order, i.e. 2 x (own + neighbours) values, the sizes of the paper's task table. The
    agents' sizes differ; the dataset stores them zero-padded to ``obs_dim`` (the largest).
    Tokens (``split_obs``): own [..., N, Ko, 2] and other [..., N, Kx, 2] joints, padded to the largest
    counts of the task with ``own_mask`` [N, Ko] / ``other_mask`` [N, Kx] marking the real ones.
    Actions: agent i's vector has one entry per own joint, in own-token order (padded to Ko in files).
    State (``split_state``, for the mixer): the single-agent observation (17); entities = the six
    joints and the three root coordinates (``HC_ROOT``) as (qpos, qvel); agent i's ally features =
    mean qpos and mean qvel of its joints and its share of the joints (n_i / 6).
    What the paper's observation lacks and this one too: the torso (root) state; agents see joints only.
    """

    env = "mamujoco"
    continuous = True
    data_keys = CONTINUOUS_KEYS
    n_base_actions = 0
    entity_actions = False
    episode_limit = 1000
    d_state_ally, d_state_en = 3, 2
    state_dim = 17

    def __init__(self, name: str, groups=None):
        self.name = name
        self.groups = hc_groups(name) if groups is None else hc_partition(groups)
        self.n_agents, self.n_entities = len(self.groups), len(HC_JOINTS) + len(HC_ROOT)
        adjacent = lambda j: {b for a, b in HC_EDGES if a == j} | {a for a, b in HC_EDGES if b == j}
        self.neighbours = tuple(tuple(j for j in HC_JOINTS if j not in g and any(j in adjacent(k) for k in g))
                                for g in self.groups)
        self.obs_sizes = tuple(2 * (len(g) + len(nb)) for g, nb in zip(self.groups, self.neighbours))
        self.obs_dim = max(self.obs_sizes)
        Ko, Kx = max(map(len, self.groups)), max(map(len, self.neighbours))
        self.own_mask = np.array([[k < len(g) for k in range(Ko)] for g in self.groups], bool).reshape(self.n_agents, Ko)
        self.other_mask = np.array([[k < len(nb) for k in range(Kx)] for nb in self.neighbours], bool).reshape(self.n_agents, Kx)
        # obs index of token k's (qpos, qvel): [N, Ko, 2] / [N, Kx, 2]; padded slots read index 0 and are zeroed
        self.own_idx = (2 * np.arange(Ko)[None, :, None] + np.arange(2)) * self.own_mask[..., None]
        n_own = np.array([len(g) for g in self.groups])[:, None, None]
        self.oa_idx = (2 * (n_own + np.arange(Kx)[None, :, None]) + np.arange(2)) * self.other_mask[..., None]
        self.en_idx = np.array([[HC_QPOS[j], HC_QPOS[j] + 9] for j in HC_JOINTS]
                               + [[0 if q is None else q, v] for _, q, v in HC_ROOT])          # [9, 2]
        self.en_keep = np.array([[1.0, 1.0]] * len(HC_JOINTS) + [[float(q is not None), 1.0] for _, q, _ in HC_ROOT])
        member = np.array([[j in g for j in HC_JOINTS] for g in self.groups], float)         # [N, 6]
        self.ally_weights = member / member.sum(1, keepdims=True)

    @property
    def n_actions(self) -> int:
        return self.own_mask.shape[1]

    @property
    def d_own(self) -> int:
        return 2

    @property
    def d_oa(self) -> int:
        return 2

    @property
    def d_en(self) -> int:
        return 0

    def split_obs(self, obs):
        """obs [..., N, obs_dim] (zero-padded) -> own [..., N, Ko, 2], other [..., N, Kx, 2], zero on
        padded slots (numpy or torch)."""
        rows = np.arange(self.n_agents)[:, None, None]
        out = []
        for idx, mask in ((self.own_idx, self.own_mask), (self.oa_idx, self.other_mask)):
            if isinstance(obs, np.ndarray):
                out.append(obs[..., rows, idx] * mask[..., None])
            else:
                import torch
                t = lambda a: torch.as_tensor(a, device=obs.device)
                out.append(obs[..., t(rows), t(idx)] * t(mask[..., None]).to(obs.dtype))
        return tuple(out)

    def split_state(self, state):
        """state [..., 17] -> ally [..., N, 3] (mean qpos, mean qvel of the agent's joints, n_i / 6),
        entities [..., 9, 2] (the joints, then root x / z / angle; root x's position is 0)."""
        keep, w = self.en_keep, self.ally_weights
        if not isinstance(state, np.ndarray):
            import torch
            keep, w = (torch.as_tensor(a, dtype=state.dtype, device=state.device) for a in (keep, w))
        ent = _gather(state, self.en_idx) * keep                                   # [..., 9, 2]
        joints = ent[..., :len(HC_JOINTS), :]                                      # [..., 6, 2]
        share = (w > 0).sum(-1) / len(HC_JOINTS)                                   # [N]
        ally = w @ joints                                                          # [N, 6] @ [..., 6, 2] -> [..., N, 2]
        share = share + 0 * ally[..., 0]                                           # [N] -> [..., N]
        cat = np.concatenate if isinstance(state, np.ndarray) else __import__("torch").cat
        return cat([ally, share[..., None]], -1), ent

    def make_env(self):
        """The MaMuJoCo env of this partition (a PettingZoo ParallelEnv; agent i = ``agent_i``)."""
        from gymnasium_robotics import mamujoco_v1
        parts, edges, globals_ = mamujoco_v1.get_parts_and_edges("HalfCheetah", None)
        node = {n.label: n for n in parts[0]}
        partition = [tuple(node[j] for j in g) for g in self.groups]
        return mamujoco_v1.parallel_env("HalfCheetah", "custom", agent_obsk=1,
                                        agent_factorization={"partition": partition, "edges": edges, "globals": globals_},
                                        local_categories=[["qpos", "qvel"], ["qpos", "qvel"]], global_categories=())

    def local_obs(self, state: np.ndarray) -> np.ndarray:
        """What the agents of ``make_env`` observe, from the single-agent observation: state
        [..., 17] -> obs [..., N, obs_dim], zero-padded (each agent's (qpos, qvel) of its own joints,
        then of its neighbours). Every partition's data is cut from the same states this way."""
        idx = np.zeros((self.n_agents, self.obs_dim), np.int64)
        for i, joints in enumerate(g + nb for g, nb in zip(self.groups, self.neighbours)):
            idx[i, :2 * len(joints)] = [k for j in joints for k in (HC_QPOS[j], HC_QPOS[j] + 9)]
        real = np.arange(self.obs_dim)[None] < np.array(self.obs_sizes)[:, None]     # [N, obs_dim]
        return state[..., idx] * real

    def local_actions(self, action: np.ndarray) -> np.ndarray:
        """The robot's action [..., 6] (actuators in ``HC_CHAIN`` order) -> agents' [..., N, Ko], 0 on padded slots."""
        idx = np.array([[HC_CHAIN.index(g[k]) if k < len(g) else 0 for k in range(self.n_actions)] for g in self.groups])
        return action[..., idx] * self.own_mask

    def record(self, states: np.ndarray, actions: np.ndarray, rewards: np.ndarray, lengths: np.ndarray) -> dict:
        """Episodes of the single-agent robot in this partition's dataset layout (:data:`CONTINUOUS_KEYS`).

        states [E, T1, 17] (slot t < len: the observation the action of step t saw; slot len: the one
        after the last step), actions [E, T1, 6], rewards [E, T1], lengths [E]. As in the discrete
        files: slots 0..len filled, everything later zero, actions and rewards on slots t < len,
        ``terminated`` never set (HalfCheetah has no terminal state; an episode ends at its limit)."""
        T1 = states.shape[1]
        upto = np.arange(T1)[None] <= lengths[:, None]                  # [E, T1] observations t <= len
        real = np.arange(T1)[None] < lengths[:, None]                   # [E, T1] transitions t < len
        return {"obs": (self.local_obs(states) * upto[..., None, None]).astype(np.float32),
                "state": (states * upto[..., None]).astype(np.float32),
                "actions": (self.local_actions(actions) * real[..., None, None]).astype(np.float32),
                "reward": (rewards * real)[..., None].astype(np.float32),
                "terminated": np.zeros((*upto.shape, 1), np.uint8),
                "filled": upto[..., None].astype(np.int64)}

    def _simulator(self, n_envs: int):
        return _MamujocoSimulator(self, n_envs)

    def pad_obs(self, obs_dict: dict, agents) -> np.ndarray:
        """One step's observations {agent: [obs_size_i]} -> [N, obs_dim], zero-padded."""
        out = np.zeros((self.n_agents, self.obs_dim), np.float32)
        for i, a in enumerate(agents):
            out[i, :len(obs_dict[a])] = obs_dict[a]
        return out


class _MamujocoSimulator:
    """A list of MaMuJoCo parallel envs stepped in lock-step; actions [E, N, Ko] float, one per own joint."""

    def __init__(self, task: MamujocoTask, n_envs: int):
        self.task, self.n_envs = task, n_envs
        self.envs = [task.make_env() for _ in range(n_envs)]
        self.agents = self.envs[0].possible_agents
        self.avail = np.broadcast_to(task.own_mask.astype(np.int32), (n_envs, *task.own_mask.shape))

    def _view(self):
        obs = np.stack([self.task.pad_obs(o, self.agents) for o in self.last])
        return obs, np.stack([env.state() for env in self.envs]).astype(np.float32), self.avail

    def reset(self, seed, ids):
        self.last = [env.reset(seed=int(seed * 1_000_003 + i) % 2**31)[0] for env, i in zip(self.envs, ids)]
        return self._view()

    def step(self, actions):
        reward, done, ended = np.zeros(self.n_envs), np.zeros(self.n_envs, bool), np.zeros(self.n_envs, bool)
        for k, env in enumerate(self.envs):
            if env.agents:
                obs, rew, term, trunc, _ = env.step({a: actions[k, i, :len(g)] for i, (a, g) in
                                                     enumerate(zip(self.agents, self.task.groups))})
                self.last[k], reward[k] = obs, rew[self.agents[0]]                 # one shared reward
                ended[k], done[k] = term[self.agents[0]], term[self.agents[0]] or trunc[self.agents[0]]
        return (*self._view(), reward, done, ended, np.zeros(self.n_envs, bool))

    def close(self):
        for env in self.envs:
            env.close()


@functools.lru_cache(maxsize=None)
def _make_task(name: str, env: str) -> Task:
    return {"smax": SmaxTask, "smac": SmacTask, "grid": GridTask, "mpe": MpeTask, "mamujoco": MamujocoTask}[env](name)


def get_task_set(name: str) -> TaskSet:
    """``TASK_SETS[name]``, with a ValueError listing the valid names for an unknown one."""
    return TASK_SETS[_choice(name, tuple(TASK_SETS), "task set")]


def task_names(env: str) -> tuple[str, ...]:
    """The maps simulator ``env`` offers: every StarCraft map of the task sets (smax; smac all but the
    SMAC-v2 ones), cn-2 .. cn-5 (mpe), every map of ``GRID_TASKS`` (grid), the HalfCheetah partitions
    (mamujoco)."""
    if _choice(env, ENVS, "env") == "grid":
        return tuple(GRID_TASKS)
    names = {t for s in TASK_SETS.values() if env_family(s.env) == env_family(env)
             and (env == "smax" or s.name not in SMACV2_RACES) for t in s.train + s.eval}
    return tuple(sorted(names))


def get_task(name: str, env: str = "smax") -> Task:
    """The task ``name`` in simulator ``env`` (ValueError listing the valid names otherwise; for a
    SMAC-v2 name with unequal teams, the reason SMAX cannot run it)."""
    if (m := SMACV2_NAME.fullmatch(name)) and m[2] != m[3]:
        raise ValueError(SMACV2_NVSM.format(name=name))
    return _make_task(_choice(name, task_names(env), f"{env} task"), env)


# ----------------------------------------------------------------------------------------------
# Behaviour policies
# ----------------------------------------------------------------------------------------------
class Policy(Protocol):
    def reset(self, n_envs: int) -> None: ...

    def act(self, obs: np.ndarray, state: np.ndarray, avail: np.ndarray, t: int, active: np.ndarray) -> np.ndarray: ...


MOVES = np.array([[0.0, 1.0], [1.0, 0.0], [0.0, -1.0], [-1.0, 0.0]])  # SMAX actions 0-3


class SmaxTactics:
    """Scripted StarCraft micro on SMAX, from the global state (it is a behaviour policy).  The
    expert (``SMAX_POLICY``) plays:

    * focus fire (``target="focus"``): each ally, in index order, attacks the enemy in range with
      the lowest HP / (1 + damage per second already assigned to it), ties by distance; an enemy
      leaves the choice once the allies firing this step already kill it (overkill check);
    * retreat (``retreat_hp`` > 0): an ally below ``retreat_hp`` that was hit last step, is
      threatened and cannot fire this step moves away from the nearby enemies (avoiding the walls,
      which kill in SMAX);
    * approach as a group (``group``): allies with no target walk towards the enemy nearest to
      their centroid; before contact, allies ahead of the group wait for the others;
    * pulling (``pull``, marine maps): the heuristic enemy marches to its spawn point mirrored
      through the map centre (next to the allies' spawn) and chases only allies it sees itself.
      While an enemy that sees no ally still marches, the allies gather at ``RALLY`` (a corner
      off the enemies' path).  Then the group walks up to the enemies until a few see it
      ("pulled": an ally within their sight - ``PULL_MARGIN``), and waits for those to come
      (moving towards them only once the fight has started), while any ally within ``KEEP`` of
      an enemy not pulled backs away from it, so the enemies are fought a few at a time.  This
      exploits the fixed spawn layout and the enemy heuristic (episodes of 30-50 steps).
      ``patience``: the step from which the team stops pulling and approaches (default never).

    The medium policies (``SMAX_POLICY``) are the same team playing a simpler tactic, coherently
    (deterministic given the state when they retreat and pull not): ``target="weakest"`` -- every
    ally in range shoots the enemy with the lowest HP (ties by distance), no spreading of damage,
    no overkill check; ``target="nearest"`` -- every ally shoots its nearest enemy in range (the
    enemy heuristic's own rule); ``group=False`` -- each ally walks alone to its nearest enemy; no
    retreat; pulling, where they pull, with little patience.  ``focus_agents`` = k < N lets only
    allies 0..k-1 use the team's choice; the others shoot their nearest enemy (a finer knob).

    Mixed unit types (SMAC-v2 maps): every rule reads the episode's unit types from the state
    (:meth:`SmaxTask.unit_kinds`), so targets in range, damage and damage per second are each unit's
    own.  Kiting (``kite``): a ranged ally that cannot fire this step and stands within
    ``KITE_MARGIN`` of the reach of a living enemy with a shorter range and no more speed than its own
    steps away from such enemies; its range brings it back into the fight once its weapon is ready.
    """

    RALLY = np.array([4.0, 3.0])
    PULL_MARGIN = 0.6
    KEEP = 11.5
    KITE_MARGIN = 1.5
    TARGETS = ("focus", "weakest", "nearest")

    def __init__(self, task: SmaxTask, retreat_hp: float = 0.0, pull: bool = False, target: str = "focus",
                 group: bool = True, focus_agents: int | None = None, patience: int = 10**9, kite: bool = False):
        self.task, self.retreat_hp, self.pull, self.group, self.patience = task, retreat_hp, pull, group, patience
        self.kite = kite
        self.target = _choice(target, self.TARGETS, "SMAX target rule")
        self.focus_agents = task.n_agents if focus_agents is None else focus_agents

    def reset(self, n_envs: int) -> None:
        self.prev_frac = None
        self.home = None

    def act(self, obs, state, avail, t, active):
        N, K = self.task.n_agents, self.task.n_entities
        E, M = state.shape[0], N + K
        u = state[:, : 10 * M].reshape(E, M, 10)
        frac, pos, cd, kind = u[..., 0], u[..., 1:3], u[..., 3], self.task.unit_kinds(state)
        alive = frac > 0
        hp = frac * SMAX_UNITS["health"][kind]
        dmg, dps = SMAX_UNITS["attack"][kind[:, :N]], SMAX_UNITS["attack"][kind[:, :N]] / SMAX_UNITS["cooldown"][kind[:, :N]]
        ready = cd[:, :N] < 0.44                                   # fires within this step (8 x 1/16 s)
        in_range = avail[:, :, 5:] > 0                             # [E, N, K]
        dist = np.linalg.norm(pos[:, :N, None] - pos[:, None, N:], axis=-1)
        hp_en = hp[:, N:]
        planned_dmg, planned_dps = np.zeros((E, K)), np.zeros((E, K))
        actions = np.full((E, N), 4)
        rows = np.arange(E)
        for i in range(N):
            rule = self.target if i < self.focus_agents else "nearest"
            if rule == "focus":
                fresh = in_range[:, i] & (planned_dmg < hp_en)
                cand = np.where(fresh.any(1, keepdims=True), fresh, in_range[:, i])
                score = np.where(cand, hp_en / (1.0 + planned_dps) + 1e-3 * dist[:, i], np.inf)
            else:
                cand = in_range[:, i]
                score = np.where(cand, (hp_en if rule == "weakest" else 0.0) + 1e-3 * dist[:, i], np.inf)
            j = score.argmin(1)
            has = cand.any(1)
            actions[has, i] = 5 + j[has]
            planned_dps[rows[has], j[has]] += dps[has, i]
            planned_dmg[rows[has], j[has]] += np.where(ready[has, i], dmg[has, i], 0.0)

        # approach: target = enemy nearest to the centroid of the living allies
        a_alive, e_alive = alive[:, :N], alive[:, N:]
        centroid = (pos[:, :N] * a_alive[..., None]).sum(1) / np.maximum(a_alive.sum(1), 1)[:, None]
        d_en = np.where(e_alive, np.linalg.norm(pos[:, N:] - centroid[:, None], axis=-1), np.inf)
        target = pos[rows, N + d_en.argmin(1)]                     # [E, 2]
        to_target = target[:, None] - pos[:, :N]
        gap = np.linalg.norm(to_target, axis=-1)
        mean_gap = (gap * a_alive).sum(1) / np.maximum(a_alive.sum(1), 1)
        engaged = in_range.any((1, 2))
        wait = ~engaged[:, None] & (gap < mean_gap[:, None] - 1.0)
        move = np.where(wait, 4, self._direction(pos[:, :N], to_target))
        if not self.group:                                         # each ally walks to its nearest enemy
            nearest = np.where(e_alive[:, None], dist, np.inf).argmin(2)
            move = self._direction(pos[:, :N], pos[rows[:, None], N + nearest] - pos[:, :N])
        if self.pull and t < self.patience:
            move = self._pull(pos, alive, dist, kind, engaged, move)
        idle = ~in_range.any(2)
        actions = np.where(idle, move, actions)

        # retreat of damaged, threatened allies that cannot shoot this step
        reach = SMAX_UNITS["range"][kind[:, N:]][:, None, :] + 1.0
        threat = (dist < reach) & e_alive[:, None, :]
        hit = frac[:, :N] < (self.prev_frac if self.prev_frac is not None else 2.0)
        self.prev_frac = frac[:, :N]
        flee = a_alive & (frac[:, :N] < self.retreat_hp) & hit & ~ready & threat.any(2)
        actions = np.where(flee, self._away(pos, dist, threat), actions)
        if self.kite:                                              # ranged allies step back from slower, shorter-range enemies
            range_a, range_e = SMAX_UNITS["range"][kind[:, :N]], SMAX_UNITS["range"][kind[:, N:]]   # [E, N], [E, K]
            speed_a, speed_e = SMAX_UNITS["speed"][kind[:, :N]], SMAX_UNITS["speed"][kind[:, N:]]
            chaser = ((range_e[:, None] < range_a[..., None]) & (speed_e[:, None] <= speed_a[..., None])
                      & e_alive[:, None] & (dist < range_e[:, None] + self.KITE_MARGIN))             # [E, N, K]
            actions = np.where(a_alive & ~ready & chaser.any(2), self._away(pos, dist, chaser), actions)
        return np.where(np.take_along_axis(avail, actions[..., None], -1)[..., 0] > 0, actions, 4)

    def _pull(self, pos, alive, dist, kind, engaged, approach):
        """Moves of the allies with no target on marine maps (pulling, see the class docstring)."""
        N = self.task.n_agents
        rows = np.arange(len(pos))[:, None]
        ally, enemy, e_alive = pos[:, :N], pos[:, N:], alive[:, N:]
        if self.home is None:                                          # first step: the march targets
            self.home = SMAX_MAP_SIZE - enemy
        seen = np.where(alive[:, :N, None], dist, np.inf).min(1) < SMAX_UNITS["sight"][kind[:, N:]] - self.PULL_MARGIN
        pulled, waiting = e_alive & seen, e_alive & ~seen
        marching = (waiting & (np.linalg.norm(enemy - self.home, axis=-1) > 2.5)).any(1)
        d_pulled = np.where(pulled[:, None], dist, np.inf)             # [E, N, K]
        d_waiting = np.where(waiting[:, None], dist, np.inf)
        toward = self._direction(ally, enemy[rows, d_pulled.argmin(2)] - ally)
        away = self._direction(ally, ally - enemy[rows, d_waiting.argmin(2)])
        hold = np.where(d_waiting.min(2) < self.KEEP, away, np.where(engaged[:, None], toward, 4))
        rally = self._direction(ally, self.RALLY - ally)
        return np.where(marching[:, None], rally, np.where(pulled.any(1)[:, None], hold, approach))

    def _away(self, pos, dist, mask):
        """[E, N]: each ally's move away from the enemies ``mask`` [E, N, K] marks (unit vectors summed)."""
        N = self.task.n_agents
        away = ((pos[:, :N, None] - pos[:, None, N:]) / np.maximum(dist, 1e-3)[..., None] * mask[..., None]).sum(2)
        return self._direction(pos[:, :N], away)

    @staticmethod
    def _direction(pos, vec):
        """The move (0-3) best aligned with ``vec`` that keeps 1.5 units off the walls."""
        score = vec @ MOVES.T                                          # [E, N, 4]
        ahead = pos[..., None, :] + 1.5 * MOVES
        safe = ((ahead > 1.0) & (ahead < SMAX_MAP_SIZE - 1.0)).all(-1)
        return np.where(safe, score, -np.inf).argmax(-1)


class CnExpert:
    """Cooperative navigation: optimal agent-landmark assignment (Hungarian, on distances, from
    agent 0's observation) and steering: the action whose 3-step prediction of the MPE dynamics
    (velocity damping 0.25, force 5, dt 0.1) ends closest to the assigned landmark."""

    ACC = np.array([[0.0, 0.0], [-1.0, 0.0], [1.0, 0.0], [0.0, -1.0], [0.0, 1.0]])

    def __init__(self, task: MpeTask):
        self.task = task

    def reset(self, n_envs: int) -> None:
        pass

    def act(self, obs, state, avail, t, active):
        from scipy.optimize import linear_sum_assignment

        N = self.task.n_agents
        vel, pos = obs[..., 0:2], obs[..., 2:4]                        # [E, N, 2]
        landmarks = obs[:, 0, 4:4 + 2 * N].reshape(-1, N, 2) + pos[:, :1]
        cost = np.linalg.norm(pos[:, :, None] - landmarks[:, None], axis=-1)
        goal = np.stack([landmarks[e, linear_sum_assignment(c)[1]] for e, c in enumerate(cost)])
        new_vel = 0.75 * vel[..., None, :] + 0.5 * self.ACC             # [E, N, 5, 2]
        ahead = pos[..., None, :] + 0.1 * vel[..., None, :] + 0.175 * new_vel
        return np.linalg.norm(ahead - goal[..., None, :], axis=-1).argmin(-1)


class GridAssignment:
    """Grid CN behaviour policy, from the state (the world is fully observed at every listed size).

    Each agent solves the agent-landmark assignment (Hungarian; cost = moves an agent still needs to
    get a landmark within reach) and walks to its landmark, the axis with the larger gap first.  In
    index order each agent claims the cell it moves to, cells of the agents not yet decided count as
    claimed, so the team never blocks itself; an agent whose useful moves are claimed steps aside,
    to the side of its landmark first (the other side could undo the step the next one).

    Three knobs weaken the team coherently, each agent keeping a plan for the episode: ``noise``:
    agent k plans on its own costs plus ``noise`` x N(0, 1) (drawn per episode), so teammates can
    disagree on who goes where; ``greedy``: the probability that an agent ignores the team and
    heads for its nearest landmark (by its own noisy costs) -- two may then wait at one landmark
    while another stays uncovered; ``hesitate``: the probability that an agent waits a step.
    All zero is the expert: one shared optimal plan.
    """

    def __init__(self, task: GridTask, noise: float = 0.0, greedy: float = 0.0, hesitate: float = 0.0,
                 seed: int = 0):
        self.task, self.noise, self.greedy, self.hesitate = task, noise, greedy, hesitate
        self.rng = np.random.default_rng(seed)

    def reset(self, n_envs: int) -> None:
        N = self.task.n_agents
        self.offsets = self.noise * self.rng.standard_normal((n_envs, N, N, N))      # [E, planner, agent, landmark]
        self.loner = self.rng.random((n_envs, N)) < self.greedy                       # [E, N] greedy agents

    def goals(self, state) -> np.ndarray:
        """[E, N]: the landmark each agent heads for (its row of its own plan, or its nearest)."""
        from scipy.optimize import linear_sum_assignment

        agents, landmarks = self.task.positions(state)
        cost = np.maximum(np.abs(landmarks[:, None] - agents[:, :, None]) - GRID_REACH, 0).sum(-1)  # [E, N, K]
        E, N = cost.shape[:2]
        if self.noise == 0:                                            # the team shares one plan
            goal = np.stack([linear_sum_assignment(c)[1] for c in cost])
        else:
            goal = np.array([[linear_sum_assignment(cost[e] + self.offsets[e, k])[1][k] for k in range(N)]
                             for e in range(E)])
        own = cost + self.offsets[:, np.arange(N), np.arange(N)]        # [E, N, K] agent k's row of its costs
        return np.where(self.loner, own.argmin(-1), goal)

    def act(self, obs, state, avail, t, active):
        G, (E, N) = self.task.size, avail.shape[:2]
        agents, landmarks = self.task.positions(state)
        delta = landmarks[np.arange(E)[:, None], self.goals(state)] - agents          # [E, N, 2] to the goal
        gap = np.maximum(np.abs(delta) - GRID_REACH, 0)                                # moves still needed per axis
        vert, horiz = np.where(delta[..., 0] < 0, 1, 2), np.where(delta[..., 1] < 0, 3, 4)
        first = gap[..., 0] >= gap[..., 1]
        main, other = np.where(first, vert, horiz), np.where(first, horiz, vert)
        aside = np.stack([other, np.where(first, 7 - other, 3 - other)], -1)          # [E, N, 2] sidesteps, goal side first
        walking = gap.sum(-1) > 0
        options = np.stack([np.where(walking, main, 0), np.where(gap.min(-1) > 0, other, 0),
                            *np.moveaxis(np.where(walking[..., None], aside, 0), -1, 0)], -1)   # [E, N, 4], 0 = none
        options[self.rng.random((E, N)) < self.hesitate] = 0
        claimed = agents[..., 0] * G + agents[..., 1]                                  # [E, N] cells held
        actions = np.zeros((E, N), np.int64)
        rows = np.arange(E)
        for i in range(N):
            target = agents[:, i, None] + GRID_MOVES[options[:, i]]                    # [E, 4, 2]
            cell = target[..., 0] * G + target[..., 1]
            others = np.delete(claimed, i, 1)[:, None]                                 # [E, 1, N-1]
            ok = (options[:, i] > 0) & (np.take_along_axis(avail[:, i], options[:, i], 1) > 0) \
                & ~(cell[..., None] == others).any(-1)                                 # [E, 4]
            pick = np.where(ok.any(1), ok.argmax(1), -1)
            actions[:, i] = np.where(pick >= 0, options[rows, i, pick], 0)
            claimed[:, i] = np.where(pick >= 0, cell[rows, pick], claimed[:, i])
        return actions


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
        actions = self.expert.act(obs, state, avail, t, active) if (self.episode_eps < 1).any() else np.zeros((E, N), int)
        random = (self.rng.random((E, N, A)) * (avail > 0)).argmax(-1)
        explore = self.rng.random((E, N)) < self.episode_eps[:, None]
        return np.where(explore, random, actions)


# :class:`SmaxTactics` knobs per quality, by family (marine, marine_vs: more enemies than allies,
# stalker_zealot) with task overrides (an override replaces the family entry), tuned on 256 episodes
# per map to the paper's win rates (appendix "Dataset Properties", ``PAPER_DATASETS``); ``eps``: random
# actions on top (:class:`EpsilonPolicy`).  The full expert wins 0.99 on 5m_vs_6m and 1.00 on
# 9m_vs_10m, so there it stops pulling earlier (``patience``), as the paper's expert is weaker there.
SMAX_POLICY = {
    ("marine", "expert"): dict(retreat_hp=0.5, pull=True),
    ("marine_vs", "expert"): dict(retreat_hp=0.5, pull=True),
    ("stalker_zealot", "expert"): dict(retreat_hp=0.3),
    ("5m_vs_6m", "expert"): dict(retreat_hp=0.5, pull=True, patience=11),            # paper 0.72
    ("9m_vs_10m", "expert"): dict(retreat_hp=0.5, pull=True, patience=10),           # paper 0.94
    ("marine", "medium"): dict(target="nearest"),
    ("marine_vs", "medium"): dict(target="weakest", pull=True, patience=9),
    ("stalker_zealot", "medium"): dict(target="nearest", group=False, eps=0.05),
    ("3m", "medium"): dict(target="weakest", group=False, focus_agents=1),          # paper 0.54
    ("5m", "medium"): dict(target="weakest", focus_agents=3),                       # paper 0.74
    ("10m", "medium"): dict(target="nearest", eps=0.03),                             # paper 0.54
    ("5m_vs_6m", "medium"): dict(target="weakest", pull=True, patience=9, focus_agents=3),  # paper 0.28
    ("2s4z", "medium"): dict(target="nearest", group=False),                         # paper 0.50
    # SMAC-v2 races, medium only (paper 0.40-0.44, tab:smacv2_dataset_quality): random start positions,
    # so no pulling; the nearest-target tactic alone wins 0.50-0.67 (kiting lifts protoss by 0.03-0.09)
    ("terran", "medium"): dict(target="nearest", group=False, eps=0.12),             # paper 0.44 (3_vs_3)
    ("terran_5_vs_5", "medium"): dict(target="nearest", group=False, eps=0.14),      # paper 0.40
    ("terran_10_vs_10", "medium"): dict(target="nearest", group=False, eps=0.11),    # paper 0.42
    ("protoss", "medium"): dict(target="nearest", group=False, kite=True, eps=0.13),  # paper 0.41 (5_vs_5)
    ("protoss_3_vs_3", "medium"): dict(target="nearest", group=False, kite=True, eps=0.12),    # paper 0.42
    ("protoss_10_vs_10", "medium"): dict(target="nearest", group=False, kite=True, eps=0.10),  # paper 0.42
    ("zerg", "medium"): dict(target="nearest", group=False, eps=0.06),               # paper 0.41 (5_vs_5)
    ("zerg_3_vs_3", "medium"): dict(target="nearest", group=False, eps=0.05),        # paper 0.43
    ("zerg_10_vs_10", "medium"): dict(target="nearest", group=False, eps=0.08),      # paper 0.40
}
# MPE CN medium epsilon (the MPE expert with random actions; MPE is not the paper's world).
MEDIUM_EPS = {"cn": 0.3, "cn-4": 0.22}
# Grid CN (noise, greedy, hesitate) of :class:`GridAssignment` per quality, with task overrides,
# tuned to the paper's success rates CN-2 1.00 / 0.62, CN-4 0.72 / 0.43 (expert / medium).  The
# shared plan alone succeeds on cn-4 in 1.00 of the episodes, so cn-4's expert plans with noise.
GRID_POLICY = {"expert": (0.0, 0.0, 0.0), "medium": (1.0, 0.4, 0.2),
               ("cn-4", "expert"): (0.9, 0.0, 0.0), ("cn-2", "medium"): (0.0, 1.0, 0.2)}
REPLAY_EPISODES = 2000


def _family(task: Task) -> str:
    if task.env in CN_ENVS:
        return "cn"
    if task.race:
        return task.race
    if not task.name.endswith("m"):
        return "stalker_zealot"
    return "marine_vs" if "_vs_" in task.name else "marine"


def behaviour_knobs(task: Task, quality: str) -> dict:
    """The settings :func:`behaviour_policy` builds a task's policy from: ``SMAX_POLICY`` (its own
    entry, else its family's), ``GRID_POLICY`` or ``MEDIUM_EPS``; medium-replay and random take the
    medium's.  Stored with each generated file (``ensure_dataset``), so a change is noticed."""
    q = "expert" if quality == "expert" else "medium"
    if task.env == "grid":
        return dict(zip(("noise", "greedy", "hesitate"), GRID_POLICY.get((task.name, q), GRID_POLICY[q])))
    if task.env == "mpe":
        return {} if q == "expert" else {"eps": MEDIUM_EPS.get(task.name, MEDIUM_EPS["cn"])}
    return dict(SMAX_POLICY.get((task.name, q), SMAX_POLICY[(_family(task), q)]))


def behaviour_policy(task: Task, quality: str, seed: int) -> Policy:
    """Scripted stand-ins for the paper's QMIX behaviour policies (appendix "Dataset Properties").

    StarCraft (SMAX): :class:`SmaxTactics` with the knobs of :data:`SMAX_POLICY` -- expert: focus fire,
    retreat and (marine maps) pulling; medium: a coherent, simpler tactic (worse target choice, no
    retreat, walking alone or pulling impatiently), a few random actions on some maps.  MPE CN:
    :class:`CnExpert`, medium = with ``MEDIUM_EPS`` random actions.  Grid CN: :class:`GridAssignment`
    with miscoordination and hesitation for medium (``GRID_POLICY``).  medium-replay emulates the
    replay buffer of the medium policy during training: a stream of episodes of the medium policy
    whose epsilon falls linearly from 1.0 (untrained) at the first episode to the medium epsilon at
    the last of ``REPLAY_EPISODES`` (the default dataset size; the paper's buffers hold 571-32,607
    episodes), so win rate and return rise over the stream.  "random" is eps = 1 (for tests).
    medium-expert is not a policy but the union of the expert and medium datasets.
    """
    _choice(quality, ("medium", "medium-replay", "random") if task.race else ("expert", "medium", "medium-replay", "random"),
            f"behaviour quality for {task.name}")
    knobs = behaviour_knobs(task, quality)
    eps = knobs.pop("eps", 0.0)
    if task.env == "grid":
        base = GridAssignment(task, **knobs, seed=seed)
        if quality in ("expert", "medium"):
            return base
    elif task.env == "mpe":
        base = CnExpert(task)
    else:
        base = SmaxTactics(task, **knobs)
    if quality == "expert":
        return base
    schedule = {
        "medium": lambda ids: np.full(len(ids), eps),
        "random": lambda ids: np.ones(len(ids)),
        "medium-replay": lambda ids: 1.0 - (1.0 - eps) * np.minimum(ids / (REPLAY_EPISODES - 1), 1.0),
    }[quality]
    return EpsilonPolicy(base, schedule, seed)


def behaviour_tag(task: Task, quality: str) -> str:
    """What made a generated file: the quality and :func:`behaviour_knobs` (medium-expert: both parts')."""
    if quality == "medium-expert":
        return " + ".join(behaviour_tag(task, q) for q in ("expert", "medium"))
    replay = f" over {REPLAY_EPISODES} episodes" if quality == "medium-replay" else ""
    return f"{quality}{replay} {json.dumps(behaviour_knobs(task, quality), sort_keys=True)}"


# ----------------------------------------------------------------------------------------------
# Datasets (ODIS / PyMARL HDF5 layout)
# ----------------------------------------------------------------------------------------------
def save_dataset(path, episodes: dict, attrs: dict | None = None, keys: tuple[str, ...] = DATA_KEYS) -> None:
    """Write ``episodes`` (the ``keys``: :data:`DATA_KEYS`, or a continuous task's
    :data:`CONTINUOUS_KEYS`) as gzip HDF5, atomically: into a temp file in the same folder, then
    ``os.replace``; a failure leaves no partial file behind. ``attrs`` (metadata such as per-episode
    wins) go to the file's HDF5 attributes."""
    import h5py

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        with h5py.File(tmp, "w") as f:
            for k in keys:
                f.create_dataset(k, data=np.asarray(episodes[k]), compression="gzip")
            for k, v in (attrs or {}).items():
                f.attrs[k] = v
        os.replace(tmp, path)
    except BaseException:
        os.unlink(tmp)
        raise


def _data_shapes(task: Task, E: int, T1: int) -> dict[str, tuple[int, ...]]:
    """The array shapes a dataset of ``E`` episodes, ``T1`` slots long, has for ``task`` (continuous:
    obs zero-padded to the largest agent's, one action per own joint padded to the most joints)."""
    N, A = task.n_agents, task.n_actions
    if task.continuous:
        return {"actions": (E, T1, N, A), "obs": (E, T1, N, task.obs_dim), "state": (E, T1, task.state_dim)}
    return {"obs": (E, T1, N, task.obs_dim), "state": (E, T1, task.state_dim), "avail_actions": (E, T1, N, A),
            "actions_onehot": (E, T1, N, A), "actions": (E, T1, N, 1)}


def load_dataset(path, task: Task | None = None) -> dict[str, np.ndarray]:
    """Read an ODIS-layout file (or its continuous-action form, :data:`CONTINUOUS_KEYS`).  With
    ``task``, refuse a file of another world or size: one whose observation size, agent count, action
    count or state size differs from the task's (ValueError naming both shapes and the tasks the file
    would fit), whose episodes outlast the task's limit, or that this project generated for another
    simulator or task; for a continuous task also one whose actions are not float or do not match the
    partition (another partition stored, or an action on a joint slot the agent does not own)."""
    import h5py

    with h5py.File(path, "r") as f:
        float_actions = "actions" in f and f["actions"].dtype.kind == "f"     # without a task: the actions tell
        keys = task.data_keys if task is not None else CONTINUOUS_KEYS if float_actions else DATA_KEYS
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
            fits = [f"{name} ({env})" for env in ENVS for name in task_names(env)
                    if all(j in data and data[j].shape == s for j, s in _data_shapes(get_task(name, env), E, T1).items())]
            dims = f", per-agent action dims {', '.join(str(len(g)) for g in task.groups)}" if task.continuous else ""
            raise ValueError(f"{path}: {k} has shape {data[k].shape} but task {task.name} ({task.env}) needs "
                             f"{shape} (n_agents={N}, obs_dim={D}, n_actions={A}{dims}, state_dim={task.state_dim}); "
                             f"the file fits {', '.join(fits) or 'no task of any simulator'}")
    if task.continuous:
        _check_joint_actions(path, task, data, made.get("partition"))
    if made.keys() & {"env", "task"} and (made.get("env"), made.get("task")) != (task.env, task.name):
        raise ValueError(f"{path}: generated for task {made.get('task')} ({made.get('env')}), not {task.name} ({task.env})")
    longest = int(episode_lengths(data).max(initial=0))
    if 0 < task.episode_limit < longest:
        raise ValueError(f"{path}: an episode lasts {longest} steps, but task {task.name} ({task.env}) ends "
                         f"after {task.episode_limit}")
    return data


def partition_tag(task: Task) -> str:
    """A partition as stored in a file's attributes: agents' joints, "bfoot,bshin|bthigh,..."."""
    return "|".join(",".join(g) for g in task.groups)


def _check_joint_actions(path, task: Task, data: dict, stored: str | None) -> None:
    """A continuous dataset's actions against ``task``'s partition (load_dataset)."""
    if not np.issubdtype(data["actions"].dtype, np.floating):
        raise ValueError(f"{path}: actions are {data['actions'].dtype}, but task {task.name} has continuous "
                         f"actions (float, one per own joint)")
    if stored is not None and stored != partition_tag(task):
        raise ValueError(f"{path}: the file's partition is {stored}, not task {task.name}'s {partition_tag(task)}")
    extra = np.abs(data["actions"]).max(axis=(0, 1)) * ~task.own_mask              # [N, Ko]
    if extra.any():
        i, j = np.argwhere(extra)[0]
        raise ValueError(f"{path}: agent {i} of task {task.name} owns {len(task.groups[i])} joints "
                         f"({', '.join(task.groups[i])}), but the file has actions in its action dim {j}: "
                         f"the file's action dims do not match the partition")


def read_attrs(path) -> dict:
    """The metadata :func:`save_dataset` stored (empty for the ODIS files)."""
    import h5py

    with h5py.File(path, "r") as f:
        return dict(f.attrs)


def dataset_path(data_dir, task_name: str, quality: str, env: str) -> Path:
    """``<data_dir>/<env>/<task>/<quality>/part_0.h5`` (the ODIS layout under an env folder)."""
    return Path(data_dir) / _choice(env, ENVS, "env") / task_name / _choice(quality, QUALITIES, "quality") / "part_0.h5"


def ensure_dataset(data_dir, task: Task, quality: str, n_episodes: int = 2000, seed: int = 0,
                   progress: bool = True) -> Path:
    """Path of the dataset, generating it first if the file is missing (else it is reused, unless this
    project made it with other behaviour settings than today's, :func:`behaviour_tag`: then it is
    generated again; a file without our attributes, an ODIS file, is always reused).

    expert / medium / medium-replay: ``n_episodes`` episodes of :func:`behaviour_policy`, seed
    ``seed + 1000 * QUALITIES.index(quality)`` (distinct episodes per quality).  medium-expert:
    the union of the expert and medium files (2 x n_episodes), as in the paper.
    """
    path = dataset_path(data_dir, task.name, _choice(quality, task_qualities(task), f"quality for {task.name} ({task.env})"), task.env)
    if task.continuous and not path.exists():
        raise ValueError(f"{path}: no dataset; {task.env} data come from a trained behaviour policy, not a scripted "
                         f"one: python hc_behaviour.py train --out runs/hc-td3, then python hc_behaviour.py record "
                         f"--policy runs/hc-td3 --data-dir {data_dir}")
    if task.continuous:
        return path
    tag = behaviour_tag(task, quality)
    if path.exists():
        made = read_attrs(path)
        if "env" not in made or made.get("behaviour") == tag:      # an ODIS file, or made by today's policy
            return path
        print(f"{path}: made by another behaviour policy ({made.get('behaviour', 'an older version')}), "
              f"generating it again", file=sys.stderr)
    elif progress:
        print(f"{path}: not there yet, generating it ({task.env} {task.name}, scripted {quality} policy)", file=sys.stderr)
    start = time.perf_counter()
    if quality == "medium-expert":
        parts = [ensure_dataset(data_dir, task, q, n_episodes, seed, progress) for q in ("expert", "medium")]
        episodes = _concat([load_dataset(p, task) for p in parts])
        wins = np.concatenate([read_attrs(p)["wins"] for p in parts])
        seconds = sum(float(read_attrs(p)["generation_seconds"]) for p in parts)
    else:
        q_seed = seed + 1000 * QUALITIES.index(quality)
        policy = behaviour_policy(task, quality, q_seed)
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


# The paper's dataset table (appendix "Dataset Properties" and the CN table): task -> quality ->
# (# trajectories, average return, average win rate); None where the paper says N/A.
PAPER_DATASETS = {
    "3m": {"expert": (2000, 19.89, 0.99), "medium": (2000, 13.99, 0.54), "medium-expert": (4000, 16.94, 0.77),
           "medium-replay": (3630, None, None)},
    "5m": {"expert": (2000, 19.94, 0.99), "medium": (2000, 17.33, 0.74), "medium-expert": (4000, 18.63, 0.87),
           "medium-replay": (771, None, None)},
    "10m": {"expert": (2000, 19.94, 0.99), "medium": (2000, 16.63, 0.54), "medium-expert": (4000, 18.26, 0.76),
            "medium-replay": (571, None, None)},
    "5m_vs_6m": {"expert": (2000, 17.34, 0.72), "medium": (2000, 12.64, 0.28),
                 "medium-expert": (4000, 14.99, 0.50), "medium-replay": (32607, None, None)},
    "9m_vs_10m": {"expert": (2000, 19.61, 0.94), "medium": (2000, 15.50, 0.41),
                  "medium-expert": (4000, 17.56, 0.68), "medium-replay": (13731, None, None)},
    "2s3z": {"expert": (2000, 19.77, 0.96), "medium": (2000, 16.63, 0.45), "medium-expert": (4000, 18.20, 0.70),
             "medium-replay": (4505, None, None)},
    "2s4z": {"expert": (2000, 19.74, 0.95), "medium": (2000, 16.87, 0.50), "medium-expert": (4000, 18.31, 0.72),
             "medium-replay": (6172, None, None)},
    "3s5z": {"expert": (2000, 19.79, 0.95), "medium": (2000, 16.31, 0.31), "medium-expert": (4000, 18.05, 0.63),
             "medium-replay": (11528, None, None)},
    # SMAC-v2 (tab:smacv2_dataset_quality; the paper prints the Terran block twice, Protoss once)
    **{f"{race}_{n}_vs_{n}": {"medium": (2000, ret, win), "medium-replay": (2000, None, None)}
       for race, rows in (("terran", ((3, 11.6, 0.44), (5, 13.09, 0.40), (10, 12.58, 0.42))),
                          ("protoss", ((3, 16.44, 0.42), (5, 17.98, 0.41), (10, 19.12, 0.42))),
                          ("zerg", ((3, 9.75, 0.43), (5, 13.53, 0.41), (10, 13.56, 0.40))))
       for n, ret, win in rows},
    # appendix "MaMuJoCo", table "Properties of offline datasets on 'HalfCheetah'" (no win rate there)
    "hc-3-3": {"medium": (100, 5043.32, None)}, "hc-2-2-2": {"medium": (100, 5074.4, None)},
    "hc-1-1-1-1-1-1": {"medium": (100, 4076.55, None)},
    "cn-2": {"expert": (2000, 1.0, 1.0), "medium": (2000, 0.6152, 0.6152)},
    "cn-4": {"expert": (2000, 0.7173, 0.7173), "medium": (2000, 0.4273, 0.4273)},
}


def stream_quarters(wins: np.ndarray | None) -> str:
    """Win rate of each quarter of a dataset's episodes, in stream order ("0.00/0.02/0.20/0.45")."""
    if wins is None or len(wins) < 4:
        return "-"
    return "/".join(f"{np.mean(q):.2f}" for q in np.array_split(np.asarray(wins, float), 4))


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description="Generate (cached) the training datasets of task sets and print "
                                                 "their properties beside the paper's (appendix 'Dataset Properties').")
    parser.add_argument("--task-set", nargs="+", required=True, choices=sorted(TASK_SETS))
    parser.add_argument("--quality", nargs="+", default=["medium"], choices=QUALITIES)
    parser.add_argument("--data-dir", default="data")
    parser.add_argument("--env", choices=ENVS, help="simulator (default: each task set's)")
    parser.add_argument("--episodes", type=int, default=2000)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    rows, seen = [], set()
    for set_name in args.task_set:
        task_set = get_task_set(set_name)
        env = args.env or task_set.env
        for name in task_set.train:
            task = get_task(name, env)
            if bad := [q for q in args.quality if q not in task_qualities(task)]:
                parser.error(f"--quality {' '.join(bad)}: {set_name} datasets come in {', '.join(task_qualities(task))}")
            for quality in args.quality:
                if (name, env, quality) in seen:                     # 3m is in two task sets
                    continue
                seen.add((name, env, quality))
                try:
                    path = ensure_dataset(args.data_dir, task, quality, args.episodes, args.seed)
                except ValueError as e:                              # a quality the world lacks, no MaMuJoCo data
                    parser.error(str(e))
                data = load_dataset(path, task)
                wins = dataset_wins(path, task, data)
                props = dataset_properties(data, wins)
                paper = PAPER_DATASETS.get(name, {}).get(quality, (None, None, None))
                rows.append((name, quality, props, stream_quarters(wins) if quality == "medium-replay" else "-",
                             paper, float(read_attrs(path).get("generation_seconds", float("nan")))))
    fmt = lambda x, spec: "N/A" if x is None or x != x else format(x, spec)     # none, or NaN (MaMuJoCo: no wins)
    print(f"\n{'Task':<17}{'Quality':<15}{'# Traj.':>8}{'Return':>8}{'Win rate':>10}{'Length':>8}"
          f"{'Win rate by quarter':>22}{'Paper # traj.':>15}{'Paper return':>14}{'Paper win rate':>16}{'Gen. s':>8}")
    for name, quality, p, quarters, (p_traj, p_ret, p_win), seconds in rows:
        print(f"{name:<17}{quality:<15}{p['trajectories']:>8}{p['return']:>8.2f}{fmt(p['win_rate'], '.2f'):>10}"
              f"{p['length']:>8.1f}{quarters:>22}{fmt(p_traj, 'd'):>15}{fmt(p_ret, '.2f'):>14}"
              f"{fmt(p_win, '.2f'):>16}{fmt(seconds, '.1f'):>8}")


if __name__ == "__main__":
    main()
