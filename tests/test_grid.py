"""Tests of the grid cooperative-navigation world (grid.GridTask: the public code's world): the rules as
properties and against slow literal oracles, the replay of the real ODIS cn-2 expert file step by
step, the behaviour policies, the PettingZoo face, bad files, and the trainer on the real file."""
import itertools
import json
from collections import defaultdict

import h5py
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

import envs
from conftest import ODIS, needs_shared
from worlds import grid

ODIS_CN2 = ODIS / "cn-2" / "expert" / "part_0.h5"
STEP = {0: (0, 0), 1: (-1, 0), 2: (1, 0), 3: (0, -1), 4: (0, 1)}


def sim_at(task, agents, landmarks):
    """A simulator started in the given 0-based cells [E, N, 2] each."""
    sim = task._simulator(len(agents))
    state = np.concatenate([agents, landmarks], 1).reshape(len(agents), -1) + 1
    return sim, sim.reset_to(state)


# ---- slow literal oracles of the public world ------------------------------------------------------
def slow_step(agents, actions, size):
    """The public world's move rule, literally: a dict from target cell to the agents heading there."""
    claims = defaultdict(list)
    for i, ((r, c), a) in enumerate(zip(agents, actions)):
        dr, dc = STEP[a]
        if not (0 <= r + dr < size and 0 <= c + dc < size):
            dr = dc = 0                                   # an unavailable move acts as none
        claims[(r + dr, c + dc)].append(i)
    new = [tuple(p) for p in agents]
    for cell, who in claims.items():
        if len(who) == 1:
            new[who[0]] = cell
    return np.array(new)


def slow_success(agents, landmarks):
    near = lambda a, lm: max(abs(a[0] - lm[0]), abs(a[1] - lm[1])) <= 2
    return any(all(near(agents[p[j]], landmarks[j]) for j in range(len(landmarks)))
               for p in itertools.permutations(range(len(agents))))


def slow_obs(agents, landmarks, i, sight):
    out = []
    for p in [agents[i]] + [agents[k] for k in range(len(agents)) if k != i] + list(landmarks):
        seen = max(abs(p[0] - agents[i][0]), abs(p[1] - agents[i][1])) <= sight
        out += [p[0] + 1, p[1] + 1] if seen else [0, 0]
    return np.array(out, np.float32)


@st.composite
def worlds(draw, max_agents=5, size=None):
    """A grid task and arbitrary cells (agents may share a cell: the world can reach that)."""
    n = draw(st.integers(2, max_agents))
    task = envs.get_task(f"cn-{n}", "grid")
    G = size or task.size
    cell = st.tuples(st.integers(0, G - 1), st.integers(0, G - 1))
    agents = np.array(draw(st.lists(cell, min_size=n, max_size=n)))
    landmarks = np.array(draw(st.lists(cell, min_size=n, max_size=n, unique=True)))
    actions = np.array(draw(st.lists(st.integers(0, 4), min_size=n, max_size=n)))
    return task, agents, landmarks, actions


# ---- the rules -----------------------------------------------------------------------------------
def test_task_table_matches_spec_notes():
    assert envs.TASK_SETS["cn"].env == "grid"
    rows = {n: (t.size, t.sight, t.episode_limit) for n, t in ((n, envs.get_task(n, "grid")) for n in grid.GRID_TASKS)}
    assert rows["cn-2"] == (6, 5, 50) and rows["cn-4"] == (10, 9, 50) and rows["cn-6"] == (15, 14, 50)
    assert (rows["cn-7"] == rows["cn-10"] == (15, 14, 70) and rows["cn-12"] == (18, 17, 70)
            and rows["cn-15"] == (20, 19, 80))
    t = envs.get_task("cn-4", "grid")
    assert ((t.obs_dim, t.state_dim, t.n_actions, t.d_own, t.d_oa, t.d_en, t.d_state_ally, t.d_state_en)
            == (16, 16, 5, 2, 2, 2, 2, 2))
    with pytest.raises(ValueError, match="unknown grid task 'cn-13'; valid: cn-2, .*cn-15"):
        envs.get_task("cn-13", "grid")


@given(worlds())
def test_step_equals_the_literal_rule(world):
    task, agents, landmarks, actions = world
    sim, _ = sim_at(task, agents[None], landmarks[None])
    obs, state, avail, reward, done, ended, won = sim.step(actions[None])
    new = slow_step(agents, actions, task.size)
    assert np.array_equal(sim.agents[0], new)
    assert won[0] == slow_success(new, landmarks) == (reward[0] == 1.0)
    assert done[0] == ended[0] == won[0]                                              # step 1 of 50
    assert np.array_equal(state[0], np.concatenate([new, landmarks]).ravel() + 1)
    for i in range(task.n_agents):
        assert np.array_equal(obs[0, i], slow_obs(new, landmarks, i, task.sight))


@pytest.mark.parametrize("agents, actions, after", [
    ([(2, 2), (2, 4)], [4, 3], [(2, 2), (2, 4)]),          # both target (2, 3): both stay
    ([(2, 2), (2, 3)], [4, 0], [(2, 2), (2, 3)]),          # into a staying agent: blocked
    ([(2, 2), (2, 3)], [4, 4], [(2, 3), (2, 4)]),          # into a cell being left: moves (a train)
    ([(2, 2), (2, 3)], [4, 3], [(2, 3), (2, 2)]),          # swap: they pass each other
    ([(0, 0), (5, 5)], [1, 4], [(0, 0), (5, 5)]),          # off the grid: unavailable, stays
])
def test_collision_cases(agents, actions, after):
    task = envs.get_task("cn-2", "grid")
    sim, _ = sim_at(task, np.array([agents]), np.array([[(0, 5), (5, 0)]]))
    sim.step(np.array([actions]))
    assert sim.agents[0].tolist() == [list(c) for c in after]


def test_entering_a_blocked_agents_cell_shares_it():
    """N >= 3: agent 0 follows agent 1, which is blocked by agent 2 -> agents 0 and 1 share a cell."""
    task = envs.get_task("cn-3", "grid")
    sim, _ = sim_at(task, np.array([[(3, 1), (3, 2), (3, 4)]]), np.array([[(0, 7), (7, 0), (7, 7)]]))
    sim.step(np.array([[4, 4, 3]]))
    assert sim.agents[0].tolist() == [[3, 2], [3, 2], [3, 4]]


@given(worlds(max_agents=4))
def test_availability_is_staying_on_the_grid(world):
    task, agents, landmarks, _ = world
    _, (_, _, avail) = sim_at(task, agents[None], landmarks[None])
    for i, (r, c) in enumerate(agents):
        expect = [1, r > 0, r < task.size - 1, c > 0, c < task.size - 1]
        assert avail[0, i].tolist() == [int(x) for x in expect]


@given(worlds(max_agents=4), st.integers(0, 9))
def test_sight_hides_far_entities(world, sight):
    task, agents, landmarks, _ = world
    narrow = grid.GridTask(task.name)
    narrow.sight = sight
    _, (obs, state, _) = sim_at(narrow, agents[None], landmarks[None])
    own, oa, en = narrow.split_obs(obs[0])
    assert np.array_equal(own, agents + 1)                                            # own cell always seen
    for i in range(task.n_agents):
        assert np.array_equal(obs[0, i], slow_obs(agents, landmarks, i, sight))
        far = np.abs(landmarks - agents[i]).max(-1) > sight
        assert (en[i][far] == 0).all() and (en[i][~far] == landmarks[~far] + 1).all()
    ally, lm = narrow.split_state(state[0])
    assert np.array_equal(ally, agents + 1) and np.array_equal(lm, landmarks + 1)      # the state sees all


@given(worlds(max_agents=5), st.randoms(use_true_random=False))
def test_permuting_agents_and_landmarks_permutes_everything(world, rnd):
    task, agents, landmarks, actions = world
    perm, lperm = list(range(task.n_agents)), list(range(task.n_agents))
    rnd.shuffle(perm)
    rnd.shuffle(lperm)
    sim_a, _ = sim_at(task, agents[None], landmarks[None])
    sim_b, _ = sim_at(task, agents[perm][None], landmarks[lperm][None])
    obs_a, _, avail_a, *end_a = sim_a.step(actions[None])
    obs_b, _, avail_b, *end_b = sim_b.step(actions[perm][None])
    assert np.array_equal(sim_a.agents[0][perm], sim_b.agents[0]) and np.array_equal(avail_a[0][perm], avail_b[0])
    assert all(np.array_equal(x, y) for x, y in zip(end_a, end_b))                   # reward, done, ended, won
    (own_a, oa_a, en_a), (own_b, oa_b, en_b) = task.split_obs(obs_a[0]), task.split_obs(obs_b[0])
    assert np.array_equal(own_a[perm], own_b) and np.array_equal(en_a[perm][:, lperm], en_b)
    for i, k in enumerate(perm):                                   # the other agents: the same set, reordered
        assert sorted(map(tuple, oa_a[k])) == sorted(map(tuple, oa_b[i]))


@given(st.sampled_from(list(grid.GRID_TASKS)), st.integers(0, 2**31 - 1))
def test_reset_layout_rules(name, seed):
    task = envs.get_task(name, "grid")
    state = task.random_layout(np.random.default_rng(seed))
    assert np.array_equal(state, task.random_layout(np.random.default_rng(seed)))     # seeded
    agents, landmarks = task.positions(state)
    assert ((state >= 1) & (state <= task.size)).all()
    assert len({tuple(a) for a in agents}) == len({tuple(lm) for lm in landmarks}) == task.n_agents
    assert (np.abs(agents[:, None] - landmarks[None]).max(-1) > grid.GRID_REACH).all()  # no landmark within reach


def test_rollout_records_success_and_timeouts():
    task = envs.get_task("cn-4", "grid")
    ep, stats = task.rollout(envs.behaviour_policy(task, "medium", 0), 64, seed=0, progress=False, n_envs=32)
    lengths, real = envs.episode_lengths(ep), envs.real_steps(ep)
    returns = (ep["reward"][..., 0] * real).sum(1)
    assert set(np.unique(ep["reward"])) <= {0.0, 1.0} and np.array_equal(returns, stats["wins"])
    assert (ep["terminated"][..., 0].sum(1) == 1).all()                               # the last step, timeouts included
    assert (ep["terminated"][np.arange(64), lengths - 1, 0] == 1).all()
    timeout = ~stats["wins"]
    assert timeout.any() and (lengths[timeout] == 50).all() and (lengths[~timeout] < 50).all()
    again, _ = task.rollout(envs.behaviour_policy(task, "medium", 0), 64, seed=0, progress=False, n_envs=32)
    assert all(np.array_equal(ep[k], again[k]) for k in envs.DATA_KEYS)


# ---- the real file -------------------------------------------------------------------------------
@needs_shared(ODIS_CN2, "the real ODIS cooperative-navigation cn-2 expert dataset")
def test_replay_of_the_odis_cn2_expert_file_is_exact():
    """Start the world in each stored episode's first state, replay the stored actions, and get the
    file's observations, states, available actions, rewards and terminations at every step."""
    task = envs.get_task("cn-2", "grid")
    d = envs.load_dataset(ODIS_CN2, task)
    E, T1 = d["filled"].shape[:2]
    lengths = envs.episode_lengths(d)
    agents, landmarks = task.positions(d["state"][:, 0])
    assert (np.abs(agents[:, :, None] - landmarks[:, None]).max(-1) > grid.GRID_REACH).all()   # the reset rule
    sim = task._simulator(E)
    obs, state, avail = sim.reset_to(d["state"][:, 0])
    checked = 0
    for t in range(T1):
        live = t <= lengths                                                           # slots 0..len hold a view
        for name, got in (("obs", obs), ("state", state), ("avail_actions", avail)):
            assert np.array_equal(got[live], d[name][live, t]), (name, t)
        if t == T1 - 1:
            break
        acting = t < lengths
        obs, state, avail, reward, _, ended, won = sim.step(np.where(acting[:, None], d["actions"][:, t, :, 0], 0))
        assert np.array_equal(reward[acting], d["reward"][acting, t, 0]), t
        assert np.array_equal(ended[acting], d["terminated"][acting, t, 0] == 1), t
        checked += acting.sum()
    assert checked == lengths.sum() == 3984 and E == 2000
    wins = envs.dataset_wins(ODIS_CN2, task, d)
    assert wins.all() and envs.dataset_properties(d, wins)["win_rate"] == 1.0


# ---- behaviour policies ----------------------------------------------------------------------------
@pytest.mark.parametrize("name, expert, medium", [("cn-2", 1.00, 0.62), ("cn-4", 0.72, 0.43)])
def test_behaviour_policies_near_the_papers_rates(name, expert, medium):
    task = envs.get_task(name, "grid")
    rates = {q: task.rollout(envs.behaviour_policy(task, q, 7), 300, seed=7, progress=False, n_envs=300)[1]
             for q in ("expert", "medium")}
    assert abs(rates["expert"]["win_rate"] - expert) < 0.08 and abs(rates["medium"]["win_rate"] - medium) < 0.08
    assert rates["medium"]["length"] > rates["expert"]["length"]
    replay = envs.behaviour_policy(task, "medium-replay", 7)                   # falls from random to the medium
    assert replay.eps(np.array([0, envs.REPLAY_EPISODES])).tolist() == [1.0, 0.0] and replay.expert.greedy > 0


def test_expert_never_blocks_itself():
    task = envs.get_task("cn-5", "grid")
    ep, stats = task.rollout(envs.behaviour_policy(task, "expert", 1), 64, seed=1, progress=False)
    assert stats["win_rate"] >= 0.95
    agents, _ = task.positions(ep["state"])                                           # [E, T+1, N, 2]
    moved = ep["actions"][:, :-1, :, 0] > 0
    stayed = (agents[:, 1:] == agents[:, :-1]).all(-1)
    real = envs.real_steps(ep)[:, :-1, None]
    assert not (moved & stayed & real).any()                                          # every chosen move happens
    cells = agents[..., 0] * task.size + agents[..., 1]
    assert all(len(set(c)) == task.n_agents for c in cells[envs.real_steps(ep)])      # never two on a cell


def test_medium_miscoordinates_and_hesitates():
    task = envs.get_task("cn-2", "grid")
    ep, stats = task.rollout(envs.behaviour_policy(task, "medium", 0), 128, seed=0, progress=False)
    failed = ~stats["wins"]
    agents, landmarks = task.positions(ep["state"][failed, 50])                       # the final states
    near = np.abs(agents[:, :, None] - landmarks[:, None]).max(-1) <= grid.GRID_REACH  # [F, agent, landmark]
    assert failed.sum() > 20 and (near.all(1).sum(1) == 1).all()     # both agents wait at one landmark
    first = [grid.GridAssignment(task, hesitate=h, seed=0) for h in (0.0, 0.2, 1.0)]
    obs, state, avail = task._simulator(1000).reset(0, np.arange(1000))
    waits = []
    for policy in first:
        policy.reset(1000)
        waits.append((policy.act(obs, state, avail, 0, np.ones(1000, bool)) == 0).mean())
    assert waits[0] == 0.0 and 0.15 < waits[1] < 0.25 and waits[2] == 1.0             # everybody walks at t = 0


# ---- PettingZoo face, bad files, the trainer on the real file --------------------------------------
def test_grid_passes_pettingzoo_parallel_api_test():
    from pettingzoo.test import parallel_api_test
    parallel_api_test(envs.get_task("cn-3", "grid").make_env(), num_cycles=60)


@pytest.mark.parametrize("quality", ["expert", "stay"])
def test_parallel_env_follows_the_simulator(quality):
    """Success terminates every agent, the limit truncates them; each step equals the simulator's."""
    task = envs.get_task("cn-2", "grid")
    env, policy = task.make_env(), envs.behaviour_policy(task, "expert", 0)
    obs, infos = env.reset(seed=3)
    sim, (_, _, avail) = sim_at(task, *task.positions(env.state()[None]))
    policy.reset(1)
    for t in range(50):
        assert np.array_equal(np.stack([infos[a]["action_mask"] for a in env.agents]), avail[0])
        act = policy.act(None, env.state()[None], avail, t, None) if quality == "expert" else np.zeros((1, 2), int)
        obs, rew, term, trunc, infos = env.step({a: int(act[0, i]) for i, a in enumerate(env.agents)})
        o, s, avail, reward, done, _, won = sim.step(act)
        assert np.array_equal(np.stack(list(obs.values())), o[0]) and np.array_equal(env.state(), s[0])
        assert (rew["agent_0"] == reward[0] and set(term.values()) == {won[0]}
                and set(trunc.values()) == {done[0] and not won[0]})
        if done[0]:
            break
    assert env.agents == [] and (t < 10 if quality == "expert" else t == 49 and not won[0])


def test_wrong_world_or_size_is_named(tmp_path):
    grid2 = envs.get_task("cn-2", "grid")
    path = envs.ensure_dataset(tmp_path, grid2, "expert", n_episodes=4, progress=False)
    with pytest.raises(ValueError, match=r"task cn-4 \(grid\) needs .*the file fits cn-2 \(grid\)$"):
        envs.load_dataset(path, envs.get_task("cn-4", "grid"))
    with pytest.raises(ValueError, match=r"task cn-2 \(mpe\) needs .*fits cn-2 \(grid\)"):
        envs.load_dataset(path, envs.get_task("cn-2", "mpe"))
    with h5py.File(path, "a") as f:
        f.attrs["env"] = "mpe"
    with pytest.raises(ValueError, match=r"generated for task cn-2 \(mpe\), not cn-2 \(grid\)"):
        envs.load_dataset(path, grid2)
    long = {k: np.concatenate([v] * 30, 1) for k, v in envs.load_dataset(path).items()}
    long["filled"][:] = 1
    envs.save_dataset(tmp_path / "long.h5", long)
    with pytest.raises(ValueError, match="lasts .* steps, but task cn-2 \\(grid\\) ends after 50"):
        envs.load_dataset(tmp_path / "long.h5", grid2)


@needs_shared(ODIS_CN2, "the real ODIS cooperative-navigation cn-2 expert dataset")
def test_trainer_runs_on_the_real_file(tmp_path, capfd):
    """The ODIS cn-2 expert folder linked in as <data-dir>/grid/cn-2/expert: train.py trains on it,
    generates the missing cn-4 file (saying so) and evaluates in the grid world."""
    import train

    link = tmp_path / "data" / "grid" / "cn-2" / "expert"
    link.parent.mkdir(parents=True)
    link.symlink_to(ODIS_CN2.parent, target_is_directory=True)
    train.main(["--task-set", "cn", "--quality", "expert", "--data-dir", str(tmp_path / "data"), "--steps", "2",
                "--episodes", "16", "--eval-episodes", "4", "--batch-size", "4", "--eval-interval", "0",
                "--threads", "1", "--out", str(tmp_path / "runs")])
    err = capfd.readouterr().err
    assert "grid/cn-4/expert/part_0.h5: not there yet, generating it" in err and "cn-2/expert/part_0.h5: not" not in err
    (run,) = (tmp_path / "runs").iterdir()
    rows = {r["task"]: r for r in json.loads((run / "results.json").read_text())["rows"]}
    assert rows["cn-2"]["behaviour_win_rate"] == 1.0                                  # the real file's success rate
    assert all(0.0 <= rows[t]["win_rate_mean"] <= 1.0 for t in ("cn-2", "cn-3", "cn-4", "cn-5"))
    assert envs.load_dataset(tmp_path / "data" / "grid" / "cn-4" / "expert" / "part_0.h5")["obs"].shape[0] == 16
