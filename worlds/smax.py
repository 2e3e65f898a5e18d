"""SMAX, the embedded StarCraft stand-in (jaxmarl's ``HeuristicEnemySMAX``), and SMAC-v2 on SMAX:
the tasks, the batched simulator and the scripted StarCraft behaviour policies with their tuning.

The StarCraft task sets (marine_easy, marine_hard, stalker_zealot) run on SMAX by default; the real
StarCraft II is ``smac``.  jax and jaxmarl are imported on first use (:func:`_jax`).

SMAC-v2 (paper appendix "SMAC-V2"; task sets ``terran``, ``protoss``, ``zerg``: train on 3, 5 and 10
per side, evaluate on 3-12) runs on SMAX's SMAC-v2 scenario, with these deviations from the paper's
StarCraft II SMAC-v2: each race has only its two SMAX units (Terran marine / marauder, Protoss
stalker / zealot, Zerg zergling / hydralisk), drawn 0.5 / 0.5 -- the paper's 0.45 / 0.45
renormalised, as SMAX has no medivac, colossus or baneling (the paper's 0.10 units) -- and no shields
or healing; the enemies get the allies' types (SMAX's rule; n_vs_n only, ``SMACV2_NVSM``); start
positions are SMAX's surround-or-reflect (p = 0.5, as the paper's); the enemy is SMAX's heuristic;
episodes last at most SMAX's 100 steps of 0.5 s game time (what SMAX's own smacv2 scenarios use;
SMAC-v2's StarCraft limit is not followed).  Behaviour data: medium and medium-replay only, from
scripted tactics (``SMAX_POLICY``), not QMIX.
"""
from __future__ import annotations

import functools
import os
import re
from pathlib import Path

import numpy as np

from worlds import core
from worlds.core import Task, gather, one_of
from worlds.files import descriptors_to

# SMAC-v2 on SMAX (paper appendix "SMAC-V2", tables tab:smacv2_race_configs and tab:smacv2): a race's
# unit types drawn per episode with these weights, the same types for the enemies, SMAX's
# surround-or-reflect start positions (p = 0.5, as the paper's).  The paper's weights are 0.45 / 0.45
# plus 0.10 of a unit SMAX lacks (medivac, colossus, baneling; SMAX has no shields or healing either):
# the two SMAX units of each race, renormalised to 0.5 / 0.5 (module docstring).
SMACV2_RACES = {"terran": {"marine": 0.5, "marauder": 0.5}, "protoss": {"stalker": 0.5, "zealot": 0.5},
                "zerg": {"zergling": 0.5, "hydralisk": 0.5}}
SMACV2_NVSM = ("SMAC-v2 maps on SMAX must be n_vs_n: SMAX's unit-type generator copies the allies' types to the "
               "enemies and leaves any extra enemy a marine (its `.at[].set()` result is discarded), so {name} "
               "would not draw its extra enemies from the race; the paper's SMAC-v2 tasks are all n_vs_n")


def starcraft_units(name: str) -> tuple[list[str], list[str]]:
    """Unit lists (allies, enemies) of a map name: ``3m``, ``5m_vs_6m``, ``2s3z``."""
    if m := re.fullmatch(r"(\d+)m(?:_vs_(\d+)m)?", name):
        return ["marine"] * int(m[1]), ["marine"] * int(m[2] or m[1])
    m = re.fullmatch(r"(\d+)s(\d+)z", name)
    units = ["stalker"] * int(m[1]) + ["zealot"] * int(m[2])
    return units, list(units)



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
        if m := core.SMACV2_NAME.fullmatch(name):
            if m[2] != m[3]:
                raise ValueError(SMACV2_NVSM.format(name=name))
            self.race, self.unit_types = m[1], None
            self.n_agents = self.n_entities = int(m[2])
        else:
            allies, enemies = starcraft_units(name)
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
        units = gather(state, self._state_idx)                     # [..., M, 12]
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

    weights = SMACV2_RACES[one_of(race, tuple(SMACV2_RACES), "race")]
    types = jnp.array([SMAX_TYPES.index(u) for u in weights], jnp.uint8)
    p = jnp.array(list(weights.values()), jnp.float32)

    class RaceUnitTypes(Distribution):
        def generate(self, key):
            allies = jax.random.choice(key, types, (self.n_allies,), p=p)
            return jnp.concatenate([allies, allies]).astype(jnp.uint8)

    return RaceUnitTypes(n_allies, n_enemies, SMAX_MAP_SIZE, SMAX_MAP_SIZE)


def _jax():
    """Import jax + jaxmarl on first use (silencing jaxmarl's import prints), with a persistent
    compilation cache in ``$STAIRS_JAX_CACHE`` (default ``~/.cache/stairs/jax``)."""
    with descriptors_to(os.devnull, (1,)):                  # jaxmarl prints when imported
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

    task = SmaxTask(name)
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

    keys = lambda seed, ids, t: jax.vmap(lambda i: jax.random.fold_in(jax.random.fold_in(jax.random.PRNGKey(seed), i),
                                                                      t))(ids)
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
        self.target = one_of(target, self.TARGETS, "SMAX target rule")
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
        dmg, dps = (SMAX_UNITS["attack"][kind[:, :N]],
                    SMAX_UNITS["attack"][kind[:, :N]] / SMAX_UNITS["cooldown"][kind[:, :N]])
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
        # ranged allies step back from slower, shorter-range enemies
        if self.kite:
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




# :class:`SmaxTactics` knobs per quality, by family (marine, marine_vs: more enemies than allies,
# stalker_zealot) with task overrides (an override replaces the family entry), tuned on 256 episodes
# per map to the paper's win rates (appendix "Dataset Properties", ``results/paper_datasets.json``); ``eps``: random
# actions on top (``envs.EpsilonPolicy``).  The full expert wins 0.99 on 5m_vs_6m and 1.00 on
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


def _family(task: Task) -> str:
    """The ``SMAX_POLICY`` family of a StarCraft task: its SMAC-v2 race, stalker_zealot, marine_vs or marine."""
    if task.race:
        return task.race
    if not task.name.endswith("m"):
        return "stalker_zealot"
    return "marine_vs" if "_vs_" in task.name else "marine"


def behaviour_knobs(task: Task, quality: str) -> dict:
    """:class:`SmaxTactics` settings of a StarCraft task for ``quality`` (expert or medium): its own
    ``SMAX_POLICY`` entry, else its family's."""
    return dict(SMAX_POLICY.get((task.name, quality), SMAX_POLICY[(_family(task), quality)]))


def behaviour_policy(task: Task, quality: str, seed: int) -> core.Policy:
    """:class:`SmaxTactics` with the knobs of ``SMAX_POLICY`` -- expert: focus fire, retreat and
    (marine maps) pulling; medium: a coherent, simpler tactic (worse target choice, no retreat,
    walking alone or pulling impatiently) with its ``eps`` of random actions; medium-replay and random
    as ``envs.behaviour_policy`` says."""
    knobs = behaviour_knobs(task, core.knobs_quality(quality))
    eps = knobs.pop("eps", 0.0)
    return core.with_exploration(SmaxTactics(task, **knobs), quality, eps, seed)


TASK_CLASS = SmaxTask
