"""The registry of worlds: the task sets, one :class:`Task` per map and simulator (each simulator's
module, ``worlds/<env>.py``, imported when its first task is made), worlds of one's own added at run
time (:func:`register_world`, docs/own-world.md) and the behaviour policies by task and quality.
``envs.py`` gives all of it, with the datasets, as one module."""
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

import numpy as np

import stairs
from worlds.core import (
    QUALITIES,
    REPLAY_EPISODES,
    SMACV2_NAME,
    SMACV2_SETS,
    Policy,
    Task,
    TaskSet,
    knobs_quality,
    one_of,
)

BUILTIN_ENVS = ("smax", "smac", "grid", "mpe", "mamujoco")
CN_ENVS = ("grid", "mpe")           # the two cooperative-navigation worlds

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
    # appendix "MaMuJoCo": joint partitions of HalfCheetah, sources then the unseen ones (mamujoco)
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


# ----------------------------------------------------------------------------------------------
# Registry
# ----------------------------------------------------------------------------------------------
def simulator(env: str):
    """The module of simulator ``env`` (``smax``, ``smac``, ..., or a world given to
    :func:`register_world`), imported on first use.  Each gives ``TASK_CLASS`` (its :class:`Task`,
    built from a map name), ``behaviour_knobs(task, quality)`` and ``behaviour_policy(task, quality,
    seed)`` (quality expert or medium for the knobs)."""
    if env in WORLDS:
        return WORLDS[env]
    return importlib.import_module(f"worlds.{one_of(env, env_names(), 'env')}")


@functools.lru_cache(maxsize=None)
def _make_task(name: str, env: str) -> Task:
    return simulator(env).TASK_CLASS(name)


def get_task_set(name: str) -> TaskSet:
    """``TASK_SETS[name]``, with a ValueError listing the valid names for an unknown one."""
    return TASK_SETS[one_of(name, tuple(TASK_SETS), "task set")]


def task_names(env: str) -> tuple[str, ...]:
    """The maps simulator ``env`` offers: every StarCraft map of the task sets (smax; smac all but the
    SMAC-v2 ones), cn-2 .. cn-5 (mpe), every map of ``grid.GRID_TASKS`` (grid), the HalfCheetah
    partitions (mamujoco); a registered world's: the tasks of its task sets."""
    if env in WORLDS:
        return tuple(dict.fromkeys(t for s in TASK_SETS.values() if s.env == env for t in s.train + s.eval))
    if one_of(env, env_names(), "env") == "grid":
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
WORLDS: dict[str, object] = {}               # registered world name -> its simulator module
WORLD_FILES: dict[str, tuple[str, ...]] = {}  # load_world's specs -> the worlds each registered


def env_names() -> tuple[str, ...]:
    """Every simulator: the built-in ones, then the registered worlds."""
    return (*BUILTIN_ENVS, *WORLDS)


SIMULATOR_API = ("TASK_CLASS", "behaviour_knobs", "behaviour_policy")
TOKEN_SIZES = tuple(f.name for f in dataclasses.fields(stairs.TaskSizes))   # what one network fixes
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
    sets = list(task_sets.values()) if isinstance(task_sets, dict) else list(task_sets)
    if not isinstance(env, str) or not _WORLD_NAME.fullmatch(env):
        raise ValueError(f"world name {env!r}: must be lower-case letters, digits and _, starting with a letter")
    if env in env_names():
        raise ValueError(f"world {env!r} exists already ({'built in' if env in BUILTIN_ENVS else 'registered'}; "
                         f"taken: {', '.join(env_names())}); choose another name")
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
            raise ValueError(f"task set {ts.name!r} exists already "
                             f"({'built in' if ts.name in BUILTIN_SETS else 'registered'}; "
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
    WORLDS[env] = module
    TASK_SETS.update({ts.name: ts for ts in sets})


def _check_task(task, name: str, env: str) -> None:
    """ValueError unless ``task`` is a discrete envs.Task named ``name`` in ``env`` whose token maps
    (own_idx [d_own], oa_idx [N-1, d_oa], en_idx [K_e, d_en]) index its observation."""
    where = f"world {env!r}: TASK_CLASS({name!r})"
    if not isinstance(task, Task):
        raise ValueError(f"{where} is a {type(task).__name__}, not a subclass of envs.Task")
    if (getattr(task, "name", None), getattr(task, "env", None)) != (name, env) or task.continuous:
        raise ValueError(f"{where}: needs name {name!r}, env {env!r} and discrete actions; has name "
                         f"{getattr(task, 'name', None)!r}, env {getattr(task, 'env', None)!r}, "
                         f"continuous={task.continuous}")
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
            raise ValueError(f"a module named {name!r} is imported already "
                             f"({getattr(known, '__file__', None) or 'built in'}); rename the file")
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


def behaviour_knobs(task: Task, quality: str) -> dict:
    """The settings :func:`behaviour_policy` builds a task's policy from, from its simulator's tuning
    table (``smax.SMAX_POLICY``, ``grid.GRID_POLICY``, ``mpe.MEDIUM_EPS``); medium-replay and
    random take the medium's.  Stored with each generated file (``datasets.ensure_dataset``), so a
    change is noticed."""
    return simulator(task.env).behaviour_knobs(task, knobs_quality(quality))


def behaviour_policy(task: Task, quality: str, seed: int) -> Policy:
    """Scripted stand-ins for the paper's QMIX behaviour policies (appendix "Dataset Properties").

    StarCraft (SMAX, and the real SMAC maps): ``smax.SmaxTactics`` -- expert: focus fire, retreat
    and (marine maps) pulling; medium: a coherent, simpler tactic, a few random actions on some maps.
    MPE CN: ``mpe.CnExpert``, medium = with random actions.  Grid CN: ``grid.GridAssignment``
    with miscoordination and hesitation for medium.  medium-replay emulates the replay buffer of the
    medium policy during training: a stream of episodes of the medium policy whose epsilon falls
    linearly from 1.0 (untrained) at the first episode to the medium epsilon at the last of
    ``REPLAY_EPISODES`` (the default dataset size; the paper's buffers hold 571-32,607 episodes), so
    win rate and return rise over the stream.  "random" is eps = 1 (for tests).  medium-expert is not a
    policy but the union of the expert and medium datasets.  MaMuJoCo has no scripted policy.
    """
    one_of(quality, ("medium", "medium-replay", "random") if task.race
           else ("expert", "medium", "medium-replay", "random"), f"behaviour quality for {task.name}")
    return simulator(task.env).behaviour_policy(task, quality, seed)


def behaviour_tag(task: Task, quality: str) -> str:
    """What made a generated file: the quality and :func:`behaviour_knobs` (medium-expert: both parts')."""
    if quality == "medium-expert":
        return " + ".join(behaviour_tag(task, q) for q in ("expert", "medium"))
    replay = f" over {REPLAY_EPISODES} episodes" if quality == "medium-replay" else ""
    return f"{quality}{replay} {json.dumps(behaviour_knobs(task, quality), sort_keys=True)}"
