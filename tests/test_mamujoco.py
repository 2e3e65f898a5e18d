"""Tests of the MaMuJoCo HalfCheetah adapter of envs.py (the paper's appendix "MaMuJoCo"): the
partitions and observation sizes of the paper's task table, the token decomposition checked against
the real simulator's joint values for every partition, actions reaching the named joints, the
recording of single-agent trajectories through each partition and the continuous dataset files."""
import json
import sys
from pathlib import Path

import mujoco
import numpy as np
import pytest
from gymnasium_robotics import mamujoco_v1

import envs
from worlds import datasets, mamujoco

HC = envs.TASK_SETS["halfcheetah"]
# the paper's table "Descriptions of 'HalfCheetah'": observation sizes per agent
PAPER_OBS = {"hc-3-3": (8, 8), "hc-2-2-2": (6, 10, 8), "hc-1-1-1-1-1-1": (4, 6, 6, 4, 6, 6), "hc-6": (12,),
             "hc-2-4": (6, 10), "hc-1-2-3": (4, 8, 8), "hc-1-1-4": (4, 6, 10), "hc-1-1-2-2": (4, 6, 10, 8),
             "hc-1-1-1-3": (4, 6, 6, 8)}


def task(name):
    return envs.get_task(name, "mamujoco")


def joint_values(env, name):
    """(qpos, qvel) of the MuJoCo joint `name`, read from the simulator's data by its name."""
    inner = env.single_agent_env.unwrapped
    jid = mujoco.mj_name2id(inner.model, mujoco.mjtObj.mjOBJ_JOINT, name)
    return np.array([inner.data.qpos[inner.model.jnt_qposadr[jid]], inner.data.qvel[inner.model.jnt_dofadr[jid]]])


def random_steps(env, n, seed):
    """Reset with `seed`, then n steps of seeded random actions; yields (observations, action dict)."""
    rng = np.random.default_rng(seed)
    obs, _ = env.reset(seed=seed)
    for _ in range(n):
        act = {a: rng.uniform(-1, 1, env.action_space(a).shape).astype(np.float32) for a in env.possible_agents}
        yield obs, act
        obs, *_ = env.step(act)
    yield obs, None


def test_task_set_and_graph_match_the_paper_and_gymnasium_robotics():
    """Sources (3,3), (2,2,2), (1x6); unseen (6), (2,4), (1,2,3), (1,1,4), (1,1,2,2), (1,1,1,3). The
    hard-coded graph, joint order and actuator order are gymnasium_robotics' HalfCheetah."""
    assert (HC.train == ("hc-3-3", "hc-2-2-2", "hc-1-1-1-1-1-1") and set(HC.eval) == set(PAPER_OBS)
            and HC.env == "mamujoco")
    parts, edges, globals_ = mamujoco_v1.get_parts_and_edges("HalfCheetah", None)
    assert tuple(n.label for n in parts[0]) == mamujoco.HC_CHAIN and [n.act_ids for n in parts[0]] == list(range(6))
    assert {frozenset(n.label for n in e.nodes) for e in edges} == {frozenset(e) for e in mamujoco.HC_EDGES}
    assert mamujoco.HC_JOINTS == tuple(sorted(mamujoco.HC_CHAIN))          # the paper's order is MaMuJoCo's label order
    assert [g.label for g in globals_] == [r for r, _, _ in mamujoco.HC_ROOT]
    assert envs.env_qualities("mamujoco") == ("medium",)
    chain = lambda sizes: mamujoco.MamujocoTask("chain", [mamujoco.HC_CHAIN[e - n:e]
                                                          for n, e in zip(sizes, np.cumsum(sizes))])
    assert chain([2, 4]).obs_sizes == (8, 12) and chain([1, 2, 3]).obs_sizes == (6, 6, 8)   # not the paper's table


@pytest.mark.parametrize("name", HC.eval)
def test_observation_sizes_are_the_papers_table(name):
    """With (qpos, qvel) at depth 0 and 1 and no global categories, every partition's per-agent
    observation sizes are exactly the paper's table (the real env's spaces too); the action sizes are
    the joint counts of the name."""
    t = task(name)
    env = t.make_env()
    assert t.obs_sizes == PAPER_OBS[name]
    assert tuple(env.observation_space(a).shape[0] for a in env.possible_agents) == PAPER_OBS[name]
    sizes = tuple(int(x) for x in name.split("-")[1:])
    assert tuple(env.action_space(a).shape[0] for a in env.possible_agents) == sizes == tuple(map(len, t.groups))
    assert t.own_mask.sum(1).tolist() == list(sizes) and t.n_actions == max(sizes) and t.obs_dim == max(PAPER_OBS[name])
    env.close()


@pytest.mark.parametrize("name", HC.eval)
def test_tokens_are_the_named_joints_of_the_raw_observation(name):
    """Token decomposition against the simulator: over a random episode, own token k of agent i is
    (qpos, qvel) of its k-th joint and other token k that of its k-th neighbour, read from MuJoCo's data
    by joint name; padded slots are zero; the neighbours are the joints one edge away; the observation
    cut from the single-agent state (`local_obs`, used for recording) is the env's, padded."""
    t = task(name)
    env = t.make_env()
    for obs, _ in random_steps(env, 6, seed=3):
        raw = t.pad_obs(obs, env.possible_agents)
        np.testing.assert_array_equal(t.local_obs(env.state()).astype(np.float32), raw)
        own, other = t.split_obs(raw)
        assert (own.shape == (t.n_agents, *t.own_mask.shape[1:], 2)
                and other.shape == (t.n_agents, *t.other_mask.shape[1:], 2))
        for i, (g, nb) in enumerate(zip(t.groups, t.neighbours)):
            for tokens, joints, mask in ((own[i], g, t.own_mask[i]), (other[i], nb, t.other_mask[i])):
                assert mask.sum() == len(joints) and mask[:len(joints)].all()
                for k, j in enumerate(joints):
                    np.testing.assert_allclose(tokens[k], joint_values(env, j), rtol=1e-6, atol=1e-6)
                assert not tokens[len(joints):].any()
            edge = {a for e in mamujoco.HC_EDGES if set(e) & set(g) for a in e} - set(g)
            assert set(nb) == edge
    env.close()


@pytest.mark.parametrize("name", HC.eval)
def test_actions_reach_the_named_joints(name):
    """Agent i's action k drives the actuator of its k-th joint (the joint of own token k); local_actions
    is the inverse map from the robot's action."""
    t = task(name)
    env = t.make_env()
    inner = env.single_agent_env.unwrapped
    for i, g in enumerate(t.groups):
        for k, j in enumerate(g):
            act = {a: np.zeros(len(h), np.float32) for a, h in zip(env.possible_agents, t.groups)}
            act[env.possible_agents[i]][k] = 0.5
            glob = env.map_local_actions_to_global_action(act)
            (hot,) = np.flatnonzero(glob)
            assert mujoco.mj_id2name(inner.model, mujoco.mjtObj.mjOBJ_ACTUATOR, hot) == j
            local = t.local_actions(glob)
            assert local[i, k] == 0.5 and np.count_nonzero(local) == 1
    env.close()


def test_state_entities_and_ally_features():
    """split_state: the six joints' (qpos, qvel) (by name), root x (0, velocity), root z and angle;
    agent features = mean qpos, mean qvel of its joints, its share of the six joints; torch = numpy."""
    torch = pytest.importorskip("torch")
    t = task("hc-1-2-3")
    env = t.make_env()
    for _ in random_steps(env, 4, seed=1):
        pass
    state = env.state()
    ally, ent = t.split_state(state)
    inner = env.single_agent_env.unwrapped
    for k, j in enumerate(mamujoco.HC_JOINTS):
        np.testing.assert_allclose(ent[k], joint_values(env, j), rtol=1e-6)
    np.testing.assert_allclose(ent[6:], [[0.0, inner.data.qvel[0]], [inner.data.qpos[1], inner.data.qvel[1]],
                                         [inner.data.qpos[2], inner.data.qvel[2]]], rtol=1e-6)
    for i, g in enumerate(t.groups):
        vals = np.array([joint_values(env, j) for j in g])
        np.testing.assert_allclose(ally[i], [*vals.mean(0), len(g) / 6], rtol=1e-6)
    for a, b in zip(t.split_state(state) + t.split_obs(t.local_obs(state)),
                    t.split_state(torch.from_numpy(state)) + t.split_obs(torch.from_numpy(t.local_obs(state)))):
        np.testing.assert_allclose(a, b.numpy(), rtol=1e-6)
    env.close()


def single_agent_episodes(n_episodes, steps, seed, reset_seeds=None):
    """Random-action episodes of the single-agent HalfCheetah-v5 (what every partition's data is cut
    from), truncated after `steps`: states [E, T1, 17], actions [E, T1, 6], rewards [E, T1], lengths [E].
    Episode e starts from reset seed reset_seeds[e] (default seed + e)."""
    import gymnasium as gym
    env, rng = gym.make("HalfCheetah-v5"), np.random.default_rng(seed)
    S, A, R = (np.zeros((n_episodes, steps + 1, 17)), np.zeros((n_episodes, steps + 1, 6)),
               np.zeros((n_episodes, steps + 1)))
    for e in range(n_episodes):
        S[e, 0], _ = env.reset(seed=seed + e if reset_seeds is None else reset_seeds[e])
        for t_ in range(steps):
            A[e, t_] = rng.uniform(-1, 1, 6)
            S[e, t_ + 1], R[e, t_], *_ = env.step(A[e, t_])
    return S, A, R, np.full(n_episodes, steps)


def test_recorded_partitions_see_the_same_robot(tmp_path):
    """One single-agent trajectory recorded through every partition equals what that partition's
    MaMuJoCo env observes and rewards under the same actions from the same seed; the dataset file
    (same writer / loader as the discrete ones, float actions) reads back identically."""
    S, A, R, lens = single_agent_episodes(1, 8, seed=5)
    for name in HC.eval:
        t = task(name)
        ep = t.record(S, A, R, lens)
        env = t.make_env()
        obs, _ = env.reset(seed=5)
        for step in range(9):
            np.testing.assert_allclose(ep["obs"][0, step], t.pad_obs(obs, env.possible_agents), rtol=1e-5, atol=1e-6)
            if step < 8:
                act = {a: ep["actions"][0, step, i, :len(g)]
                       for i, (a, g) in enumerate(zip(env.possible_agents, t.groups))}
                np.testing.assert_allclose(env.map_local_actions_to_global_action(act), A[0, step], rtol=1e-6)
                obs, rew, *_ = env.step(act)
                assert abs(rew[env.possible_agents[0]] - ep["reward"][0, step, 0]) < 1e-4
        env.close()
        assert ep["filled"][0, :, 0].tolist() == [1] * 9 and not ep["terminated"].any()
        path = tmp_path / f"{name}.h5"
        envs.save_dataset(path, ep, {"task": name, "env": "mamujoco", "partition": mamujoco.partition_tag(t)},
                          keys=t.data_keys)
        back = envs.load_dataset(path, t)
        assert set(back) == set(envs.CONTINUOUS_KEYS) and back["actions"].dtype == np.float32
        for k in envs.CONTINUOUS_KEYS:
            np.testing.assert_array_equal(back[k], ep[k])
        assert envs.episode_lengths(back).tolist() == [8]


def _episodes(name):
    S, A, R, lens = single_agent_episodes(2, 3, seed=0)
    return task(name).record(S, A, R, lens)


@pytest.mark.parametrize("case", ["unknown joint", "joint twice", "joint missing", "empty agent", "bad name",
                                  "unknown task"])
def test_bad_partitions_name_the_problem(case):
    fn, match = {
        "unknown joint": (lambda: mamujoco.hc_partition([("bfoot", "bknee"),
                                                         ("bshin", "bthigh", "ffoot", "fshin", "fthigh")]),
                          r"unknown HalfCheetah joint 'bknee'; valid: bfoot, bshin, bthigh, ffoot, fshin, fthigh"),
        "joint twice": (lambda: mamujoco.hc_partition([("bfoot", "bshin"),
                                                       ("bshin", "bthigh", "ffoot", "fshin", "fthigh")]),
                        r"joint 'bshin' is in the partition twice \(agents 0 and 1\)"),
        "joint missing": (lambda: mamujoco.hc_partition([("bfoot", "bshin"), ("bthigh", "ffoot")]),
                          r"joints fshin, fthigh belong to no agent"),
        "empty agent": (lambda: mamujoco.hc_partition([(), mamujoco.HC_JOINTS]),
                        r"agent 0 of the partition has no joint"),
        "bad name": (lambda: mamujoco.hc_groups("hc-3-4"), r"'hc-3-4' is not a HalfCheetah partition name"),
        "unknown task": (lambda: envs.get_task("hc-4-2", "mamujoco"),
                         r"unknown mamujoco task 'hc-4-2'; valid: .*hc-1-1-1-3"),
    }[case]
    with pytest.raises(ValueError, match=match):
        fn()


def test_custom_partition_sorts_each_agents_joints():
    """A partition given by names, in any order within an agent: the joints come back in the order
    MaMuJoCo's observation lists them, so own token k still carries action k."""
    t = mamujoco.MamujocoTask("custom", [("fthigh", "bfoot"), ("ffoot", "bshin", "bthigh", "fshin")])
    assert t.groups == (("bfoot", "fthigh"), ("bshin", "bthigh", "ffoot", "fshin"))
    env = t.make_env()
    obs, _ = env.reset(seed=0)
    assert tuple(len(obs[a]) for a in env.possible_agents) == t.obs_sizes
    own, _ = t.split_obs(t.pad_obs(obs, env.possible_agents))
    np.testing.assert_allclose(own[0, 1], joint_values(env, "fthigh"), rtol=1e-6)
    env.close()


@pytest.mark.parametrize("case", ["other partition's shapes", "other partition stored", "action on an unowned slot",
                                  "integer actions", "discrete loader key"])
def test_bad_datasets_name_the_problem(tmp_path, case):
    """A file whose action dims do not match the partition is refused with the reason."""
    t = task("hc-3-3")
    ep = _episodes("hc-3-3")
    path, attrs = tmp_path / "x.h5", {"task": "hc-3-3", "env": "mamujoco", "partition": mamujoco.partition_tag(t)}
    loader_task, match = t, None
    if case == "other partition's shapes":
        ep, attrs = _episodes("hc-2-4"), {}
        match = (r"actions has shape \(2, 4, 2, 4\) but task hc-3-3 \(mamujoco\) needs \(2, 4, 2, 3\)"
                 r".*fits hc-2-4 \(mamujoco\)")
    elif case == "other partition stored":
        attrs["partition"] = "bfoot,bshin|bthigh,ffoot,fshin,fthigh"
        match = r"the file's partition is bfoot,bshin\|bthigh,ffoot,fshin,fthigh, not task hc-3-3's"
    elif case == "action on an unowned slot":
        t2 = task("hc-1-2-3")
        ep, attrs, loader_task = _episodes("hc-1-2-3"), {}, t2
        ep["actions"][0, 0, 0, 2] = 0.3
        match = r"agent 0 of task hc-1-2-3 owns 1 joints \(bfoot\), but the file has actions in its action dim 2"
    elif case == "integer actions":
        ep["actions"] = ep["actions"].astype(np.int64)
        match = r"actions are int64, but task hc-3-3 has continuous actions"
    envs.save_dataset(path, ep, attrs, keys=envs.CONTINUOUS_KEYS)
    if case == "discrete loader key":
        with pytest.raises(KeyError, match=r"dataset has no key 'actions_onehot'"):
            envs.load_dataset(path, envs.get_task("3m", "smax"))
        assert set(envs.load_dataset(path)) == set(envs.CONTINUOUS_KEYS)
        return
    with pytest.raises(ValueError, match=match):
        envs.load_dataset(path, loader_task)
    assert [p.name for p in tmp_path.iterdir()] == ["x.h5"]                # no partial file left behind


# The command line end to end on the smallest HalfCheetah world that still has what the full set has:
# sources with different agent counts (2 and 6), an unseen partition with more joints per agent than
# any source (1 agent, 6 joints), and episodes shortened from the simulator's 1000 steps.
SMALL = envs.TaskSet("halfcheetah", ("hc-3-3", "hc-1-1-1-1-1-1"), ("hc-3-3", "hc-1-1-1-1-1-1", "hc-6"), "mamujoco")
EPISODE = 20                                         # steps of the recorded and of the evaluation episodes
SMALL_NETS = [w for kv in ("embed_dim=16", "ffn_mult=2", "mixer_dim=8", "mixer_heads=2") for w in ("--cfg", kv)]


@pytest.fixture(scope="module")
def small_data(tmp_path_factory):
    """--data-dir with SMALL's source datasets: 3 random-action episodes of EPISODE steps recorded through
    each partition; returns (data dir, the single-agent rewards [3, EPISODE + 1], the datasets)."""
    data_dir = tmp_path_factory.mktemp("data")
    S, A, R, lens = single_agent_episodes(3, EPISODE, seed=0)
    datas = []
    for name in SMALL.train:
        t = task(name)
        datas.append(t.record(S, A, R, lens))
        envs.save_dataset(envs.dataset_path(data_dir, name, "medium", "mamujoco"), datas[-1],
                          {"task": name, "env": "mamujoco", "quality": "medium",
                           "partition": mamujoco.partition_tag(t)},
                          keys=t.data_keys)
    return data_dir, R, datas


@pytest.fixture
def small_halfcheetah(monkeypatch):
    """train.main in this process sees SMALL as --task-set halfcheetah and episodes of EPISODE steps."""
    monkeypatch.setitem(envs.TASK_SETS, "halfcheetah", SMALL)
    monkeypatch.setattr(mamujoco.MamujocoTask, "episode_limit", EPISODE)


def test_train_cli_end_to_end(tmp_path, small_data, small_halfcheetah, capsys):
    """train.main (the command line) on SMALL: two TD3+BC updates per source task on the recorded
    datasets, evaluation of the actor on every partition of the set in the real MaMuJoCo env, the
    returns table with the datasets' returns beside, a checkpoint that --eval-only reads and
    evaluates to the run's own final numbers, and an exact --resume."""
    import torch

    import train
    data_dir, R, _ = small_data
    common = ["--task-set", "halfcheetah", "--batch-size", "2", "--eval-episodes", "1", "--data-dir", str(data_dir),
              *SMALL_NETS]
    train.main([*common, "--steps", "2", "--out", str(tmp_path / "runs")])
    (run,) = (tmp_path / "runs").iterdir()
    rows = {row["task"]: row for row in json.loads((run / "results.json").read_text())["rows"]}
    assert set(SMALL.eval) <= set(rows) and all(np.isfinite(rows[n]["return_mean"]) for n in SMALL.eval)
    final = json.loads((run / "seed0" / "summary.json").read_text())["results"]
    assert all(final[n]["length"] == EPISODE for n in SMALL.eval)                  # no termination: whole episodes
    ret = float(R.sum(1).mean())
    assert all(abs(rows[n]["behaviour_return"] - ret) < 1e-3 for n in SMALL.train)  # the datasets' return beside
    md = (run / "results.md").read_text()
    assert "| task | return | behaviour policy |" in md and "| hc-6 |" in md
    ckpt = torch.load(run / "seed0" / "ckpt.pt", weights_only=False)
    assert (ckpt["update"] == 2 * len(SMALL.train) and set(ckpt["nets"])
            and ckpt["config"]["action_space"] == "continuous")
    assert (run / "seed0" / "learning_curve.png").is_file() and not (run / "seed0" / "attention.png").exists()
    capsys.readouterr()
    train.main(["--eval-only", str(run / "seed0" / "ckpt.pt"), "--eval-episodes", "1"])
    out = capsys.readouterr().out
    assert all(f"| {n} | {final[n]['return']:.1f} |" in out for n in SMALL.eval)  # the same deterministic evaluation
    # --resume is exact: 1 step, then resumed to 2, gives the uninterrupted run's networks and optimisers
    train.main([*common, "--steps", "1", "--out", str(tmp_path / "half")])
    (half,) = (tmp_path / "half").iterdir()
    mid = torch.load(half / "seed0" / "ckpt.pt", weights_only=False)
    train.main([*common, "--steps", "2", "--resume", str(half / "seed0" / "ckpt.pt")])
    resumed = torch.load(half / "seed0" / "ckpt.pt", weights_only=False)
    assert resumed["update"] == ckpt["update"] and set(resumed["nets"]) == set(ckpt["nets"])
    assert all(torch.equal(resumed["nets"][k], ckpt["nets"][k]) for k in ckpt["nets"])
    assert not all(torch.equal(mid["nets"][k], ckpt["nets"][k]) for k in ckpt["nets"])   # the second step trained
    assert all(torch.equal(a, b) for k in ("actor", "critic")
               for a, b in zip(resumed["optimizer"][k]["state"][0].values(), ckpt["optimizer"][k]["state"][0].values()))


def test_train_cli_names_a_missing_dataset(tmp_path):
    import subprocess
    r = subprocess.run([sys.executable, "train.py", "--task-set", "halfcheetah", "--data-dir", str(tmp_path)],
                       cwd=Path(__file__).resolve().parents[1], capture_output=True, text=True, timeout=300)
    assert r.returncode == 2 and "error: " in r.stderr and "tools.hc_behaviour train" in r.stderr, r.stderr[-2000:]


class Replay:
    """An envs.Policy that plays given robot actions [E, T1, 6] through a task's partition."""
    def __init__(self, task, actions):
        self.task, self.actions = task, actions

    def reset(self, n_envs):
        pass

    def act(self, obs, state, avail, t, active):
        return self.task.local_actions(self.actions[:, t]).astype(np.float32)


@pytest.mark.parametrize("name", ["hc-1-2-3", "hc-6"])
def test_multi_agent_rollout_equals_the_recorded_single_agent_episodes(name):
    """Task.rollout in the MaMuJoCo env (lock-step envs, float actions one per own joint) playing the
    actions of single-agent episodes gives exactly those episodes recorded through the partition
    (`record`): the two paths to a dataset agree."""
    t = mamujoco.MamujocoTask(name)
    t.episode_limit = 8                                      # short episodes: the rollout stops there
    seed = 4
    S, A, R, lens = single_agent_episodes(2, 8, seed=1, reset_seeds=[(seed * 1_000_003 + i) % 2**31 for i in range(2)])
    episodes, stats = t.rollout(Replay(t, A), 2, seed, progress=False, n_envs=2)
    want = t.record(S, A, R, lens)
    assert set(episodes) == set(envs.CONTINUOUS_KEYS)
    for k in envs.CONTINUOUS_KEYS:
        np.testing.assert_allclose(episodes[k], want[k], rtol=1e-6, atol=1e-6, err_msg=k)
    np.testing.assert_allclose(stats["returns"], R.sum(1), rtol=1e-5)


def test_rollout_refuses_an_action_on_a_padded_slot():
    t = mamujoco.MamujocoTask("hc-1-2-3")
    t.episode_limit = 3
    bad = np.zeros((1, 4, 6))

    class Padded(Replay):
        def act(self, obs, state, avail, t_, active):
            a = super().act(obs, state, avail, t_, active)
            a[:, 0, 2] = 0.5                                 # agent 0 owns one joint
            return a
    with pytest.raises(RuntimeError, match="outside \\[-1, 1\\] or on a padded slot"):
        t.rollout(Padded(t, bad), 1, 0, progress=False, n_envs=1)


@pytest.mark.parametrize("name,obs_norm", [("hc-1-2-3", False), ("hc-2-2-2", False), ("hc-1-2-3", True)])
def test_actor_policy_online_equals_the_offline_unroll(name, obs_norm):
    """learners.ActorPolicy acting in the MaMuJoCo env (tokens from raw observations, histories carried)
    and stairs_td3bc.joint_unroll over the recorded episodes through datasets.EpisodeStore (the training
    batches) give the same actions at every step: the online and offline paths agree, also with
    --obs-norm's statistics (the policy normalises raw observations, the store its dataset); the batch
    is a valid JointBatch that the TD3+BC losses take."""
    import torch

    from models import stairs_td3bc
    from training import learners
    t = mamujoco.MamujocoTask(name)
    t.episode_limit = 6
    torch.manual_seed(0)
    cfg = stairs_td3bc.make_td3bc_config(d_state_ally=t.d_state_ally, d_state_en=t.d_state_en, embed_dim=16, ffn_mult=2,
                                   mixer_dim=8, mixer_heads=2, T_H=2)
    nets = stairs_td3bc.build_td3bc(cfg)
    norm = datasets.obs_stats(t, [_episodes("hc-6")]) if obs_norm else None
    episodes, _ = t.rollout(learners.ActorPolicy(nets["actor"], t, torch.device("cpu"), norm), 3, seed=2,
                            progress=False, n_envs=2)
    store = datasets.EpisodeStore(t, episodes, torch.device("cpu"), norm)
    b = store.batch(np.arange(3))
    stairs_td3bc.check_joint_batch(b, cfg)
    pi, _ = stairs_td3bc.joint_unroll(nets["actor"], b, b.filled.sum(1))
    real = b.filled[..., None, None] & b.own_mask[:, None]
    torch.testing.assert_close(pi[real], b.actions[real], rtol=1e-5, atol=1e-6)
    assert (b.actions[~real] == 0).all() and b.observed[:, -1].all() and not b.filled[:, -1].any()
    for loss in (stairs_td3bc.critic_loss, stairs_td3bc.actor_loss):
        assert torch.isfinite(loss(nets, b, torch.Generator().manual_seed(0))[0])


def test_obs_norm_scales_every_joint_token_and_the_state_by_the_pooled_statistics():
    """--obs-norm (TD3+BC's normalisation): obs_stats equals an explicit loop over the state's joints
    (the same numbers from every partition of the same robot episodes); EpisodeStore's tokens are the
    raw tokens scaled by them on real slots and zero on padded ones, its state scaled per feature."""
    import torch
    S, A, R, lens = single_agent_episodes(2, 6, seed=3)
    # state: qpos[1:] (8), qvel (9)
    qpos = [S[e, :7, mamujoco.HC_QPOS[j]] for e in range(2) for j in mamujoco.HC_JOINTS]
    qvel = [S[e, :7, mamujoco.HC_QPOS[j] + 9] for e in range(2) for j in mamujoco.HC_JOINTS]
    want = np.array([[np.mean(qpos), np.mean(qvel)], [np.std(qpos) + 1e-3, np.std(qvel) + 1e-3]])
    stats = {}
    for name in ("hc-1-2-3", "hc-6", "hc-1-1-1-1-1-1"):
        t = task(name)
        data = t.record(S, A, R, lens)
        stats[name] = norm = datasets.obs_stats(t, [data])
        np.testing.assert_allclose(norm["token"].numpy(), want, rtol=1e-5)
        np.testing.assert_allclose(norm["state"].numpy(),
                                   [S[:, :7].reshape(-1, 17).mean(0), S[:, :7].reshape(-1, 17).std(0) + 1e-3],
                                   rtol=1e-4, atol=1e-6)
        raw = datasets.EpisodeStore(t, data, torch.device("cpu")).batch(np.arange(2))
        scaled = datasets.EpisodeStore(t, data, torch.device("cpu"), norm).batch(np.arange(2))
        mean, std = norm["token"]
        for a, b, mask in ((raw.own, scaled.own, raw.own_mask), (raw.other, scaled.other, raw.other_mask)):
            real = mask[:, None, :, :, None].expand_as(a) & raw.observed[:, :, None, None, None].expand_as(a)
            torch.testing.assert_close(b[real], ((a - mean) / std)[real])
            assert (b[~mask[:, None, :, :, None].expand_as(a)] == 0).all()
        _, ent = t.split_state(datasets.normalise_state(torch.as_tensor(S[:, :7].reshape(-1, 17), dtype=torch.float32),
                                                        norm))
        assert ent[:, :6].reshape(-1, 2).mean(0).abs().max() < 1e-4                   # normalised joints: zero mean
    assert all(torch.equal(stats["hc-6"]["token"], s_["token"]) for s_ in stats.values())


def test_obs_norm_is_for_continuous_task_sets_only():
    import subprocess
    r = subprocess.run([sys.executable, "train.py", "--task-set", "marine_easy", "--obs-norm", "--steps", "1"],
                       cwd=Path(__file__).resolve().parents[1], capture_output=True, text=True, timeout=300)
    assert r.returncode == 2 and "--obs-norm" in r.stderr and "halfcheetah" in r.stderr, r.stderr[-2000:]


def test_obs_norm_checkpoint_carries_the_statistics_that_eval_only_uses(tmp_path, small_data, small_halfcheetah,
                                                                         capsys):
    """train.main --obs-norm on SMALL: the checkpoint holds obs_stats of the source datasets, and
    --eval-only (which reads no dataset) reproduces the run's own final evaluation with them."""
    import torch

    import train
    data_dir, _, datas = small_data
    train.main(["--task-set", "halfcheetah", "--obs-norm", "--steps", "1", "--batch-size", "2", "--eval-episodes", "1",
                "--data-dir", str(data_dir), "--out", str(tmp_path / "runs"), *SMALL_NETS])
    (run,) = (tmp_path / "runs").iterdir()
    ckpt = torch.load(run / "seed0" / "ckpt.pt", weights_only=False)
    want = datasets.obs_stats(task(SMALL.train[0]), datas)
    assert all(torch.equal(ckpt["obs_norm"][k], want[k]) for k in ("token", "state"))
    assert not torch.equal(want["token"][1], torch.ones_like(want["token"][1]))     # statistics that change the tokens
    capsys.readouterr()
    train.main(["--eval-only", str(run / "seed0" / "ckpt.pt"), "--eval-episodes", "1"])
    out = capsys.readouterr().out
    final = json.loads((run / "seed0" / "summary.json").read_text())["results"]
    assert all(f"| {n} | {final[n]['return']:.1f} |" in out for n in SMALL.eval)
