"""The task registry of STAIRS-Former: task sets, one :class:`Task` per map, behaviour policies and the
dataset command line.

The paper (ICLR 2026, appendix "Dataset Properties" and the task tables of appendix "Detail
descriptions of Task") trains on the ODIS datasets of SMAC and evaluates on seen and unseen maps of
three StarCraft task sets, plus cooperative navigation (CN), SMAC-v2 and MaMuJoCo HalfCheetah.

* ``TASK_SETS`` / :func:`get_task`: the task sets and one :class:`Task` per map and simulator.  A
  task cuts an agent's observation into tokens -- own, other agents, entities (enemies or landmarks)
  -- and the global state into ally / entity vectors for the mixer, and runs batched episodes
  (:meth:`Task.rollout`).  The trainer does not branch on the simulator, only on the action space:
  MaMuJoCo's tasks are continuous (``Task.continuous``), with joint tokens of their own shapes (for
  ``JointBatch``) and their own model; every other task is discrete with the same token interface.
* one module per simulator, imported when its first task is made (:func:`simulator`), each with its
  behaviour policies and its optional dependency imported on first use: ``env_smax`` (SMAX, the
  embedded StarCraft stand-in, default for the StarCraft sets, and SMAC-v2 on SMAX; jaxmarl),
  ``env_smac`` (the real StarCraft II; the ODIS files' layout; smac), ``env_grid`` (the grid world
  of the paper's CN table and of the ODIS CN files; default for ``cn``; numpy), ``env_mpe`` (mpe2's
  continuous ``simple_spread``) and ``env_mamujoco`` (HalfCheetah joint partitions;
  gymnasium_robotics).
* scripted behaviour policies (expert, medium, medium-replay) in place of the paper's QMIX
  policies (:func:`behaviour_policy`); MaMuJoCo data come from a trained policy (``hc_behaviour.py``).
* ``datasets.py``: the files (ODIS/PyMARL HDF5 layout, :data:`DATA_KEYS`; continuous tasks store
  float actions and no one-hot / available actions, :data:`CONTINUOUS_KEYS`), their generation and
  properties, and the episode store that turns a dataset into training batches.  Its functions are
  also reachable as ``envs.load_dataset`` and so on.

Episode ends: the grid world marks the timeout step ``terminated`` too, as the ODIS CN files do
(their PyMARL runner gets no ``episode_limit`` flag from that world), while SMAX, SMAC, MPE and
MaMuJoCo record only true ends.  The last filled slot of a generated episode holds no action (PyMARL
stores the policy's choice at the final state there).

CLI: ``python envs.py --task-set marine_easy marine_hard stalker_zealot --quality expert medium medium-replay``
generates the missing files under ``--data-dir``, then prints the dataset table beside the paper's
(``results/paper_datasets.json``).  SMAC-v2: ``--task-set terran protoss zerg --quality medium medium-replay``.
A world of one's own (:func:`register_world`, docs/own-world.md): ``--world examples/tag_world.py --task-set tag``.
"""
from __future__ import annotations

import argparse
import dataclasses
import functools
import importlib
import importlib.util
import json
import re
import sys
from pathlib import Path
from typing import Protocol

import numpy as np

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


# SMAC-v2 (paper appendix "SMAC-V2"): one task set per race, train on 3, 5 and 10 per side, evaluate
# on 3-12; the maps run on SMAX (env_smax: the unit types, n_vs_n only)
SMACV2_SETS = ("terran", "protoss", "zerg")
SMACV2_NAME = re.compile(r"(terran|protoss|zerg)_(\d+)_vs_(\d+)")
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
    # appendix "MaMuJoCo": joint partitions of HalfCheetah, sources then the unseen ones (env_mamujoco)
    "halfcheetah": TaskSet(
        "halfcheetah", ("hc-3-3", "hc-2-2-2", "hc-1-1-1-1-1-1"),
        ("hc-3-3", "hc-2-2-2", "hc-1-1-1-1-1-1", "hc-6", "hc-2-4", "hc-1-2-3", "hc-1-1-4", "hc-1-1-2-2", "hc-1-1-1-3"),
        "mamujoco"),
    **{race: TaskSet(race, tuple(f"{race}_{n}_vs_{n}" for n in (3, 5, 10)),
                     tuple(f"{race}_{n}_vs_{n}" for n in range(3, 13)), "smax") for race in SMACV2_SETS},
}
BUILTIN_SETS = tuple(TASK_SETS)
CN_QUALITIES = ("expert", "medium")
MAMUJOCO_QUALITIES = ("medium",)    # the paper's HalfCheetah data: 100 medium trajectories per source task
SMACV2_QUALITIES = ("medium", "medium-replay")          # the paper's SMAC-v2 datasets (tab:smacv2_dataset_quality)


def env_family(env: str) -> str:
    """The kind of world a simulator is: "starcraft" (smax, smac), "cn" (grid, mpe) or "mamujoco"
    (a registered world: its own name); simulators of one family run the same task names."""
    return "cn" if env in CN_ENVS else "mamujoco" if env == "mamujoco" else env if env in WORLDS else "starcraft"


def env_qualities(env: str) -> tuple[str, ...]:
    """The dataset qualities of a simulator: CN worlds have expert and medium only (paper, CN table),
    MaMuJoCo medium only (paper, HalfCheetah data table); a registered world its module's ``QUALITIES``
    (default: all of :data:`QUALITIES`)."""
    if env in WORLDS:
        return tuple(getattr(WORLDS[env], "QUALITIES", QUALITIES))
    return {"cn": CN_QUALITIES, "mamujoco": MAMUJOCO_QUALITIES}.get(env_family(env), QUALITIES)


def task_qualities(task: "Task") -> tuple[str, ...]:
    """The dataset qualities of a task: its simulator's, SMAC-v2 maps medium and medium-replay only."""
    return SMACV2_QUALITIES if task.race else env_qualities(task.env)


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
        world, whose files mark the timeout too: ``env_grid.GRID_TIMEOUT_TERMINATES``).  ``stats`` has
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
# Registry
# ----------------------------------------------------------------------------------------------
def simulator(env: str):
    """The module of simulator ``env`` (``env_smax``, ``env_smac``, ..., or a world given to
    :func:`register_world`), imported on first use.  Each gives ``TASK_CLASS`` (its :class:`Task`,
    built from a map name), ``behaviour_knobs(task, quality)`` and ``behaviour_policy(task, quality,
    seed)`` (quality expert or medium for the knobs)."""
    if env in WORLDS:
        return WORLDS[env]
    return importlib.import_module(f"env_{one_of(env, ENVS, 'env')}")


@functools.lru_cache(maxsize=None)
def _make_task(name: str, env: str) -> Task:
    return simulator(env).TASK_CLASS(name)


def get_task_set(name: str) -> TaskSet:
    """``TASK_SETS[name]``, with a ValueError listing the valid names for an unknown one."""
    return TASK_SETS[one_of(name, tuple(TASK_SETS), "task set")]


def task_names(env: str) -> tuple[str, ...]:
    """The maps simulator ``env`` offers: every StarCraft map of the task sets (smax; smac all but the
    SMAC-v2 ones), cn-2 .. cn-5 (mpe), every map of ``env_grid.GRID_TASKS`` (grid), the HalfCheetah
    partitions (mamujoco); a registered world's: the tasks of its task sets."""
    if env in WORLDS:
        return tuple(dict.fromkeys(t for s in TASK_SETS.values() if s.env == env for t in s.train + s.eval))
    if one_of(env, ENVS, "env") == "grid":
        return tuple(simulator("grid").GRID_TASKS)
    names = {t for s in TASK_SETS.values() if env_family(s.env) == env_family(env)
             and (env == "smax" or s.name not in SMACV2_SETS) for t in s.train + s.eval}
    return tuple(sorted(names))


def get_task(name: str, env: str = "smax") -> Task:
    """The task ``name`` in simulator ``env`` (ValueError listing the valid names otherwise; for a
    SMAC-v2 name with unequal teams, the reason SMAX cannot run it)."""
    if (m := SMACV2_NAME.fullmatch(name)) and m[2] != m[3]:
        raise ValueError(simulator("smax").SMACV2_NVSM.format(name=name))
    return _make_task(one_of(name, task_names(env), f"{env} task"), env)


# ----------------------------------------------------------------------------------------------
# Worlds of one's own (docs/own-world.md): registered at run time, no file of the project edited
# ----------------------------------------------------------------------------------------------
BUILTIN_ENVS = ENVS
WORLDS: dict[str, object] = {}               # registered world name -> its simulator module
WORLD_FILES: dict[str, tuple[str, ...]] = {}  # load_world's specs -> the worlds each registered
SIMULATOR_API = ("TASK_CLASS", "behaviour_knobs", "behaviour_policy")
TOKEN_SIZES = ("d_own", "d_oa", "d_en", "n_base_actions", "entity_actions", "d_state_ally", "d_state_en")
_WORLD_NAME, _SET_NAME = re.compile(r"[a-z][a-z0-9_]*"), re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]*")


def register_world(env: str, module, task_sets) -> None:
    """Add the world ``env`` (``--env env``, the datasets' folder ``<data-dir>/env/``) and its task
    sets (``--task-set``) to the registry.  ``module`` (usually the world's own module,
    ``sys.modules[__name__]``) gives what a built-in simulator module gives (:func:`simulator`):
    ``TASK_CLASS``, ``behaviour_knobs``, ``behaviour_policy`` and, optionally, ``QUALITIES`` (the
    dataset qualities it offers; default all of :data:`QUALITIES`).  ``task_sets``: TaskSets (a list,
    or a dict by name) whose ``env`` is ``env``, their training tasks among their evaluation tasks.
    Every task is built once here and its token maps checked; the tasks of a set must share their
    token sizes (:data:`TOKEN_SIZES`, one network serves them all).  Nothing is registered unless all is
    valid; ValueError naming the problem otherwise (a name taken by a built-in or registered world or
    task set, a missing function, a task of the wrong shape).  Only discrete-action worlds."""
    global ENVS
    sets = list(task_sets.values()) if isinstance(task_sets, dict) else list(task_sets)
    if not isinstance(env, str) or not _WORLD_NAME.fullmatch(env):
        raise ValueError(f"world name {env!r}: must be lower-case letters, digits and _, starting with a letter")
    if env in ENVS:
        raise ValueError(f"world {env!r} exists already ({'built in' if env in BUILTIN_ENVS else 'registered'}; "
                         f"taken: {', '.join(ENVS)}); choose another name")
    if missing := [a for a in SIMULATOR_API if not callable(getattr(module, a, None))]:
        raise ValueError(f"world {env!r}: its module lacks {', '.join(missing)} (docs/own-world.md)")
    if bad := [q for q in getattr(module, "QUALITIES", QUALITIES) if q not in QUALITIES]:
        raise ValueError(f"world {env!r}: QUALITIES holds {', '.join(map(str, bad))}; valid: {', '.join(QUALITIES)}")
    if not sets:
        raise ValueError(f"world {env!r}: no task set given; register at least one TaskSet")
    for k, ts in enumerate(sets):
        if not isinstance(ts, TaskSet):
            raise ValueError(f"world {env!r}: task set {ts!r} is not an envs.TaskSet")
        if ts.name in TASK_SETS or ts.name in [s.name for s in sets[:k]]:
            raise ValueError(f"task set {ts.name!r} exists already ({'built in' if ts.name in BUILTIN_SETS else 'registered'}; "
                             f"taken: {', '.join(TASK_SETS)}); choose another name")
        if not _SET_NAME.fullmatch(ts.name) or ts.env != env or not ts.train or not set(ts.train) <= set(ts.eval):
            raise ValueError(f"task set {ts.name!r}: needs a name of letters, digits, _ . -, env {env!r} (has "
                             f"{ts.env!r}) and training tasks among its evaluation tasks")
        sizes = {}                                         # the model's sizes: one network for every task of a set
        for name in dict.fromkeys(ts.train + ts.eval):
            task = module.TASK_CLASS(name)
            _check_task(task, name, env)
            sizes[name] = tuple(getattr(task, a) for a in TOKEN_SIZES)
        if len(set(sizes.values())) > 1:
            raise ValueError(f"task set {ts.name!r}: its tasks differ in {', '.join(TOKEN_SIZES)}: "
                             + "; ".join(f"{n} {v}" for n, v in sizes.items()) + "; one network serves them all")
    WORLDS[env], ENVS = module, (*ENVS, env)
    TASK_SETS.update({ts.name: ts for ts in sets})


def _check_task(task, name: str, env: str) -> None:
    """ValueError unless ``task`` is a discrete envs.Task named ``name`` in ``env`` whose token maps
    (own_idx [d_own], oa_idx [N-1, d_oa], en_idx [K_e, d_en]) index its observation."""
    where = f"world {env!r}: TASK_CLASS({name!r})"
    if not isinstance(task, Task):
        raise ValueError(f"{where} is a {type(task).__name__}, not a subclass of envs.Task")
    if (getattr(task, "name", None), getattr(task, "env", None)) != (name, env) or task.continuous:
        raise ValueError(f"{where}: needs name {name!r}, env {env!r} and discrete actions; has name "
                         f"{getattr(task, 'name', None)!r}, env {getattr(task, 'env', None)!r}, continuous={task.continuous}")
    try:
        N, K, D = task.n_agents, task.n_entities, task.obs_dim
        maps = {"own_idx": (task.own_idx, 1, None), "oa_idx": (task.oa_idx, 2, N - 1), "en_idx": (task.en_idx, 2, K)}
        limit_ok = task.episode_limit > 0 and task.n_actions > 0
    except AttributeError as e:
        raise ValueError(f"{where}: lacks {e.name} (the attributes of envs.Task, docs/own-world.md)") from None
    for attr, (idx, ndim, rows) in maps.items():
        idx = np.asarray(idx)
        if idx.ndim != ndim or (rows is not None and idx.shape[0] != rows) or idx.dtype.kind not in "iu" \
                or (idx.size and not (0 <= idx.min() and idx.max() < D)):
            raise ValueError(f"{where}: {attr} has shape {idx.shape} and values in [{idx.min(initial=0)}, "
                             f"{idx.max(initial=0)}]; needs {ndim} dims{f', {rows} rows' if rows is not None else ''} "
                             f"of integer indices into obs_dim={D}")
    if not limit_ok:
        raise ValueError(f"{where}: episode_limit and n_actions must be positive")


def load_world(spec: str) -> tuple[str, ...]:
    """Import the world ``spec``: a file (a path ending in .py) or a module on the import path (a dotted
    name), which calls :func:`register_world` when imported; returns the worlds it registered.  A spec
    loaded before is not imported again.  ValueError (one line) for a missing file or module, a module
    name taken by another module, a module that registers nothing, and register_world's own errors;
    any other error of the world's code comes with its traceback."""
    if spec in WORLD_FILES:
        return WORLD_FILES[spec]
    before = set(WORLDS)
    if spec.endswith(".py") or Path(spec).is_dir():
        path = Path(spec).resolve()
        if not path.is_file():
            raise ValueError(("a folder" if path.is_dir() else "no such file") + "; give a world's .py file")
        name, known = path.stem, sys.modules.get(path.stem)
        if known is not None and Path(getattr(known, "__file__", "") or ".").resolve() != path:
            raise ValueError(f"a module named {name!r} is imported already ({getattr(known, '__file__', None) or 'built in'}); "
                             "rename the file")
        module = known or importlib.util.module_from_spec(importlib.util.spec_from_file_location(name, path))
        if known is None:
            sys.modules[name] = module
            try:
                module.__spec__.loader.exec_module(module)
            except BaseException:
                del sys.modules[name]
                raise
    elif re.fullmatch(r"[A-Za-z_]\w*(\.[A-Za-z_]\w*)*", spec):
        try:
            module = importlib.import_module(spec)
        except ModuleNotFoundError as e:
            if e.name is None or not (spec == e.name or spec.startswith(e.name + ".")):
                raise                                      # a module the world itself imports is missing
            raise ValueError(f"no module named {e.name!r} on the import path (a file must end in .py)") from None
    else:
        raise ValueError("neither a .py file nor a module name (a.b.c)")
    new = tuple(w for w in WORLDS if w not in before) or tuple(w for w, m in WORLDS.items() if m is module)
    if not new:
        if spec.endswith(".py") and known is None:
            del sys.modules[name]                          # imported here for nothing: gone again
        raise ValueError("imported, but it registers no world: call envs.register_world(...) in it (docs/own-world.md)")
    WORLD_FILES[spec] = new
    return new


def world_specs(argv=None) -> list[str]:
    """The values of the ``--world`` flags of a command line (default ``sys.argv[1:]``), read before its
    parser is built: a world's task sets and name are choices of --task-set and --env."""
    pre = argparse.ArgumentParser(add_help=False, allow_abbrev=False)
    pre.add_argument("--world", action="append", default=[])
    return pre.parse_known_args(argv)[0].world


WORLD_HELP = ("a world of your own, imported first: a .py file or a module name that calls envs.register_world "
              "(repeatable; docs/own-world.md)")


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
        actions = self.expert.act(obs, state, avail, t, active) if (self.episode_eps < 1).any() else np.zeros((E, N), int)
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


def behaviour_knobs(task: Task, quality: str) -> dict:
    """The settings :func:`behaviour_policy` builds a task's policy from, from its simulator's tuning
    table (``env_smax.SMAX_POLICY``, ``env_grid.GRID_POLICY``, ``env_mpe.MEDIUM_EPS``); medium-replay and
    random take the medium's.  Stored with each generated file (``datasets.ensure_dataset``), so a
    change is noticed."""
    return simulator(task.env).behaviour_knobs(task, "expert" if quality == "expert" else "medium")


def behaviour_policy(task: Task, quality: str, seed: int) -> Policy:
    """Scripted stand-ins for the paper's QMIX behaviour policies (appendix "Dataset Properties").

    StarCraft (SMAX, and the real SMAC maps): ``env_smax.SmaxTactics`` -- expert: focus fire, retreat
    and (marine maps) pulling; medium: a coherent, simpler tactic, a few random actions on some maps.
    MPE CN: ``env_mpe.CnExpert``, medium = with random actions.  Grid CN: ``env_grid.GridAssignment``
    with miscoordination and hesitation for medium.  medium-replay emulates the replay buffer of the
    medium policy during training: a stream of episodes of the medium policy whose epsilon falls
    linearly from 1.0 (untrained) at the first episode to the medium epsilon at the last of
    ``REPLAY_EPISODES`` (the default dataset size; the paper's buffers hold 571-32,607 episodes), so
    win rate and return rise over the stream.  "random" is eps = 1 (for tests).  medium-expert is not a
    policy but the union of the expert and medium datasets.  MaMuJoCo has no scripted policy.
    """
    one_of(quality, ("medium", "medium-replay", "random") if task.race else ("expert", "medium", "medium-replay", "random"),
           f"behaviour quality for {task.name}")
    return simulator(task.env).behaviour_policy(task, quality, seed)


def behaviour_tag(task: Task, quality: str) -> str:
    """What made a generated file: the quality and :func:`behaviour_knobs` (medium-expert: both parts')."""
    if quality == "medium-expert":
        return " + ".join(behaviour_tag(task, q) for q in ("expert", "medium"))
    replay = f" over {REPLAY_EPISODES} episodes" if quality == "medium-replay" else ""
    return f"{quality}{replay} {json.dumps(behaviour_knobs(task, quality), sort_keys=True)}"


# the dataset functions of datasets.py, also reachable as envs.<name> (envs.load_dataset, ...)
DATASET_NAMES = ("save_dataset", "load_dataset", "read_attrs", "dataset_path", "ensure_dataset", "episode_lengths",
                 "real_steps", "dataset_wins", "dataset_properties", "paper_datasets", "stream_quarters")


def __getattr__(name: str):
    if name not in DATASET_NAMES:
        raise AttributeError(f"module 'envs' has no attribute {name!r}")
    return getattr(importlib.import_module("datasets"), name)


# ----------------------------------------------------------------------------------------------
# Command line
# ----------------------------------------------------------------------------------------------
def main(argv=None) -> None:
    world_error = None
    for spec in world_specs(argv):                          # first: their task sets are --task-set choices
        try:
            load_world(spec)
        except ValueError as e:
            world_error = f"--world {spec}: {e}"
            break
    parser = argparse.ArgumentParser(description="Generate (cached) the training datasets of task sets and print "
                                                 "their properties beside the paper's (appendix 'Dataset Properties').")
    parser.add_argument("--world", action="append", default=[], metavar="FILE.py|MODULE", help=WORLD_HELP)
    if world_error:
        parser.error(world_error)
    parser.add_argument("--task-set", nargs="+", required=True, choices=sorted(TASK_SETS))
    parser.add_argument("--quality", nargs="+", default=["medium"], choices=QUALITIES)
    parser.add_argument("--data-dir", default="data")
    parser.add_argument("--env", choices=ENVS, help="simulator (default: each task set's)")
    parser.add_argument("--episodes", type=int, default=2000, help="trajectories per task and quality (1 ... 1,000,000)")
    parser.add_argument("--seed", type=int, default=0, help="behaviour-policy seed, in [0, 2**32 - 1] as train.py's")
    args = parser.parse_args(argv)
    if not 1 <= args.episodes <= 10**6:                     # the bounds of train.py's --episodes
        parser.error(f"--episodes {args.episodes}: must be an integer in [1, 1,000,000]")
    if not 0 <= args.seed < 2**32:
        parser.error(f"--seed {args.seed}: must be an integer in [0, 2**32 - 1]")
    from checkpoint import RunError, writable_folder
    try:
        writable_folder("--data-dir", Path(args.data_dir))
    except RunError as e:
        parser.error(str(e))
    for set_name in args.task_set:                          # every task of every set in its simulator, before any work
        env = args.env or get_task_set(set_name).env
        try:
            get_task(get_task_set(set_name).train[0], env)
        except ValueError as e:
            parser.error(f"--env {env} does not run {set_name}: {e}")
    try:
        generate(args, parser)
    except KeyboardInterrupt:
        print("\ninterrupted (Ctrl-C); dataset files are written whole or not at all, so rerun the command", file=sys.stderr)
        raise SystemExit(130) from None


def generate(args, parser) -> None:
    """main's work: each dataset generated (or found) and its properties printed beside the paper's."""
    import datasets

    paper_table = datasets.paper_datasets()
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
                    path = datasets.ensure_dataset(args.data_dir, task, quality, args.episodes, args.seed)
                    data = datasets.load_dataset(path, task)
                except (OSError, KeyError) as e:                     # a file cut short, a key missing
                    parser.error(datasets.unreadable(path, task, quality, args.data_dir, e))
                except ValueError as e:                              # a quality the world lacks, no MaMuJoCo data,
                    parser.error(str(e))                             # a file of another size or with bad values
                wins = datasets.dataset_wins(path, task, data)
                props = datasets.dataset_properties(data, wins)
                paper = paper_table.get(name, {}).get(quality, (None, None, None))
                rows.append((name, quality, props, datasets.stream_quarters(wins) if quality == "medium-replay" else "-",
                             paper, float(datasets.read_attrs(path).get("generation_seconds", float("nan")))))
    fmt = lambda x, spec: "N/A" if x is None or x != x else format(x, spec)     # none, or NaN (MaMuJoCo: no wins)
    print(f"\n{'Task':<17}{'Quality':<15}{'# Traj.':>8}{'Return':>8}{'Win rate':>10}{'Length':>8}"
          f"{'Win rate by quarter':>22}{'Paper # traj.':>15}{'Paper return':>14}{'Paper win rate':>16}{'Gen. s':>8}")
    for name, quality, p, quarters, (p_traj, p_ret, p_win), seconds in rows:
        print(f"{name:<17}{quality:<15}{p['trajectories']:>8}{p['return']:>8.2f}{fmt(p['win_rate'], '.2f'):>10}"
              f"{p['length']:>8.1f}{quarters:>22}{fmt(p_traj, 'd'):>15}{fmt(p_ret, '.2f'):>14}"
              f"{fmt(p_win, '.2f'):>16}{fmt(seconds, '.1f'):>8}")


if __name__ == "__main__":
    import envs    # the simulator modules subclass envs.Task: run the module they import, not a copy as __main__
    envs.main()
