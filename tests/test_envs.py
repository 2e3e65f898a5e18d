"""Tests of envs.py: task registry, token decomposition (checked against real simulator
observations and the real ODIS files), rollouts, behaviour policies and the dataset files."""
import os
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import envs
from conftest import ODIS, needs_shared  # noqa: E402
from worlds import core, datasets, grid, mpe, smax

ODIS_3M = ODIS / "3m" / "medium" / "part_0.h5"
ODIS_CN2 = ODIS / "cn-2" / "expert" / "part_0.h5"
STARCRAFT = sorted({t for s in ("marine_easy", "marine_hard", "stalker_zealot")
                    for t in envs.TASK_SETS[s].train + envs.TASK_SETS[s].eval})
STARCRAFT_TRAIN = sorted({t for s in ("marine_easy", "marine_hard", "stalker_zealot") for t in envs.TASK_SETS[s].train})
ALL_TASKS = ([(t, e) for t in STARCRAFT for e in ("smax", "smac")] + [(t, "mpe") for t in envs.TASK_SETS["cn"].eval]
             + [(t, "grid") for t in grid.GRID_TASKS])


# ---- registry and decomposition ----------------------------------------------------------------
def test_task_sets_match_the_paper_tables():
    assert envs.TASK_SETS["marine_easy"].eval == tuple(f"{n}m" for n in range(3, 13))
    assert envs.TASK_SETS["marine_hard"].train == ("3m", "5m_vs_6m", "9m_vs_10m")
    assert len(envs.TASK_SETS["marine_hard"].eval) == 12 and len(envs.TASK_SETS["stalker_zealot"].eval) == 13
    assert envs.TASK_SETS["cn"].env == "grid" and envs.TASK_SETS["stalker_zealot"].env == "smax"
    t = envs.get_task("5m_vs_6m")
    assert (t.n_agents, t.n_entities, t.n_actions, t.obs_dim, t.state_dim) == (5, 6, 11, 13 * 4 + 13 * 6 + 10, 12 * 11)
    sz = envs.get_task("2s4z", "smac")
    assert (sz.n_agents, sz.d_oa, sz.d_own, sz.n_actions) == (6, 8, 8, 12)
    assert envs.get_task("3m", "smac").obs_dim == 30 and envs.get_task("3m", "smac").state_dim == 48


@pytest.mark.parametrize("env", envs.BUILTIN_ENVS)
def test_token_sizes_identical_within_a_task_set(env):
    for ts in envs.TASK_SETS.values():
        if envs.env_family(ts.env) != envs.env_family(env) or (ts.name in smax.SMACV2_RACES and env != "smax"):
            continue
        tasks = [envs.get_task(n, env) for n in ts.eval]
        sizes = {(t.d_own, t.d_oa, t.d_en, t.d_state_ally, t.d_state_en, t.n_base_actions) for t in tasks}
        assert len(sizes) == 1, (ts.name, sizes)
        assert all(t.continuous or t.n_actions == t.n_base_actions + t.n_entities * t.entity_actions for t in tasks)


@settings(deadline=None, max_examples=60)
@given(st.sampled_from(ALL_TASKS), st.integers(0, 2**31 - 1))
def test_split_obs_is_a_partition_of_the_raw_features(task_env, seed):
    task = envs.get_task(*task_env)
    idx = np.concatenate([task.own_idx, task.oa_idx.ravel(), task.en_idx.ravel()])
    assert np.array_equal(np.sort(idx), np.arange(task.obs_dim))      # each feature in exactly one token
    obs = np.random.default_rng(seed).normal(size=(2, task.n_agents, task.obs_dim)).astype(np.float32)
    own, oa, en = task.split_obs(obs)
    assert own.shape == (2, task.n_agents, task.d_own)
    assert oa.shape == (2, task.n_agents, task.n_agents - 1, task.d_oa)
    assert en.shape == (2, task.n_agents, task.n_entities, task.d_en)
    tokens = np.concatenate([own, oa.reshape(2, task.n_agents, -1), en.reshape(2, task.n_agents, -1)], -1)
    assert np.array_equal(np.sort(tokens, -1), np.sort(obs, -1))       # none invented, none lost
    ally, ent = task.split_state(np.zeros((3, task.state_dim), np.float32))
    assert ally.shape == (3, task.n_agents, task.d_state_ally) and ent.shape == (3, task.n_entities, task.d_state_en)


def test_split_accepts_torch_tensors():
    torch = pytest.importorskip("torch")
    for name, env in [("3m", "smax"), ("3m", "smac"), ("cn-3", "mpe"), ("cn-3", "grid")]:
        task = envs.get_task(name, env)
        obs = np.random.default_rng(0).normal(size=(4, task.obs_dim)).astype(np.float32)
        state = np.random.default_rng(1).normal(size=(4, task.state_dim)).astype(np.float32)
        for a, b in zip(task.split_obs(obs) + task.split_state(state),
                        task.split_obs(torch.from_numpy(obs)) + task.split_state(torch.from_numpy(state))):
            np.testing.assert_allclose(a, b.numpy(), rtol=1e-6)


def test_bad_names_list_the_valid_choices(tmp_path):
    with pytest.raises(ValueError, match="valid: .*marine_easy"):
        envs.get_task_set("marine_medium")
    with pytest.raises(ValueError, match="valid: .*10m_vs_11m"):
        envs.get_task("3x")
    with pytest.raises(ValueError, match="valid: .*cn-2"):
        envs.get_task("3m", "mpe")
    with pytest.raises(ValueError, match="valid: smax, smac, grid, mpe"):
        envs.get_task("3m", "sc2")
    with pytest.raises(ValueError, match="valid: expert, medium, medium-expert, medium-replay"):
        envs.dataset_path(tmp_path, "3m", "good", "smax")
    with pytest.raises(ValueError, match="valid: expert, medium$"):
        envs.ensure_dataset(tmp_path, envs.get_task("cn-2", "mpe"), "medium-replay")
    with pytest.raises(ValueError, match="valid: expert, medium, medium-replay"):
        envs.behaviour_policy(envs.get_task("3m"), "medium-expert", 0)


def test_smac_simulator_fails_at_once_with_install_hint():
    pytest.importorskip("numpy")
    try:
        import smac  # noqa: F401
        pytest.skip("smac installed")
    except ImportError:
        pass
    task = envs.get_task("3m", "smac")
    with pytest.raises(RuntimeError, match="SC2PATH"):
        task.rollout(envs.behaviour_policy(task, "expert", 0), 1, 0, progress=False)


# ---- SMAX on the real simulator -------------------------------------------------------------------
@pytest.fixture(scope="module")
def smax3m():
    task = envs.get_task("3m")
    episodes, stats = task.rollout(envs.behaviour_policy(task, "medium", 0), 32, seed=0, progress=False)
    return task, episodes, stats


def test_smax_constants_match_jaxmarl():
    smax._jax()
    from jaxmarl.environments.smax.smax_env import SMAX
    env = SMAX()
    for key, attr in [("attack", "unit_type_attacks"), ("range", "unit_type_attack_ranges"),
                      ("sight", "unit_type_sight_ranges"), ("health", "unit_type_health"),
                      ("cooldown", "unit_type_weapon_cooldowns"), ("speed", "unit_type_velocities")]:
        np.testing.assert_allclose(smax.SMAX_UNITS[key], np.asarray(getattr(env, attr)), rtol=1e-6)
    assert list(env.unit_type_names) == list(smax.SMAX_TYPES)


def test_smax_tokens_agree_with_the_state(smax3m):
    task, ep, _ = smax3m
    real = envs.real_steps(ep)
    own, oa, en = task.split_obs(ep["obs"])
    ally, enemy = task.split_state(ep["state"])
    N, K = task.n_agents, task.n_entities
    # own token: health, x/32, y/32 are the ally's state entity
    np.testing.assert_allclose(own[..., 0][real], ally[..., 0][real], atol=1e-5)
    np.testing.assert_allclose(own[..., 1:3][real], ally[..., 1:3][real], atol=1e-5)
    # enemy token j of ally i: health and (dx, dy) * sight = enemy j minus ally i in the state
    seen = (np.abs(en).sum(-1) > 0) & real[..., None, None]
    assert seen.any()
    np.testing.assert_allclose(en[..., 0][seen], np.broadcast_to(enemy[:, :, None, :, 0], seen.shape)[seen], atol=1e-5)
    rel = (enemy[:, :, None, :, 1:3] - ally[:, :, :, None, 1:3]) * smax.SMAX_MAP_SIZE / smax.SMAX_UNITS["sight"][0]
    np.testing.assert_allclose(en[..., 1:3][seen], rel[seen], atol=1e-4)
    # other-agent tokens are the other allies in index order, skipping self
    others = np.array([[k for k in range(N) if k != i] for i in range(N)])
    seen_a = (np.abs(oa).sum(-1) > 0) & real[..., None, None]
    np.testing.assert_allclose(oa[..., 0][seen_a], ally[..., 0][:, :, others][seen_a], atol=1e-5)
    # attack j available only on a live, seen enemy j; dead allies may only stop
    attack = ep["avail_actions"][..., 5:] > 0
    assert attack[real].any() and (en[..., 0][attack & real[..., None, None]] > 0).all()
    dead = real[..., None] & (own[..., 0] == 0)
    assert dead.any() and (ep["avail_actions"][dead] == np.eye(5 + K, dtype=np.int32)[4]).all()


def test_rollout_layout(smax3m):
    task, ep, stats = smax3m
    E = 32
    filled = ep["filled"][..., 0]
    lengths = envs.episode_lengths(ep)
    T1 = filled.shape[1]
    assert T1 == lengths.max() + 1 <= task.episode_limit + 1                      # padded to the longest only
    assert (filled == (np.arange(T1) <= lengths[:, None])).all()                  # transitions + the next slot
    real = envs.real_steps(ep)
    assert np.array_equal(lengths, stats["lengths"]) and stats["episodes"] == E
    after = np.arange(E), lengths                                                   # state after the last step
    assert (np.abs(ep["state"][after]).sum(1) > 0).all() and (ep["avail_actions"][after].sum((1, 2)) > 0).all()
    beyond = np.arange(T1) > lengths[:, None]
    assert np.abs(ep["obs"][beyond]).sum() == 0 and ep["actions_onehot"][~real].sum() == 0
    term = ep["terminated"][..., 0]
    assert (term.sum(1) <= 1).all() and (term[np.arange(E), lengths - 1] == term.sum(1)).all()
    timeout = lengths == task.episode_limit
    assert (term.sum(1)[~timeout] == 1).all()
    np.testing.assert_allclose(ep["reward"][..., 0].sum(1), stats["returns"], rtol=1e-4)
    chosen = np.take_along_axis(ep["avail_actions"], ep["actions"], -1)[..., 0]
    assert (chosen[real] == 1).all()                                              # every action available
    assert np.array_equal(ep["actions_onehot"].argmax(-1)[real], ep["actions"][..., 0][real])
    won = stats["wins"].astype(bool)
    assert won.any() and (ep["reward"][np.arange(E), lengths - 1, 0][won] > smax.SMAX_REWARD_SCALE).all()
    assert {k: v.dtype.str for k, v in ep.items()} == {
        "obs": "<f4", "state": "<f4", "actions": "<i8", "actions_onehot": "<f4", "avail_actions": "<i4",
        "reward": "<f4", "terminated": "|u1", "filled": "<i8"}


def test_smax_same_seed_same_dataset(smax3m):
    task, ep, _ = smax3m
    again, _ = task.rollout(envs.behaviour_policy(task, "medium", 0), 32, seed=0, progress=False)
    other, _ = task.rollout(envs.behaviour_policy(task, "medium", 1), 32, seed=1, progress=False)
    for k in envs.DATA_KEYS:
        assert np.array_equal(ep[k], again[k]), k
    assert not np.array_equal(ep["obs"][:, 0], other["obs"][:, 0])


def test_smax_quality_order():
    """expert > medium > random on 3m; 128 episodes each, fixed seeds (measured: about 0.97 / 0.52 /
    0.0, so the margins of 0.15 are more than 3 standard errors)."""
    task = envs.get_task("3m")
    rates = {q: task.rollout(envs.behaviour_policy(task, q, 7), 128, seed=7, progress=False)[1]["win_rate"]
             for q in ("expert", "medium", "random")}
    assert rates["expert"] > 0.9 and rates["expert"] > rates["medium"] + 0.15 > rates["random"] + 0.3, rates


def test_smax_medium_wins_near_the_paper(smax3m):
    """The 3m medium wins near the paper's 0.54 (measured 0.52 on 256 episodes; 128 here, standard
    error about 0.045, band 0.15), from a coherent tactic: no random actions on 3m."""
    task = smax3m[0]
    assert envs.behaviour_knobs(task, "medium").get("eps", 0.0) == 0.0
    stats = task.rollout(envs.behaviour_policy(task, "medium", 3), 128, seed=3, progress=False)[1]
    assert abs(stats["win_rate"] - datasets.paper_datasets()["3m"]["medium"][2]) < 0.15, stats["win_rate"]


def test_smax_medium_is_a_coherent_tactic_not_the_expert(smax3m):
    """3m medium (eps 0): every recorded action is the same function of the recorded state, asked again
    in shuffled order by a fresh policy; the expert, replayed along the same episodes, chooses
    otherwise on a large share of the live agents' steps (its argmax is not the medium's)."""
    task, ep, _ = smax3m
    real = envs.real_steps(ep)
    E, T1, N = ep["actions"].shape[:3]
    order = np.random.default_rng(0).permutation(np.flatnonzero(real))             # (episode, step) slots
    e, t = np.unravel_index(order, real.shape)
    again = envs.behaviour_policy(task, "medium", 99)
    again.reset(len(order))
    acts = again.act(ep["obs"][e, t], ep["state"][e, t], ep["avail_actions"][e, t], 0, np.ones(len(order), bool))
    assert np.array_equal(acts, ep["actions"][e, t, :, 0])
    expert = envs.behaviour_policy(task, "expert", 0)
    expert.reset(E)
    agree, live = [], []
    for s in range(T1 - 1):
        a = expert.act(ep["obs"][:, s], ep["state"][:, s], ep["avail_actions"][:, s], s, real[:, s])
        agree.append(a == ep["actions"][:, s, :, 0])
        live.append(real[:, s, None] & (ep["obs"][:, s, :, -10] > 0))                 # own health > 0
    agree, live = np.stack(agree, 1), np.stack(live, 1)
    assert 0.2 < agree[live].mean() < 0.8, agree[live].mean()


def test_smax_medium_replay_rises_to_medium(monkeypatch):
    """The medium-replay stream (shortened to 256 episodes) starts random and ends near medium: win
    rate and return of its last quarter above its first's; the base policy is the medium tactic."""
    monkeypatch.setattr(core, "REPLAY_EPISODES", 256)                     # where with_exploration reads it
    task = envs.get_task("3m")
    replay = envs.behaviour_policy(task, "medium-replay", 5)
    medium = envs.behaviour_policy(task, "medium", 5)
    assert vars(replay.expert) == vars(medium.expert) and replay.eps(np.array([0]))[0] == 1.0
    assert replay.eps(np.array([255, 1000])).tolist() == [0.0, 0.0]
    stats = task.rollout(replay, 256, seed=5, progress=False)[1]
    first, last = slice(0, 64), slice(192, 256)
    assert stats["wins"][last].mean() > stats["wins"][first].mean() + 0.1, envs.stream_quarters(stats["wins"])
    assert stats["returns"][last].mean() > stats["returns"][first].mean() + 2.0


def test_smax_policy_table_is_complete_and_valid():
    """Every map of the three StarCraft task sets gets an expert and a medium, with valid knobs."""
    for name in STARCRAFT:
        task = envs.get_task(name)
        for q in ("expert", "medium"):
            knobs = envs.behaviour_knobs(task, q)
            knobs.pop("eps", None)
            smax.SmaxTactics(task, **knobs)
        assert "eps" not in envs.behaviour_knobs(task, "expert")
    with pytest.raises(ValueError, match="valid: focus, weakest, nearest"):
        smax.SmaxTactics(envs.get_task("3m"), target="best")


# ---- MPE ---------------------------------------------------------------------------------------
def test_mpe_passes_pettingzoo_parallel_api_test():
    from pettingzoo.test import parallel_api_test
    parallel_api_test(envs.get_task("cn-3", "mpe").make_env(), num_cycles=30)


def test_mpe_tokens_agree_with_the_world():
    task = envs.get_task("cn-3", "mpe")
    ep, stats = task.rollout(envs.behaviour_policy(task, "expert", 0), 4, seed=0, progress=False, n_envs=4)
    assert ep["obs"].shape == (4, 26, 3, 18) and ep["filled"].sum() == 4 * 26 and ep["terminated"].sum() == 0
    obs = ep["obs"][:, :25]
    own, oa, lm = task.split_obs(obs)
    ally, landmarks = task.split_state(ep["state"][:, :25])
    np.testing.assert_allclose(own, ally, atol=1e-6)                              # own vel + pos
    np.testing.assert_allclose(lm + own[..., None, 2:4], np.broadcast_to(landmarks[:, :, None], lm.shape), atol=1e-5)
    others = np.array([[k for k in range(3) if k != i] for i in range(3)])
    np.testing.assert_allclose(oa[..., :2] + own[..., None, 2:4], own[:, :, others, 2:4], atol=1e-5)
    assert (oa[..., 2:] == 0).all()                                               # silent communication
    assert (mpe.cn_success(task, ep["obs"][:, 25]) == stats["wins"]).all()


def test_mpe_quality_order():
    task = envs.get_task("cn-2", "mpe")
    rates = {q: task.rollout(envs.behaviour_policy(task, q, 3), 32, seed=3, progress=False)[1]
             for q in ("expert", "medium", "random")}
    assert rates["expert"]["win_rate"] >= 0.9 and rates["random"]["win_rate"] == 0.0
    assert rates["expert"]["win_rate"] > rates["medium"]["win_rate"] + 0.15 > 0.15
    assert rates["expert"]["return"] > rates["medium"]["return"] > rates["random"]["return"]


# ---- dataset files ---------------------------------------------------------------------------------
def test_save_load_round_trip(tmp_path, smax3m):
    task, ep, stats = smax3m
    path = tmp_path / "d" / "part_0.h5"
    envs.save_dataset(path, ep, {"wins": stats["wins"].astype(np.uint8)})
    back = envs.load_dataset(path, task)
    assert set(back) == set(envs.DATA_KEYS)
    for k in envs.DATA_KEYS:
        assert back[k].dtype == ep[k].dtype and np.array_equal(back[k], ep[k]), k
    props = envs.dataset_properties(back, envs.read_attrs(path)["wins"])
    assert props["trajectories"] == 32 and props["win_rate"] == pytest.approx(stats["win_rate"])
    assert props["return"] == pytest.approx(stats["return"], rel=1e-5) and props["length"] == stats["length"]
    with h5py.File(path) as f:
        assert f["obs"].compression == "gzip"


def test_load_refuses_mismatches_and_missing_keys(tmp_path, smax3m):
    _, ep, _ = smax3m
    path = tmp_path / "part_0.h5"
    envs.save_dataset(path, ep)
    with pytest.raises(ValueError, match=r"\(32, \d+, 3, 75\).*\(32, \d+, 5, 127\)"):
        envs.load_dataset(path, envs.get_task("5m"))
    with pytest.raises(ValueError, match="obs_dim=30"):
        envs.load_dataset(path, envs.get_task("3m", "smac"))
    with h5py.File(path, "a") as f:
        del f["avail_actions"]
    with pytest.raises(KeyError, match="avail_actions"):
        envs.load_dataset(path)


def test_atomic_write_leaves_no_partial_file(tmp_path, smax3m, monkeypatch):
    _, ep, _ = smax3m
    path = tmp_path / "part_0.h5"
    broken = {k: v for k, v in ep.items() if k != "filled"}                      # fails on the last key
    with pytest.raises(KeyError):
        envs.save_dataset(path, broken)
    assert list(tmp_path.iterdir()) == []
    envs.save_dataset(path, ep)
    before = path.read_bytes()

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(h5py.Group, "create_dataset", interrupted)
    with pytest.raises(KeyboardInterrupt):
        envs.save_dataset(path, ep)
    assert list(tmp_path.iterdir()) == [path] and path.read_bytes() == before


def test_ensure_dataset_caches_and_unions(tmp_path):
    task = envs.get_task("cn-2", "mpe")
    path = envs.ensure_dataset(tmp_path, task, "expert", n_episodes=8, progress=False)
    assert path == tmp_path / "mpe" / "cn-2" / "expert" / "part_0.h5"
    stamp = os.stat(path).st_mtime_ns
    assert envs.ensure_dataset(tmp_path, task, "expert", n_episodes=8, progress=False) == path
    assert os.stat(path).st_mtime_ns == stamp                                     # reused, not regenerated
    with h5py.File(path, "a") as f:                                               # made by other settings
        f.attrs["behaviour"] = "expert {}" + " (an older policy)"
    envs.ensure_dataset(tmp_path, task, "expert", n_episodes=8, progress=False)
    assert envs.read_attrs(path)["behaviour"] == envs.behaviour_tag(task, "expert")  # generated again
    with pytest.raises(ValueError, match="medium-expert"):
        envs.ensure_dataset(tmp_path, task, "medium-expert")                       # CN: expert, medium only
    smax = envs.get_task("3m")
    # batch 32: compiled above
    union = envs.ensure_dataset(tmp_path, smax, "medium-expert", n_episodes=32, progress=False)
    data, attrs = envs.load_dataset(union, smax), envs.read_attrs(union)
    parts = [envs.load_dataset(envs.dataset_path(tmp_path, "3m", q, "smax")) for q in ("expert", "medium")]
    assert data["obs"].shape[0] == 64 and len(attrs["wins"]) == 64
    for part, rows in zip(parts, (slice(0, 32), slice(32, 64))):
        T = part["obs"].shape[1]
        assert np.array_equal(data["obs"][rows, :T], part["obs"]) and data["filled"][rows, T:].sum() == 0


# ---- the real ODIS files -----------------------------------------------------------------------------
@needs_shared(ODIS_3M, "the real ODIS SMAC 3m medium dataset")
def test_odis_3m_decodes_consistently():
    task = envs.get_task("3m", "smac")
    d = envs.load_dataset(ODIS_3M, task)
    real = envs.real_steps(d)
    own, oa, en = task.split_obs(d["obs"])
    ally, enemy = task.split_state(d["state"])
    seen = (np.abs(en).sum(-1) > 0) & real[..., None, None]
    assert seen.mean() > 0.05
    # enemy health in the obs token = enemy health in the state; distance = |(rel x, rel y)|
    np.testing.assert_allclose(en[..., 4][seen], np.broadcast_to(enemy[:, :, None, :, 0], seen.shape)[seen], atol=1e-6)
    np.testing.assert_allclose(en[..., 1][seen], np.linalg.norm(en[..., 2:4], axis=-1)[seen], atol=1e-5)
    # ally tokens: health of the other agents (index order skipping self) as in the state
    others = np.array([[k for k in range(3) if k != i] for i in range(3)])
    seen_a = (np.abs(oa).sum(-1) > 0) & real[..., None, None]
    np.testing.assert_allclose(oa[..., 4][seen_a], ally[..., 0][:, :, others][seen_a], atol=1e-6)
    # attack j is available exactly when enemy j is marked available in the token
    attack = d["avail_actions"][..., 6:]
    assert np.array_equal(attack[real] > 0, en[..., 0][real] > 0)
    # own health is the agent's state health; dead agents may only no-op
    live = real[..., None] & (ally[..., 0] > 0)
    np.testing.assert_allclose(own[..., 4][real], ally[..., 0][real], atol=1e-6)
    dead = real[..., None] & (own[..., 4] == 0)
    assert dead.any() and (d["avail_actions"][dead] == np.eye(9, dtype=np.int32)[0]).all()
    assert (d["avail_actions"][live][:, 0] == 0).all()
    # last actions in the state: one-hot of the previous action of each agent
    last = d["state"][..., 21:].reshape(*real.shape, 3, 9)
    np.testing.assert_array_equal(last[:, 1:][real[:, 1:]], d["actions_onehot"][:, :-1][real[:, 1:]])
    assert np.array_equal(enemy[..., 3], (last[..., 6:]).sum(-2))
    assert d["obs"].shape == (2000, 61, 3, 30) and d["terminated"].sum() == 2000


@needs_shared(ODIS_CN2, "the real ODIS cooperative-navigation cn-2 expert dataset")
def test_odis_cn2_loads():
    d = envs.load_dataset(ODIS_CN2, envs.get_task("cn-2", "grid"))       # the grid world's sizes (replay: test_grid)
    assert d["obs"].shape == (2000, 51, 2, 8) and d["avail_actions"].shape == (2000, 51, 2, 5)
    filled, term = d["filled"][..., 0], d["terminated"][..., 0]
    lengths = envs.episode_lengths(d)
    assert (filled == (np.arange(51) <= lengths[:, None])).all()                  # PyMARL: one slot past the end
    assert (term.sum(1) == 1).all() and (term[np.arange(2000), lengths - 1] == 1).all()
    props = envs.dataset_properties(d)
    assert props["trajectories"] == 2000 and props["length"] == pytest.approx(lengths.mean())


def test_paper_dataset_table_is_transcribed_consistently():
    """The paper's medium-expert rows are the union of its expert and medium rows (mean of the two, up
    to its rounding; its 10m return is 0.025 off: 18.26 for 19.94 and 16.63)."""
    for task, rows in datasets.paper_datasets().items():
        if "medium-expert" not in rows:
            continue
        (ne, re, we), (nm, rm, wm), (nu, ru, wu) = (rows[q] for q in ("expert", "medium", "medium-expert"))
        assert nu == ne + nm and abs(ru - (re + rm) / 2) <= 0.03 and abs(wu - (we + wm) / 2) <= 0.011, task
    assert set(datasets.paper_datasets()) >= set(STARCRAFT_TRAIN)


def test_cli_prints_the_dataset_table_beside_the_papers(tmp_path):
    import subprocess
    out = subprocess.run([sys.executable, str(Path(envs.__file__)), "--task-set", "cn", "--quality", "expert", "medium",
                          "--episodes", "16", "--data-dir", str(tmp_path)], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    rows = {tuple(line.split()[:2]): line.split() for line in out.stdout.splitlines()[2:]}
    assert set(rows) == {("cn-2", "expert"), ("cn-2", "medium"), ("cn-4", "expert"), ("cn-4", "medium")}
    assert rows[("cn-2", "medium")][2] == "16" and rows[("cn-2", "medium")][-2] == "0.62"  # ours, then the paper's
    assert rows[("cn-4", "expert")][-2] == "0.72"
