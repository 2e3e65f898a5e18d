"""Tag: a small world of one's own, the running example of docs/own-world.md (numpy only).

N hunters (the agents) and M prey (the entities) on a G x G grid of (row, col) cells, G = 4 + N.
The hunters must tag a prey together: a prey tagged by one hunter in a step is held (it does not
move that step), tagged by two or more it is caught.  Task ``tag-NvM``; the task set ``tag`` trains on
2 hunters vs 1 prey and 4 vs 2 and evaluates on those and on the unseen 3 vs 2 and 5 vs 3.

    python train.py --world examples/tag_world.py --task-set tag --quality expert --steps 200

Nothing of the project is edited: importing this file registers the world ``tag`` and its task set
(``envs.register_world`` at the end); ``--world`` on train.py's and envs.py's command lines imports
it before their flags are read.  The structure follows ``worlds/grid.py``: the Task (sizes, token maps,
``split_state``), a batched simulator, the scripted behaviour policy and its knobs, ``TASK_CLASS``.
"""
from __future__ import annotations

import re
import sys

import numpy as np

import envs
from envs import Task, TaskSet, gather

TAG_NAME = re.compile(r"tag-(\d+)v(\d+)")
MOVES = np.array([[0, 0], [-1, 0], [1, 0], [0, -1], [0, 1]])    # stay, north, south, west, east; (row, col)
REACH = 1                                                       # Chebyshev distance at which a hunter can tag
PREY_MOVES = 0.6                                                # probability that a free prey flees in a step
EPISODE_LIMIT = 30
D_OWN, D_OA, D_EN = 2, 3, 4                                     # token sizes


class TagTask(Task):
    """tag-NvM: N hunters, M prey (2 <= N <= 8, 1 <= M <= N) on a (4 + N)-sided grid.

    Reset: hunters and prey on distinct uniform cells.  Actions (``n_base_actions`` 5, then one per
    prey): 0 stay, 1 north (row - 1), 2 south, 3 west (col - 1), 4 east, 5 + j tag prey j.  A move off
    the grid is unavailable; tag j is available while prey j is free and within ``REACH`` (Chebyshev)
    of the hunter.  A step: tags first (a prey tagged by two or more hunters is caught and leaves the
    grid, by one it is held), then the hunters move (cells may be shared), then every free prey that
    is not held flees with probability ``PREY_MOVES``: it takes the on-grid move (stay included)
    farthest from its nearest hunter (Manhattan distance, after the hunters' moves; ties at random).
    Reward 1 per prey caught; the episode is won, and ends (``terminated``), when all are caught, and
    times out after ``EPISODE_LIMIT`` steps (not terminated).

    Observation of hunter i (2 + 3(N-1) + 4M), in tokens: own ``(row, col) / G``; other hunter k (index
    order, skipping i) ``(drow, dcol) / G, 1`` relative to hunter i; prey j ``(drow, dcol) / G, 1,
    in_reach`` while free, all zero once caught.  State (2N + 3M): every hunter's ``(row, col) / G``,
    then every prey's ``(row, col) / G, free`` (a caught prey keeps its last cell); :meth:`split_state`
    gives the mixer hunter i (2) and prey j (3).  Every token is the same function of its own hunter
    or prey, so permuting the hunters permutes the observations' rows and their other-hunter tokens.
    """

    env = "tag"
    n_base_actions = 5
    entity_actions = True
    d_state_ally, d_state_en = 2, 3

    def __init__(self, name: str):
        m = TAG_NAME.fullmatch(name)
        if not m or not (1 <= int(m[2]) <= int(m[1]) <= 8 and int(m[1]) >= 2):
            raise ValueError(f"unknown tag task {name!r}: tag-NvM with 2 <= N <= 8 hunters, 1 <= M <= N prey")
        N, M = int(m[1]), int(m[2])
        self.name, self.n_agents, self.n_entities = name, N, M
        self.size, self.episode_limit = 4 + N, EPISODE_LIMIT
        self.obs_dim, self.state_dim = D_OWN + D_OA * (N - 1) + D_EN * M, 2 * N + 3 * M
        self.own_idx = np.arange(D_OWN)
        self.oa_idx = D_OWN + np.arange(D_OA * (N - 1)).reshape(N - 1, D_OA)
        self.en_idx = D_OWN + D_OA * (N - 1) + np.arange(D_EN * M).reshape(M, D_EN)

    def split_state(self, state):
        N, M = self.n_agents, self.n_entities
        return gather(state, np.arange(2 * N).reshape(N, 2)), gather(state, 2 * N + np.arange(3 * M).reshape(M, 3))

    def positions(self, state: np.ndarray):
        """state [..., 2N + 3M] -> hunters' cells int [..., N, 2], prey's cells int [..., M, 2],
        prey free bool [..., M]."""
        N, M, G = self.n_agents, self.n_entities, self.size
        hunters = np.rint(state[..., : 2 * N] * G).astype(np.int64).reshape(*state.shape[:-1], N, 2)
        prey = state[..., 2 * N:].reshape(*state.shape[:-1], M, 3)
        return hunters, np.rint(prey[..., :2] * G).astype(np.int64), prey[..., 2] > 0.5

    def _simulator(self, n_envs: int):
        return TagSimulator(self, n_envs)


class TagSimulator:
    """The tag world for ``n_envs`` episodes at once (envs.Simulator): int cells [E, N, 2] and [E, M, 2]."""

    def __init__(self, task: TagTask, n_envs: int):
        self.task, self.n_envs = task, n_envs

    def reset(self, seed, ids):
        """Episode ``ids[e]`` draws its layout and its prey's moves from the generator ``(seed, ids[e])``."""
        N, M, G = self.task.n_agents, self.task.n_entities, self.task.size
        self.rngs = [np.random.default_rng((seed, int(i))) for i in ids]
        cells = np.stack([rng.choice(G * G, N + M, replace=False) for rng in self.rngs])     # [E, N + M]
        cells = np.stack(np.divmod(cells, G), -1)
        return self.reset_to(cells[:, :N], cells[:, N:], np.ones((len(ids), M), bool))

    def reset_to(self, hunters, prey, free):
        """Start every episode from given cells (hunters [E, N, 2], prey [E, M, 2]) and free prey [E, M]."""
        self.hunters, self.prey, self.free = np.array(hunters), np.array(prey), np.array(free, bool)
        if not hasattr(self, "rngs"):
            self.rngs = [np.random.default_rng(e) for e in range(len(self.hunters))]
        self.t = 0
        return self._view()

    def _in_reach(self):                                                    # [E, N, M]
        near = np.abs(self.hunters[:, :, None] - self.prey[:, None]).max(-1) <= REACH
        return near & self.free[:, None]

    def _view(self):
        task, G = self.task, self.task.size
        E, N, M = self.hunters.shape[0], task.n_agents, task.n_entities
        others = np.array([[k for k in range(N) if k != i] for i in range(N)], np.int64).reshape(N, N - 1)
        own = self.hunters / G                                                          # [E, N, 2]
        rel = (self.hunters[:, others] - self.hunters[:, :, None]) / G                  # [E, N, N-1, 2]
        oa = np.concatenate([rel, np.ones((E, N, N - 1, 1))], -1)
        reach = self._in_reach()
        en = np.concatenate([(self.prey[:, None] - self.hunters[:, :, None]) / G, np.ones((E, N, M, 1)),
                             reach[..., None]], -1) * self.free[:, None, :, None]       # [E, N, M, 4]
        obs = np.concatenate([own, oa.reshape(E, N, -1), en.reshape(E, N, -1)], -1).astype(np.float32)
        state = np.concatenate([(self.hunters / G).reshape(E, -1),
                                np.concatenate([self.prey / G, self.free[..., None]], -1).reshape(E, -1)], -1)
        ahead = self.hunters[:, :, None] + MOVES                                        # [E, N, 5, 2]
        avail = np.concatenate([((ahead >= 0) & (ahead < G)).all(-1), reach], -1).astype(np.int32)
        return obs, state.astype(np.float32), avail

    def step(self, actions):
        G, M = self.task.size, self.task.n_entities
        tags = (actions[..., None] == 5 + np.arange(M)) & self._in_reach()               # [E, N, M] valid tags
        count = tags.sum(1)                                                             # [E, M]
        caught = self.free & (count >= 2)
        held = count == 1
        self.free &= ~caught
        move = np.where(actions < 5, actions, 0)
        ahead = self.hunters + MOVES[move]
        self.hunters = np.where(((ahead >= 0) & (ahead < G)).all(-1, keepdims=True), ahead, self.hunters)
        prey_ahead = self.prey[:, :, None] + MOVES                                      # [E, M, 5, 2]
        # [E, M, 5] to the nearest hunter
        gap = np.abs(prey_ahead[:, :, :, None] - self.hunters[:, None, None]).sum(-1).min(-1)
        gap = np.where(((prey_ahead >= 0) & (prey_ahead < G)).all(-1), gap, -1)          # off the grid: never
        for e, rng in enumerate(self.rngs):                                              # one generator per episode
            go, pick = rng.random(M) < PREY_MOVES, (gap[e] + 0.5 * rng.random((M, 5))).argmax(-1)
            mover = go & self.free[e] & ~held[e]
            self.prey[e, mover] = prey_ahead[e, mover, pick[mover]]
        self.t += 1
        won = ~self.free.any(1)
        done = won | (self.t >= self.task.episode_limit)
        return (*self._view(), caught.sum(1).astype(np.float64), done, won, won)

    def close(self):
        pass


class TagHunters:
    """The scripted expert, from the state.  Every step the free prey are shared out: each prey in
    turn (the one nearest to a hunter first) gets the two nearest hunters not yet given one; hunters
    left over join their nearest prey.  A hunter within reach of its prey tags it (a lone tag holds it
    until the partner arrives); otherwise it steps along the axis with the larger gap."""

    def __init__(self, task: TagTask):
        self.task = task

    def reset(self, n_envs: int) -> None:
        pass

    def goals(self, hunters, prey, free) -> np.ndarray:
        """[E, N]: the prey each hunter heads for (-1: none left)."""
        E, N = hunters.shape[:2]
        dist = np.abs(hunters[:, :, None] - prey[:, None]).max(-1) + np.where(free[:, None], 0, 10**6)   # [E, N, M]
        goal = np.full((E, N), -1)
        for e in range(E):
            live = np.flatnonzero(free[e])
            for j in live[np.argsort(dist[e][:, live].min(0), kind="stable")]:
                idle = np.flatnonzero(goal[e] < 0)
                goal[e, idle[np.argsort(dist[e, idle, j], kind="stable")[:2]]] = j
            if live.size:
                goal[e, goal[e] < 0] = dist[e, goal[e] < 0].argmin(-1)
        return goal

    def act(self, obs, state, avail, t, active):
        hunters, prey, free = self.task.positions(state)
        goal = self.goals(hunters, prey, free)
        E, N = goal.shape
        target = prey[np.arange(E)[:, None], np.maximum(goal, 0)]                        # [E, N, 2]
        delta = target - hunters
        vert, horiz = np.where(delta[..., 0] < 0, 1, 2), np.where(delta[..., 1] < 0, 3, 4)
        step = np.where(np.abs(delta[..., 0]) >= np.abs(delta[..., 1]), vert, horiz)
        tag = 5 + np.maximum(goal, 0)
        can_tag = (goal >= 0) & (np.take_along_axis(avail, tag[..., None], -1)[..., 0] > 0)
        actions = np.where(can_tag, tag, np.where(goal >= 0, step, 0))
        ok = np.take_along_axis(avail, actions[..., None], -1)[..., 0] > 0
        return np.where(ok, actions, 0)


# The knob of each quality: the probability that a hunter acts at random in a step (envs.with_exploration).
TAG_POLICY = {"expert": {"eps": 0.0}, "medium": {"eps": 0.6}}
QUALITIES = ("expert", "medium", "medium-expert", "medium-replay")      # the datasets it offers (optional)


def behaviour_knobs(task: Task, quality: str) -> dict:
    """The settings of ``quality`` (expert or medium), stored with each generated dataset."""
    return dict(TAG_POLICY[quality])


def behaviour_policy(task: Task, quality: str, seed: int) -> envs.Policy:
    """:class:`TagHunters`, with random actions on top as ``envs.with_exploration`` says: none for
    expert, a constant ``eps`` for medium, falling from 1 to the medium's for medium-replay."""
    return envs.with_exploration(TagHunters(task), quality, envs.behaviour_knobs(task, quality)["eps"], seed)


TASK_CLASS = TagTask
TAG_SETS = [TaskSet("tag", train=("tag-2v1", "tag-4v2"), eval=("tag-2v1", "tag-3v2", "tag-4v2", "tag-5v3"), env="tag")]
envs.register_world("tag", sys.modules[__name__], TAG_SETS)
