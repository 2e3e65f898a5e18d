"""Cooperative navigation (CN) in mpe2's ``simple_spread`` (continuous physics, discrete actions):
the tasks, the lock-step simulator and the behaviour policies.  Not the paper's CN world (that is the
grid world, ``grid``, the default for ``cn``); mpe2 is imported on first use.
"""
from __future__ import annotations

import numpy as np

from worlds import core
from worlds.core import Task, gather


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
        ally = gather(state, 6 * N * np.arange(N)[:, None] + np.arange(4))
        landmarks = gather(state, self.en_idx) + gather(state, np.array([2, 3]))[..., None, :]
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

# MPE CN medium epsilon (the MPE expert with random actions; MPE is not the paper's world).
MEDIUM_EPS = {"cn": 0.3, "cn-4": 0.22}


def behaviour_knobs(task: Task, quality: str) -> dict:
    """The epsilon of random actions of ``quality`` (expert or medium): ``MEDIUM_EPS``, none for expert."""
    return {} if quality == "expert" else {"eps": MEDIUM_EPS.get(task.name, MEDIUM_EPS["cn"])}


def behaviour_policy(task: Task, quality: str, seed: int) -> core.Policy:
    """:class:`CnExpert`; medium = with ``MEDIUM_EPS`` random actions, medium-replay and random as
    ``envs.behaviour_policy`` says."""
    return core.with_exploration(CnExpert(task), quality,
                                 behaviour_knobs(task, core.knobs_quality(quality)).get("eps", 0.0), seed)


TASK_CLASS = MpeTask
