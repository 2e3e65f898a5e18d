"""Cooperative navigation (CN) in the grid world of the paper's CN table and of the ODIS CN files
(numpy only; the default world of the ``cn`` task set): the tasks, the batched simulator, a
PettingZoo ``ParallelEnv`` of it and the behaviour policy with its tuning.

Where the public code (the ODIS/STAIRS grid world) is followed rather than the paper, which is
silent on it: the timeout step is marked ``terminated`` too (``GRID_TIMEOUT_TERMINATES``; PyMARL's
runner gets no ``episode_limit`` flag from that world, so its files do).  Where this world differs
from the public one: a layout in which the landmarks cannot all be placed is drawn again (the
public world fails on it).
"""
from __future__ import annotations

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from worlds import core
from worlds.core import Task, gather

# The public code's map table: task -> (grid side, sight, episode limit).
GRID_TASKS = {"cn-2": (6, 5, 50), "cn-3": (8, 7, 50), "cn-4": (10, 9, 50), "cn-5": (12, 11, 50),
              "cn-6": (15, 14, 50), **{f"cn-{n}": (15, 14, 70) for n in range(7, 11)},
              "cn-11": (18, 17, 70), "cn-12": (18, 17, 70), "cn-15": (20, 19, 80)}
GRID_REACH = 2                                          # Chebyshev distance at which an agent covers a landmark
GRID_MOVES = np.array([[0, 0], [-1, 0], [1, 0], [0, -1], [0, 1]])   # none, north, south, west, east; (row, col)
GRID_TIMEOUT_TERMINATES = True                          # as in the ODIS CN files (module docstring)


class GridTask(Task):
    """cn-N in the grid world of the paper's CN table and the ODIS CN files (the public code's world).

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
        return gather(state, np.arange(2 * N).reshape(N, 2)), gather(state, 2 * N + np.arange(2 * N).reshape(N, 2))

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
        # [E, N, 2] sidesteps, goal side first
        aside = np.stack([other, np.where(first, 7 - other, 3 - other)], -1)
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

# Grid CN (noise, greedy, hesitate) of :class:`GridAssignment` per quality, with task overrides,
# tuned to the paper's success rates CN-2 1.00 / 0.62, CN-4 0.72 / 0.43 (expert / medium).  The
# shared plan alone succeeds on cn-4 in 1.00 of the episodes, so cn-4's expert plans with noise.
GRID_POLICY = {"expert": (0.0, 0.0, 0.0), "medium": (1.0, 0.4, 0.2),
               ("cn-4", "expert"): (0.9, 0.0, 0.0), ("cn-2", "medium"): (0.0, 1.0, 0.2)}


def behaviour_knobs(task: Task, quality: str) -> dict:
    """:class:`GridAssignment`'s (noise, greedy, hesitate) for ``quality`` (expert or medium): ``GRID_POLICY``."""
    return dict(zip(("noise", "greedy", "hesitate"), GRID_POLICY.get((task.name, quality), GRID_POLICY[quality])))


def behaviour_policy(task: Task, quality: str, seed: int) -> core.Policy:
    """:class:`GridAssignment` with the knobs of ``GRID_POLICY``: expert and medium as they are (the
    medium's weakness is in its knobs), medium-replay and random with random actions on top as
    ``envs.behaviour_policy`` says (falling to none: the medium itself)."""
    base = GridAssignment(task, **behaviour_knobs(task, core.knobs_quality(quality)), seed=seed)
    return base if quality in ("expert", "medium") else core.with_exploration(base, quality, 0.0, seed)


TASK_CLASS = GridTask
