"""Tests of the SMAC-v2 task sets on SMAX (envs.py; paper appendix "SMAC-V2"): the race registry, the
unit-type distribution, per-episode unit kinds in tokens and state (checked against the raw SMAX
observations and state), the scripted behaviour policies and the dataset files.  Rollouts compile
one SMAX program per map and batch size, so they run on the three 3_vs_3 maps (batch 32) and one
unseen map; the registry tests cover every map."""
import subprocess
import sys

import numpy as np
import pytest

import envs
from conftest import ROOT
from worlds import core, datasets, smax

RACES = ("terran", "protoss", "zerg")
ALL_MAPS = [name for race in RACES for name in envs.TASK_SETS[race].eval]


def _ids(race: str) -> list[int]:
    return [smax.SMAX_TYPES.index(u) for u in smax.SMACV2_RACES[race]]


@pytest.fixture(scope="module")
def rollouts():
    """race -> (task, episodes, stats): 64 medium episodes of <race>_3_vs_3 (batches of 32)."""
    out = {}
    for race in RACES:
        task = envs.get_task(f"{race}_3_vs_3")
        out[race] = (task, *task.rollout(envs.behaviour_policy(task, "medium", 0), 64, seed=0, progress=False))
    return out


# ---- registry ------------------------------------------------------------------------------------
def test_task_sets_follow_the_paper():
    """Train on 3, 5, 10 per side; evaluate on those and 4, 6, 7, 8, 9, 11, 12 (tab:smacv2)."""
    for race in RACES:
        ts = envs.get_task_set(race)
        assert ts.train == tuple(f"{race}_{n}_vs_{n}" for n in (3, 5, 10)) and ts.env == "smax"
        unseen = [int(n.split("_")[1]) for n in ts.eval if n not in ts.train]
        assert unseen == [4, 6, 7, 8, 9, 11, 12] and set(ts.train) <= set(ts.eval)
        assert set(datasets.paper_datasets()[n]["medium"][2] for n in ts.train) <= {0.40, 0.41, 0.42, 0.43, 0.44}
    t = envs.get_task("terran_5_vs_5")
    assert (t.n_agents, t.n_entities, t.n_actions, t.obs_dim, t.state_dim) == (5, 5, 10, 13 * 4 + 13 * 5 + 10, 12 * 10)
    assert t.race == "terran" and t.unit_types is None and envs.task_qualities(t) == ("medium", "medium-replay")


def test_every_map_builds_with_the_marine_layout_and_valid_knobs():
    """Each map has the token / state layout of the SMAC-v1 map with as many marines (types live in
    the features, not the sizes), and a medium tactic with a few random actions."""
    for name in ALL_MAPS:
        task = envs.get_task(name)
        n = task.n_agents
        marines = envs.get_task(f"{n}m")
        for attr in ("n_entities", "n_actions", "obs_dim", "state_dim", "d_state_ally", "d_state_en", "episode_limit"):
            assert getattr(task, attr) == getattr(marines, attr), (name, attr)
        for attr in ("own_idx", "oa_idx", "en_idx"):
            assert np.array_equal(getattr(task, attr), getattr(marines, attr)), (name, attr)
        knobs = envs.behaviour_knobs(task, "medium")
        assert 0.0 < knobs.pop("eps") < 0.2 and not knobs.get("pull", False)
        smax.SmaxTactics(task, **knobs)
        assert isinstance(envs.behaviour_policy(task, "medium-replay", 0), envs.EpsilonPolicy)


def test_bad_names_and_qualities_say_what_is_valid(tmp_path):
    with pytest.raises(ValueError, match="valid: .*terran_10_vs_10"):
        envs.get_task("terran_13_vs_13")
    for call in (lambda: envs.get_task("terran_5_vs_6"), lambda: smax.SmaxTask("zerg_3_vs_4"),
                 lambda: smax.race_unit_types("protoss", 5, 6)):
        with pytest.raises(ValueError, match="n_vs_n.*extra enemy a marine"):
            call()
    with pytest.raises(ValueError, match="unknown smac task 'terran_3_vs_3'"):
        envs.get_task("terran_3_vs_3", "smac")                                  # SMAC-v2 runs on SMAX only
    with pytest.raises(ValueError, match="valid: terran, protoss, zerg"):
        smax.race_unit_types("elves", 3, 3)
    task = envs.get_task("zerg_5_vs_5")
    with pytest.raises(ValueError, match="valid: medium, medium-replay, random$"):
        envs.behaviour_policy(task, "expert", 0)
    with pytest.raises(ValueError, match="valid: medium, medium-replay$"):
        envs.ensure_dataset(tmp_path, task, "medium-expert")
    out = subprocess.run([sys.executable, str(ROOT / "envs.py"), "--task-set", "zerg", "--quality", "expert",
                          "--data-dir", str(tmp_path)], capture_output=True, text=True, timeout=120)
    assert out.returncode == 2 and "zerg datasets come in medium, medium-replay" in out.stderr


# ---- unit types --------------------------------------------------------------------------------
def test_race_distribution_draws_the_weights_and_copies_them_to_the_enemies():
    jax = smax._jax()[0]
    keys = jax.random.split(jax.random.PRNGKey(0), 200)
    for race, weights in smax.SMACV2_RACES.items():
        types = np.asarray(jax.vmap(smax.race_unit_types(race, 10, 10).generate)(keys))   # [200 episodes, 20]
        assert types.shape == (200, 20) and (types[:, :10] == types[:, 10:]).all()
        for idx, w in zip(_ids(race), weights.values()):
            assert abs((types[:, :10] == idx).mean() - w) < 0.05                # 2,000 draws: sd 0.011
        assert set(np.unique(types)) == set(_ids(race))
        assert len({tuple(r) for r in types[:, :10]}) > 150                     # compositions vary by episode


def test_rollouts_draw_the_race_per_episode(rollouts):
    for race, (task, ep, stats) in rollouts.items():
        filled = ep["filled"][..., 0] > 0
        kinds = task.unit_kinds(ep["state"])                                     # [E, T+1, 6]
        first = kinds[:, 0]
        assert (kinds == first[:, None])[filled].all()                           # fixed within an episode
        assert (first[:, :3] == first[:, 3:]).all()                              # n_vs_n: enemies = allies' types
        assert set(np.unique(first)) == set(_ids(race))
        assert abs((first[:, :3] == _ids(race)[0]).mean() - 0.5) < 0.15          # 192 draws: sd 0.036
        assert len({tuple(k) for k in first[:, :3]}) >= 4                         # of the 8 compositions
        assert 0.0 < stats["win_rate"] < 1.0 and stats["lengths"].max() <= task.episode_limit


# ---- decomposition against the raw simulator data ------------------------------------------------------
@pytest.mark.parametrize("race", RACES)
def test_tokens_and_state_agree_with_the_raw_data_for_mixed_types(rollouts, race):
    task, ep, _ = rollouts[race]
    N, M = task.n_agents, task.n_agents + task.n_entities
    filled = ep["filled"][..., 0] > 0
    raw = ep["state"]
    own, oa, en = task.split_obs(ep["obs"])
    ally, enemy = task.split_state(raw)
    units = np.concatenate([ally, enemy], -2)                                    # [E, T+1, M, 12]
    kinds = task.unit_kinds(raw)
    onehot = np.eye(6, dtype=np.float32)[kinds]                                  # [E, T+1, M, 6]
    # split_state unit u = raw features 10u..10u+9 (x, y / 32, cooldown clipped at 0), team id, type id
    for u in range(M):
        np.testing.assert_array_equal(units[..., u, 0], raw[..., 10 * u])
        np.testing.assert_allclose(units[..., u, 1:3], raw[..., 10 * u + 1:10 * u + 3] / 32.0, rtol=1e-6)
        np.testing.assert_array_equal(units[..., u, 3], np.maximum(raw[..., 10 * u + 3], 0.0))
        np.testing.assert_array_equal(units[..., u, 4:10], raw[..., 10 * u + 4:10 * u + 10])
        np.testing.assert_array_equal(units[..., u, 10], raw[..., 10 * M + u])
        np.testing.assert_array_equal(units[..., u, 11], kinds[..., u])
    assert (units[..., :N, 10][filled] == 0).all() and (units[..., N:, 10][filled] == 1).all()
    live = (units[..., 0] > 0) & filled[..., None]
    np.testing.assert_array_equal(units[..., 4:10][live], onehot[live])          # type bits = the type id
    # own token: health, x/32, y/32 and the type bits of ally i
    np.testing.assert_allclose(own[..., :3][filled], ally[..., :3][filled], atol=1e-5)
    np.testing.assert_array_equal(own[..., 4:10][live[..., :N]], onehot[..., :N, :][live[..., :N]])
    # enemy j in ally i's token: health, (enemy j - ally i) / sight of ally i's own type, enemy j's type bits
    seen = (np.abs(en).sum(-1) > 0) & filled[..., None, None]                    # [E, T+1, N, K]
    assert seen.any()
    sight = smax.SMAX_UNITS["sight"][kinds[..., :N]][..., None, None]            # [E, T+1, N, 1, 1]
    rel = (enemy[..., None, :, 1:3] - ally[..., :, None, 1:3]) * smax.SMAX_MAP_SIZE / sight
    np.testing.assert_allclose(en[..., 1:3][seen], rel[seen], atol=1e-4)
    np.testing.assert_allclose(en[..., 0][seen], np.broadcast_to(enemy[..., None, :, 0], seen.shape)[seen], atol=1e-6)
    np.testing.assert_array_equal(en[..., 7:13][seen],
                                  np.broadcast_to(onehot[..., None, N:, :], en[..., 7:13].shape)[seen])
    # other allies, index order skipping self: health and type bits
    others = np.array([[k for k in range(N) if k != i] for i in range(N)])
    seen_a = (np.abs(oa).sum(-1) > 0) & filled[..., None, None]
    assert seen_a.any()
    np.testing.assert_allclose(oa[..., 0][seen_a], ally[..., 0][:, :, others][seen_a], atol=1e-6)
    np.testing.assert_array_equal(oa[..., 7:13][seen_a], onehot[:, :, others][seen_a])
    # attack j available only on a live enemy j within ally i's own range
    attack = (ep["avail_actions"][..., 5:] > 0) & filled[..., None, None]        # [E, T+1, N, K]
    dist = np.linalg.norm(enemy[..., None, :, 1:3] - ally[..., :, None, 1:3], axis=-1) * smax.SMAX_MAP_SIZE
    reach = np.broadcast_to(smax.SMAX_UNITS["range"][kinds[..., :N]][..., None], dist.shape)
    assert (attack.any() and (dist[attack] < reach[attack] + 1e-3).all()
            and (units[..., N:, 0][..., None, :].repeat(N, -2)[attack] > 0).all())
    assert len(np.unique(reach[attack])) == 2                                    # both ranges of the race in use


# ---- behaviour policies --------------------------------------------------------------------------
def test_medium_wins_near_the_paper(rollouts):
    """3_vs_3 medium on 128 fresh episodes within 0.15 of the paper's rate (standard error about
    0.044; SMAX_POLICY was tuned on 256 episodes)."""
    for race, (task, _, _) in rollouts.items():
        stats = task.rollout(envs.behaviour_policy(task, "medium", 3), 128, seed=3, progress=False)[1]
        assert abs(stats["win_rate"] - datasets.paper_datasets()[task.name]["medium"][2]) < 0.15, \
            (race, stats["win_rate"])


def test_kiting_moves_only_stalkers_away_from_zealots(rollouts):
    """Along the recorded protoss episodes, the medium tactic with and without kiting differs only
    for stalkers (range 6, speed 4.13 beat the zealot's 2 and 3.15), and then by a move away from
    the zealots near them; terran and zerg have no unit to kite with (same actions)."""
    for race, (task, ep, _) in rollouts.items():
        e, t = np.nonzero(envs.real_steps(ep))
        knobs = envs.behaviour_knobs(task, "medium")
        knobs.pop("eps")
        acts = []
        for kite in (True, False):
            policy = smax.SmaxTactics(task, **{**knobs, "kite": kite})
            policy.reset(len(e))
            acts.append(policy.act(ep["obs"][e, t], ep["state"][e, t], ep["avail_actions"][e, t], 0,
                                   np.ones(len(e), bool)))
        differ = acts[0] != acts[1]
        if race != "protoss":
            assert not differ.any()
            continue
        assert knobs["kite"] and differ.mean() > 0.01
        N = task.n_agents
        kinds = task.unit_kinds(ep["state"][e, t])
        assert (kinds[:, :N][differ] == smax.SMAX_TYPES.index("stalker")).all() and (acts[0][differ] < 4).all()
        pos = ep["state"][e, t][:, : 10 * 2 * N].reshape(len(e), 2 * N, 10)[..., 1:3]
        alive = ep["state"][e, t][:, : 10 * 2 * N].reshape(len(e), 2 * N, 10)[..., 0] > 0
        zealot = (kinds[:, N:] == smax.SMAX_TYPES.index("zealot")) & alive[:, N:]
        d = np.where(zealot[:, None], np.linalg.norm(pos[:, N:, None].swapaxes(1, 2) - pos[:, :N, None], axis=-1),
                     np.inf)
        rows, cols = np.nonzero(differ)
        nearest = pos[rows, N + d[rows, cols].argmin(-1)] - pos[rows, cols]      # to the nearest zealot
        assert ((smax.MOVES[acts[0][rows, cols]] * nearest).sum(-1) < 0).mean() > 0.9


def test_medium_replay_rises_from_random_to_medium(monkeypatch):
    """The medium-replay stream is the medium tactic under an epsilon falling from 1 to the medium's
    (shortened to 256 episodes): its last quarter wins more than its first."""
    monkeypatch.setattr(core, "REPLAY_EPISODES", 256)                     # where with_exploration reads it
    task = envs.get_task("terran_3_vs_3")
    replay, medium = envs.behaviour_policy(task, "medium-replay", 5), envs.behaviour_policy(task, "medium", 5)
    assert vars(replay.expert) == vars(medium.expert)
    assert replay.eps(np.array([0, 255])).tolist() == [1.0, envs.behaviour_knobs(task, "medium")["eps"]]
    stats = task.rollout(replay, 256, seed=5, progress=False)[1]
    assert stats["wins"][192:].mean() > stats["wins"][:64].mean() + 0.1, envs.stream_quarters(stats["wins"])


# ---- datasets -------------------------------------------------------------------------------------
def test_dataset_round_trip_and_race_files_stay_apart(tmp_path, rollouts):
    """ensure_dataset writes what a direct rollout gives; load_dataset returns it unchanged; a file of
    one race is refused for another race of the same size (equal shapes, other unit types)."""
    task = rollouts["terran"][0]
    path = envs.ensure_dataset(tmp_path, task, "medium", n_episodes=32, progress=False)   # batch 32: compiled
    q_seed = 1000 * envs.QUALITIES.index("medium")
    direct, stats = task.rollout(envs.behaviour_policy(task, "medium", q_seed), 32, q_seed, progress=False)
    back = envs.load_dataset(path, task)
    for k in envs.DATA_KEYS:
        assert back[k].dtype == direct[k].dtype and np.array_equal(back[k], direct[k]), k
    assert np.array_equal(envs.read_attrs(path)["wins"], stats["wins"])
    with pytest.raises(ValueError, match="generated for task terran_3_vs_3"):
        envs.load_dataset(path, envs.get_task("protoss_3_vs_3"))
    with pytest.raises(ValueError, match="needs"):
        envs.load_dataset(path, envs.get_task("terran_4_vs_4"))


def test_an_unseen_map_rolls_out():
    task = envs.get_task("zerg_12_vs_12")
    ep, stats = task.rollout(envs.behaviour_policy(task, "medium", 0), 8, seed=0, progress=False)
    kinds = task.unit_kinds(ep["state"][:, 0])
    assert ep["obs"].shape[2:] == (12, task.obs_dim) and (kinds[:, :12] == kinds[:, 12:]).all()
    assert set(np.unique(kinds)) == set(_ids("zerg")) and stats["episodes"] == 8
