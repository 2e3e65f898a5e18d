"""MaMuJoCo HalfCheetah (the paper's appendix "MaMuJoCo"): the joint partitions as tasks (continuous
actions, one per own joint; joints as tokens), the lock-step simulator, and the single-agent robot's
episodes cut into any partition's dataset layout (:meth:`MamujocoTask.record`).  gymnasium_robotics is
imported on first use.  There is no scripted behaviour policy: the data come from a trained one
(``tools/hc_behaviour.py``).
"""
from __future__ import annotations

import re

import numpy as np

from worlds import core
from worlds.core import Task, gather, one_of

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
            one_of(j, HC_JOINTS, "HalfCheetah joint")
            if j in seen:
                raise ValueError(f"joint {j!r} is in the partition twice (agents {seen[j]} and {i})")
            seen[j] = i
    if missing := [j for j in HC_JOINTS if j not in seen]:
        raise ValueError(f"joints {', '.join(missing)} belong to no agent; "
                         f"a partition covers all of {', '.join(HC_JOINTS)}")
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
    data_keys = core.CONTINUOUS_KEYS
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
        self.own_mask = np.array([[k < len(g) for k in range(Ko)] for g in self.groups],
                                 bool).reshape(self.n_agents, Ko)
        self.other_mask = np.array([[k < len(nb) for k in range(Kx)] for nb in self.neighbours],
                                   bool).reshape(self.n_agents, Kx)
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
        ent = gather(state, self.en_idx) * keep                                   # [..., 9, 2]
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
                                        agent_factorization={"partition": partition, "edges": edges,
                                                            "globals": globals_},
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
        idx = np.array([[HC_CHAIN.index(g[k]) if k < len(g) else 0 for k in range(self.n_actions)]
                        for g in self.groups])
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

    def check_actions(self, path, actions: np.ndarray, stored: str | None) -> None:
        """A dataset's actions [E, T1, N, Ko] against this partition (``datasets.load_dataset``):
        float, of the partition ``stored`` in the file's attributes (when it has one), none on a joint
        slot an agent does not own (ValueError naming the problem)."""
        if not np.issubdtype(actions.dtype, np.floating):
            raise ValueError(f"{path}: actions are {actions.dtype}, but task {self.name} has continuous "
                             f"actions (float, one per own joint)")
        if stored is not None and stored != partition_tag(self):
            raise ValueError(f"{path}: the file's partition is {stored}, not task {self.name}'s {partition_tag(self)}")
        extra = np.abs(actions).max(axis=(0, 1)) * ~self.own_mask                   # [N, Ko]
        if extra.any():
            i, j = np.argwhere(extra)[0]
            raise ValueError(f"{path}: agent {i} of task {self.name} owns {len(self.groups[i])} joints "
                             f"({', '.join(self.groups[i])}), but the file has actions in its action dim {j}: "
                             f"the file's action dims do not match the partition")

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


def partition_tag(task: Task) -> str:
    """A partition as stored in a file's attributes: agents' joints, "bfoot,bshin|bthigh,..."."""
    return "|".join(",".join(g) for g in task.groups)


def behaviour_knobs(task: Task, quality: str) -> dict:
    """MaMuJoCo has no scripted behaviour policy (ValueError saying where its data come from)."""
    raise ValueError(f"{task.name} ({task.env}): no scripted behaviour policy; its data come from a trained one: "
                     f"python -m tools.hc_behaviour train, then python -m tools.hc_behaviour record")


def behaviour_policy(task: Task, quality: str, seed: int) -> core.Policy:
    """MaMuJoCo has no scripted behaviour policy (the ValueError of :func:`behaviour_knobs`)."""
    return behaviour_knobs(task, quality)


TASK_CLASS = MamujocoTask
