"""The real SMAC (StarCraft II) adapter: its maps with the observation and state layout of the ODIS
files, so the ODIS datasets load and decompose here without anything installed; only running
episodes needs ``smac`` and StarCraft II (a clear RuntimeError, ``SMAC_INSTALL``, says what to
install).  Behaviour policies: the StarCraft tactics of ``smax``.
"""
from __future__ import annotations

import numpy as np

from worlds import smax
from worlds.core import Task, gather

# the StarCraft behaviour policies: SMAX's scripted tactics and their tuning (smax.SMAX_POLICY)
behaviour_knobs, behaviour_policy = smax.behaviour_knobs, smax.behaviour_policy

# SMAC episode limits of the maps shipped with smac (smac_maps.py); other maps (the ODIS extra
# maps) take theirs from the simulator once StarCraft II runs.
SMAC_LIMITS = {"3m": 60, "8m": 120, "25m": 150, "5m_vs_6m": 70, "8m_vs_9m": 120, "10m_vs_11m": 150,
               "27m_vs_30m": 180, "2s3z": 120, "3s5z": 150}
SMAC_INSTALL = ("the SMAC adapter needs the real StarCraft II: `pip install pysc2 "
                "git+https://github.com/oxwhirl/smac.git`, StarCraft II (4.10) with the SMAC maps, and "
                "SC2PATH pointing at it; or use env='smax', the embedded stand-in")


class SmacTask(Task):
    """A map of the real SMAC (StarCraft II), with the observation layout of the ODIS files
    (the tests decode the ODIS 3m file with it): ``[move 4 | K_e enemies x nf | N-1 allies x nf | own]``, nf = 5
    for marines (visible/available, distance, rel x, rel y, health), 8 on stalker-zealot maps (+ shield, 2 type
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
        allies, enemies = smax.starcraft_units(name)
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
        ally = gather(state, np.arange(a_end).reshape(N, self._ally_f))
        enemy = gather(state, a_end + np.arange(K * self._en_f).reshape(K, self._en_f))
        last = gather(state, e_end + np.arange(N * A).reshape(N, A))   # [..., N, A]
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



TASK_CLASS = SmacTask
