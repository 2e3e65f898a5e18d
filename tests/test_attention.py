"""training/attention.py: the statistics on hand-built weights (uniform over live keys gives entropy 1, one-hot
gives 0, dead / absent keys are excluded, history mass, mass on the attacked enemy), an oracle of the
entropy, the recording of learners.GreedyPolicy against the weights the model computes, and
attention_stats end to end on the grid world, the attacked enemy on SMAX."""
import json
import math
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

import envs
import stairs
from tools import figures
from training import algorithms, attention, learners
from worlds.files import RunError

torch.set_num_threads(1)
close = torch.testing.assert_close


@st.composite
def weights(draw, min_live=2, min_L=2):
    """(attn [R, H, L, L] softmax of random scores, live [R, L] with >= min_live live keys per row)."""
    R, H, L = draw(st.integers(1, 3)), draw(st.integers(1, 2)), draw(st.integers(max(min_live, min_L), 7))
    seed = draw(st.integers(0, 2**16))
    g = torch.Generator().manual_seed(seed)
    attn = (3 * torch.randn(R, H, L, L, generator=g, dtype=torch.float64)).softmax(-1)
    live = torch.rand(R, L, generator=g) < 0.7
    live[:, :min_live] = True
    return attn, live


def uniform_over(live: torch.Tensor, H: int) -> torch.Tensor:
    """Weights uniform over each row's live keys (0 on the others) -> [R, H, L, L]."""
    R, L = live.shape
    w = live.double() / live.sum(-1, keepdim=True).double()                   # [R, L]
    return w[:, None, None, :].expand(R, H, L, L).clone()


@given(weights(), st.integers(1, 3))
def test_uniform_over_live_keys_has_entropy_one(case, H):
    _, live = case
    ent = attention.normalised_entropy(uniform_over(live, H), live)
    close(ent[live[:, None, :].expand_as(ent)], torch.ones(int(live.sum()) * H, dtype=torch.float64))
    assert ent[~live[:, None, :].expand_as(ent)].isnan().all()                # dead queries left out


@given(weights(), st.data())
def test_one_hot_on_a_live_key_has_entropy_zero(case, data):
    attn, live = case
    R, H, L, _ = attn.shape
    key = torch.tensor([data.draw(st.sampled_from(torch.nonzero(live[r]).flatten().tolist())) for r in range(R)])
    one_hot = torch.nn.functional.one_hot(key, L).double()[:, None, None, :].expand(R, H, L, L)
    ent = attention.normalised_entropy(one_hot, live)
    assert (ent[live[:, None, :].expand_as(ent)] == 0).all()


@given(weights(min_live=1))
def test_entropy_matches_a_loop_over_rows(case):
    attn, live = case
    ent = attention.normalised_entropy(attn, live)
    R, H, L, _ = attn.shape
    for r in range(R):
        keys = [k for k in range(L) if live[r, k]]
        for h in range(H):
            for i in range(L):
                if not live[r, i] or len(keys) < 2:
                    assert math.isnan(ent[r, h, i])
                    continue
                p = [float(attn[r, h, i, k]) for k in keys]
                p = [x / sum(p) for x in p]
                want = -sum(x * math.log(x) for x in p if x > 0) / math.log(len(keys))
                assert abs(float(ent[r, h, i]) - want) < 1e-9


def test_a_row_with_one_live_key_is_left_out():
    live = torch.tensor([[True, False, False]])
    attn = torch.full((1, 1, 3, 3), 1 / 3, dtype=torch.float64)
    assert attention.normalised_entropy(attn, live).isnan().all()
    close(attention.history_mass(attn, live, 1)[0, 0, 0], torch.tensor(0.0, dtype=torch.float64))


@given(weights(min_L=4), st.floats(0.0, 0.9), st.integers(0, 1))
def test_a_masked_key_changes_nothing(case, w, at):
    """Insert a token that is not live (as key with weight w, the others scaled by 1 - w, and as query)
    among the entity tokens (before the 2 history tokens): every statistic of the other rows is
    unchanged, the new query row is left out."""
    attn, live = case
    R, H, L, _ = attn.shape
    pos = 1 + at * (L - 3)                                                    # just after own, or just before h_L
    col = torch.full((R, H, L, 1), w, dtype=attn.dtype)
    big = torch.cat([attn[..., :pos] * (1 - w), col, attn[..., pos:] * (1 - w)], -1)       # [R, H, L, L+1]
    big = torch.cat([big[:, :, :pos], torch.full((R, H, 1, L + 1), 1 / (L + 1), dtype=attn.dtype), big[:, :, pos:]], 2)
    big_live = torch.cat([live[:, :pos], torch.zeros(R, 1, dtype=torch.bool), live[:, pos:]], 1)
    key = torch.randint(0, L, (R,), generator=torch.Generator().manual_seed(L))
    key = torch.where(live.gather(1, key[:, None])[:, 0], key, -1)
    big_key = torch.where(key >= pos, key + 1, key)
    drop = lambda x: torch.cat([x[..., :pos], x[..., pos + 1:]], -1)          # the new query row out
    for f, args, big_args in ((attention.normalised_entropy, (), ()), (attention.history_mass, (2,), (2,)),
                              (attention.key_mass, (key,), (big_key,))):
        close(drop(f(big, big_live, *big_args)), f(attn, live, *args), equal_nan=True)
        assert f(big, big_live, *big_args)[..., pos].isnan().all()
    close(drop(attention.masked_mass(big, big_live)) - w,
          attention.masked_mass(attn, live) * (1 - w), equal_nan=True)


def test_history_and_attacked_mass_on_hand_built_weights():
    # tokens: own, ally, enemy0, enemy1, LH, HH; enemy1 is absent (unseen)
    live = torch.tensor([[True, True, True, False, True, True]])
    row = torch.tensor([0.1, 0.1, 0.2, 0.2, 0.3, 0.1], dtype=torch.float64)
    attn = row.expand(1, 1, 6, 6)
    close(attention.history_mass(attn, live, 2), torch.full((1, 1, 6), 0.4 / 0.8, dtype=torch.float64)
          .masked_fill(~live[:, None], torch.nan), equal_nan=True)
    close(attention.history_mass(attn, live, 1)[0, 0, 0], torch.tensor(0.1 / 0.8, dtype=torch.float64))
    close(attention.masked_mass(attn, live)[0, 0, 0], torch.tensor(0.2, dtype=torch.float64))
    # actions: 5 base actions, then attack enemy j = 5 + j; rows of 4 agents: stop, attack 0, attack 1, move
    attacked = attention.attacked_token(torch.tensor([4, 5, 6, 0]), n_base_actions=5, n_oa=1, n_en=2)
    assert attacked.tolist() == [-1, 2, 3, -1]
    m = attention.key_mass(attn.expand(4, 1, 6, 6), live.expand(4, 6), attacked)
    assert m[[0, 3]].isnan().all()
    close(m[1, 0, 0], torch.tensor(0.2 / 0.8, dtype=torch.float64))
    assert m[2, 0, 3].isnan() and math.isclose(float(m[2, 0, 0]), 0.0)       # on an absent key: 0 of the live mass


def test_live_tokens_dead_agent_and_absent_units():
    own = torch.tensor([[1.0, 0.5], [0.0, 0.0]])                               # agent 1 dead
    oa = torch.tensor([[[0.0, 0.0]], [[1.0, 1.0]]])
    en = torch.tensor([[[0.3, 0.0], [0.0, 0.0]], [[1.0, 1.0], [1.0, 1.0]]])
    live = attention.live_tokens(own, oa, en, n_his=2)
    assert live.tolist() == [[True, False, True, False, True, True], [False] * 6]
    assert attention.token_types(1, 2, 2) == ["own", "ally", "enemy", "enemy", "LH", "HH"]
    assert attention.layer_names((2, 1)) == ["layer1.rec1", "layer1.rec2", "layer2.rec1"]


def test_bad_shapes_are_named():
    attn = torch.full((1, 1, 3, 3), 1 / 3)
    for live in (torch.ones(1, 4, dtype=torch.bool), torch.ones(1, 3)):
        try:
            attention.normalised_entropy(attn, live)
        except ValueError as e:
            assert "live mask [R, L]" in str(e)
        else:
            raise AssertionError("no error")


# ----------------------------------------------------------------------------------------------
# the recorded attention is the model's


def small_agent(task: envs.Task, seed: int = 0, algo: str = "stairs") -> stairs.StairsAgent:
    torch.manual_seed(seed)
    cfg = stairs.make_config(algo, **stairs.TaskSizes.of(task), embed_dim=16, ffn_mult=2, n_heads=2)
    return stairs.StairsAgent(cfg).double()


def test_recorded_attention_is_the_softmax_of_q_and_k():
    """GreedyPolicy's record of every layer application equals softmax(q k^T / (tau sqrt(Dh))) recomputed
    from each SpatialLayer's input, and acting with the recording gives the same actions as without."""
    task = envs.get_task("cn-3", "grid")
    agent = small_agent(task)
    inputs = []
    hooks = [layer.register_forward_pre_hook(lambda m, a: inputs.append((m, a[0]))) for layer in agent.layers]
    obs = np.random.default_rng(0).integers(0, 5, (2, task.n_agents, task.obs_dim)).astype(np.float64)
    avail = np.ones((2, task.n_agents, task.n_actions))
    pol, plain = (learners.GreedyPolicy(agent, task, "cpu", record_steps=True),
                  learners.GreedyPolicy(agent, task, "cpu"))
    for p in (pol, plain):
        p.reset(2)
    active = np.array([True, True])
    acts = [(pol.act(obs, None, avail, t, active), plain.act(obs, None, avail, t, active)) for t in range(4)]
    for h in hooks:
        h.remove()
    assert all((a == b).all() for a, b in acts)
    assert len(pol.steps) == 4 and len(inputs) == 2 * 4 * 3                  # both policies x steps x sum(nu)
    recorded = [w for s in pol.steps for w in s.attn]
    for (layer, z), w in zip([x for t in range(4) for x in inputs[6 * t:6 * t + 3]], recorded):
        R, L, D = z.shape
        q, k, _ = layer.qkv(z).view(R, L, 3, layer.H, D // layer.H).transpose(1, 3).unbind(2)
        close(w, ((q @ k.transpose(-1, -2)) * layer.scale).softmax(-1))
    assert (pol.steps[0].actions == acts[0][0]).all() and pol.steps[0].obs.shape == obs.shape


def test_task_tally_leaves_out_finished_episodes():
    """Uniform weights over the live keys of running episodes, one-hot in a finished one: every
    entropy is 1, and the finished episode's rows are not counted."""
    N, Ke = 2, 2
    task = SimpleNamespace(n_agents=N, n_entities=Ke, n_base_actions=1, entity_actions=True,
                           split_obs=lambda x: (x[:, :1], x[:, 1:2, None], x[:, 2:, None]))
    obs = np.array([[[1, 1, 0, 1], [1, 0, 1, 1]], [[1, 1, 1, 1], [1, 1, 1, 1]]], np.float64)  # [E=2, N, 4]
    live = attention.live_tokens(*task.split_obs(torch.as_tensor(obs).reshape(4, -1)), 2)
    w = uniform_over(live, 1)
    w[2:] = torch.nn.functional.one_hot(torch.tensor(0), live.shape[1]).double()   # env 1: one-hot
    step = learners.AttnStep(obs, [w, w, w], np.array([[2, 0], [2, 0]]), np.array([True, False]))
    table = attention.task_tally(task, [step], 2, (2, 1)).table()
    assert set(table) == {"layer1.rec1", "layer1.rec2", "layer2.rec1"}
    cell = table["layer2.rec1"]
    assert set(cell) == set(attention.TOKEN_TYPES) and all(math.isclose(c["entropy"], 1.0) for c in cell.values())
    assert cell["own"]["entropy_rows"] == 2 and cell["enemy"]["entropy_rows"] == 3 and cell["ally"]["entropy_rows"] == 1
    # env 0, agent 0 (ally seen, enemy 0 unseen) attacks enemy 1 (token 3): uniform over its 5 live keys
    assert math.isclose(cell["own"]["attacked_mass"], 0.2) and cell["own"]["attacked_mass_rows"] == 1
    assert math.isclose(cell["own"]["history_mass"], 0.4) and math.isclose(cell["own"]["masked_mass"], 0.0)


@given(weights(), st.integers(0, 2**16))
def test_tally_equals_a_loop_over_rows(w, seed):
    """Tally's sums and counts per (layer, token type, statistic) equal a loop over every row, head and
    query position that adds the non-NaN values, over two adds (NaN where a row is left out)."""
    attn, live = w
    R, H, L, _ = attn.shape
    g = torch.Generator().manual_seed(seed)
    types = [["own", "ally", "enemy", "LH", "HH"][int(i)] for i in torch.randint(0, 5, (L,), generator=g)]
    adds = [{"entropy": attention.normalised_entropy(attn, live), "masked_mass": torch.rand(R, H, L, generator=g)}
            for _ in range(2)]
    tally, want_sum, want_n = attention.Tally(), {}, {}
    for stats in adds:
        tally.add("layer1.rec1", types, stats)
        for name, x in stats.items():
            for r in range(R):
                for h in range(H):
                    for i in range(L):
                        key = ("layer1.rec1", types[i], name)
                        want_sum.setdefault(key, 0.0)
                        want_n[key] = want_n.get(key, 0) + (not math.isnan(x[r, h, i]))
                        want_sum[key] += 0.0 if math.isnan(x[r, h, i]) else float(x[r, h, i])
    assert tally.n == want_n
    assert tally.sum == pytest.approx(want_sum, rel=1e-12, abs=1e-12)


@pytest.mark.parametrize("algo, layers, types", [
    ("stairs", ["layer1.rec1", "layer1.rec2", "layer2.rec1"], attention.TOKEN_TYPES),
    ("updet-m", ["layer1.rec1"], attention.TOKEN_TYPES[:4])])
def test_attention_stats_on_the_grid_world(algo, layers, types):
    task = envs.get_task("cn-2", "grid")
    agent = small_agent(task, algo=algo).float()
    agent.train()
    stats = attention.attention_stats(agent, "grid", ["cn-2"], n_episodes=3, seed=1, device="cpu")
    assert agent.training
    json.dumps(stats, allow_nan=False)
    assert set(stats) == {"per_task", "all"} and stats["per_task"]["cn-2"] == stats["all"]
    assert list(stats["all"]) == layers and all(list(c) == list(types) for c in stats["all"].values())
    cell = stats["all"]["layer1.rec1"]["own"]
    assert cell["entropy_rows"] > 0 and 0 <= cell["entropy"] <= 1 and 0 <= cell["history_mass"] <= 1
    assert cell["attacked_mass"] is None and cell["attacked_mass_rows"] == 0   # CN has no attack actions
    with_pictures = attention.attention_stats(agent, "grid", ["cn-2"], n_episodes=3, seed=1, device="cpu",
                                              pictures=["cn-2"])
    maps, labels = with_pictures.pop("pictures")["cn-2"]
    assert with_pictures == stats                                              # the same episodes
    steps, eps, _ = attention.greedy_steps(agent, task, 3, 1, 0, "cpu")
    L = 1 + task.n_agents - 1 + task.n_entities + agent.cfg.n_his
    assert len(maps) == int(eps["filled"][0].sum()) - 1 and len(labels) == L  # one map per step of episode 0
    assert labels[0] == "own" and labels[1] == "en0" and labels[-1] == ("h_H" if algo == "stairs" else "h_L")
    first = steps[0].attn[-1][0, 0]                                            # env 0, agent 0, head 0, step 0
    assert np.allclose(maps[0].sum(-1), 1.0) and np.isclose(maps[0][0, 0], first[0, 0].item())


def test_the_attacked_enemy_is_a_live_token_in_smax():
    """On SMAX (3m), with an agent made to attack whenever it can, every attacking row of a running
    episode has a live agent and its target's token is live (an attack is available only on a seen,
    living enemy), so the mass on the attacked enemy is over a token the statistics keep."""
    task = envs.get_task("3m", "smax")
    agent = small_agent(task).float()
    with torch.no_grad():
        agent.q_entity.bias += 100.0                                          # attack when available ...
        agent.q_base.bias[1] += 50.0                                          # ... else move +x, towards the enemy
    pol = learners.GreedyPolicy(agent, task, "cpu", record_steps=True)
    task.rollout(pol, 4, seed=0, progress=False, n_envs=4)
    n_attacks = 0
    for s in pol.steps:
        E, N = s.actions.shape
        live = attention.live_tokens(*task.split_obs(torch.as_tensor(s.obs).reshape(E * N, -1)), 2)
        attacked = attention.attacked_token(torch.as_tensor(s.actions).reshape(-1), task.n_base_actions,
                                            N - 1, task.n_entities)
        rows = (attacked >= 0) & torch.as_tensor(s.active).repeat_interleave(N)
        assert live[rows, 0].all() and live[rows, attacked[rows]].all()
        n_attacks += int(rows.sum())
    assert n_attacks > 0


# ----------------------------------------------------------------------------------------------
# from a checkpoint: attention.json, the figures, the replay

TINY = ["--task-set", "cn", "--quality", "expert", "--episodes", "12", "--eval-episodes", "3", "--batch-size", "4",
        "--eval-interval", "0", "--threads", "1", "--steps", "2"]


@pytest.fixture(scope="module")
def cn_run(tmp_path_factory):
    """A STAIRS trial of 4 updates on the grid world through train.py's command line: its seed directory."""
    import train
    root = tmp_path_factory.mktemp("cn")
    train.main([*TINY, "--data-dir", str(root / "data"), "--out", str(root / "runs")])
    (seed_dir,) = (root / "runs").glob("*/seed0")
    return seed_dir


def save_checkpoint_of(path, agent: stairs.StairsAgent, args: dict):
    """A checkpoint with what attention.load_agent reads (train.py's keys "model", "config", "args")."""
    import dataclasses

    from training import checkpoint
    checkpoint.save_checkpoint(path, {"model": agent.state_dict(), "mixer": {}, "config": dataclasses.asdict(agent.cfg),
                                      "args": args})
    return path


def test_every_trial_writes_attention_json_as_attention_stats_computes_it(cn_run, capsys):
    """The trial's attention.json holds attention_stats of its checkpoint's policy on every task of the
    set with the run's --eval-episodes and seed, recomputed here; the stats command rewrites it the same."""
    written = json.loads((cn_run / "attention.json").read_text())
    agent, args, env = attention.load_agent(cn_run / "ckpt.pt")
    ts = envs.TASK_SETS["cn"]
    assert (env, written["tasks"], written["episodes"], written["seed"]) == ("grid", list(ts.eval), 3, 0)
    assert written["layers"] == ["layer1.rec1", "layer1.rec2", "layer2.rec1"] and written["last_layer"] == "layer2.rec1"
    again = attention.attention_stats(agent, env, ts.eval, 3, 0, "cpu")
    final = json.loads((cn_run / "summary.json").read_text())["results"]
    for k, name in enumerate(ts.eval):                                        # the final evaluation's episodes
        _, _, res = attention.greedy_steps(agent, envs.get_task(name, env), 3, 0, k, "cpu")
        assert (res["win_rate"], res["return"], res["length"]) == tuple(final[name][m]
                                                                        for m in ("win_rate", "return", "length"))
    assert {k: written[k] for k in ("per_task", "all")} == json.loads(json.dumps(again))
    before = (cn_run / "attention.json").read_bytes()
    figures.main(["stats", str(cn_run)])
    assert (cn_run / "attention.json").read_bytes() == before
    out = capsys.readouterr().out
    assert f"entropy {written['all']['layer2.rec1']['own']['entropy']:.3f}" in out and "attacked_mass n/a" in out


def test_load_agent_names_a_model_without_the_token_layout(tmp_path):
    from training import checkpoint
    path = tmp_path / "hc.pt"
    checkpoint.save_checkpoint(path, {"model": {}, "config": {"action_space": "continuous"},
                                      "args": {"algo": "stairs", "task_set": "halfcheetah"}})
    with pytest.raises(RunError, match="joint tokens, not STAIRS's token layout"):
        attention.load_agent(path)
    checkpoint.save_checkpoint(path, {"model": {}, "config": {"odis_codebook": 8},
                                      "args": {"algo": "odis", "task_set": "cn"}})
    with pytest.raises(RunError, match="not a Q-network with STAIRS's token layout"):
        attention.load_agent(path)


class AttendSpy:
    """Wraps every SpatialLayer.attend of an agent: records its inputs, the weights it computed and
    its output, and checks that the output is softmax weights times the values as torch's fused
    kernel computes them (the weights the forward pass used)."""

    def __init__(self, agent):
        self.calls = []
        for layer in agent.layers:
            layer.attend = self.wrap(layer, layer.attend)

    def wrap(self, layer, attend):
        def spy(q, k, v, mask, want_attn):
            y, attn = attend(q, k, v, mask, want_attn)
            fused = torch.nn.functional.scaled_dot_product_attention(q, k, v, attn_mask=mask, scale=layer.scale)
            close(y, fused, rtol=1e-4, atol=1e-5)                       # float32: kernels differ in rounding
            close(attn @ v, y)
            self.calls.append(attn.detach().clone())
            return y, attn
        return spy


@pytest.mark.parametrize("algo", ["stairs", "updet-m"])
def test_the_figures_episode_holds_the_weights_of_the_forward_pass(algo):
    """figures.record_episode's attention of episode e, agent i, step t is the head mean of the weights
    that the last layer application computed in the forward pass of that step (hooked)."""
    task = envs.get_task("cn-3", "grid")
    agent = small_agent(task, algo=algo).float().eval()
    spy = AttendSpy(agent)
    ep = figures.record_episode(agent, task, seed=2, index=5, device="cpu")
    apps = len(attention.layer_names(agent.cfg.nu))
    E, N = attention.EVAL_BATCH, task.n_agents
    T = len(ep.attn)
    assert len(spy.calls) >= T * apps and ep.obs.shape[0] == ep.state.shape[0] == T + 1
    for t in range(T):
        w = spy.calls[t * apps + apps - 1]                                      # [E*N, H, L, L]
        np.testing.assert_allclose(ep.attn[t], w.view(E, N, *w.shape[1:])[5].mean(1).numpy(), rtol=1e-6)
    assert ep.live[:, :, 0].all() and ep.attn.shape[-1] == 1 + 2 + 3 + agent.cfg.n_his


def test_average_map_is_a_loop_over_live_rows():
    """Oracle: each query's mean, over the rows where it is live, of its weights renormalised over
    the live keys (0 on the others), by explicit loops over the recorded steps."""
    task = envs.get_task("cn-2", "grid")
    agent = small_agent(task).float().eval()
    got = figures.average_map(agent, task, n_episodes=2, seed=1, k=0, device="cpu")
    steps, _, _ = attention.greedy_steps(agent, task, 2, 1, 0, "cpu")
    L = got.shape[0]
    total, count = np.zeros((L, L)), np.zeros(L)
    for s in steps:
        live = attention.step_live(task, s, agent.cfg.n_his).numpy()
        a = s.attn[-1].double().numpy()
        for r in range(a.shape[0]):
            for h in range(a.shape[1]):
                for i in range(L):
                    if live[r, i]:
                        p = a[r, h, i] * live[r]
                        total[i] += p / p.sum()
                        count[i] += 1
    np.testing.assert_allclose(got, total / count[:, None], rtol=1e-9)
    np.testing.assert_allclose(got.sum(1), 1.0, rtol=1e-9)


def png_size(path) -> tuple[int, int]:
    from PIL import Image
    with Image.open(path) as im:
        return im.size


def test_figure_commands_on_two_checkpoints(cn_run, tmp_path, capsys):
    """temporal and average from the trial's STAIRS checkpoint above a UPDeT-m one: images of the
    size their layout gives (one row per agent per checkpoint x steps; one row per checkpoint x
    tasks), and a step past the episode is an error naming its steps."""
    _, args, _ = attention.load_agent(cn_run / "ckpt.pt")
    updet = save_checkpoint_of(tmp_path / "updet.pt",
                               small_agent(envs.get_task("cn-3", "grid"), algo="updet-m").float(),
                               {**args, "algo": "updet-m"})
    ckpts = ["--ckpt", str(cn_run / "ckpt.pt"), "--ckpt", str(updet)]
    figures.main(["temporal", *ckpts, "--task", "cn-3", "--steps", "0", "3", "6", "--out", str(tmp_path / "t.png")])
    size = figures.cell_size(1 + 2 + 3 + 2)
    assert png_size(tmp_path / "t.png") == (round(100 * (3 * size + 1.2)), round(100 * (2 * 3 * size + 0.6)))
    figures.main(["average", *ckpts, "--task-set", "cn", "--tasks", "cn-2", "cn-5", "--episodes", "2",
                    "--out", str(tmp_path / "a.png")])
    size = figures.cell_size(1 + 4 + 5 + 2)
    assert png_size(tmp_path / "a.png") == (round(100 * (2 * size + 1.4)), round(100 * (2 * size + 0.8)))
    assert "2 checkpoint(s) x 2 tasks" in capsys.readouterr().out
    with pytest.raises(RunError, match=r"has steps 0 \.\. "):
        figures.temporal_command(attention_args(["temporal", *ckpts, "--task", "cn-3", "--steps", "500",
                                                 "--out", "x.png"]))
    with pytest.raises(SystemExit):
        figures.main(["temporal", *ckpts, "--task", "cn-3", "--layer", "3", "--out", str(tmp_path / "x.png")])
    assert "--layer 3: the model has 3 layer applications" in capsys.readouterr().err


def attention_args(argv):
    """tools/figures.py's parsed arguments (as its main parses them)."""
    p = __import__("argparse").ArgumentParser()
    sub = p.add_subparsers(dest="command")
    figures.add_commands(sub)
    for c in sub.choices.values():
        c.add_argument("--device", default="cpu")
    return p.parse_args(argv)


@pytest.fixture(scope="module")
def smax_ckpt(tmp_path_factory):
    """A small untrained marine_easy Q-network in train.py's checkpoint format, made to walk towards
    the enemies (+x) and to attack whenever it can, so that its episodes have fights."""
    import dataclasses

    import train
    args = train.Args(task_set="marine_easy", cfg=["embed_dim=16", "ffn_mult=2"])
    task = envs.get_task("3m", "smax")
    torch.manual_seed(0)
    learner = learners.QLearner(algorithms.model_config(args, task), learners.TrainingConfig.of(args), "cpu")
    with torch.no_grad():
        learner.policy.q_entity.bias += 100.0
        learner.policy.q_base.bias[1] += 50.0
    path = tmp_path_factory.mktemp("smax") / "ckpt.pt"
    return save_checkpoint_of(path, learner.policy, dataclasses.asdict(args) | {"seed": 0})


def test_replay_gif_of_an_unseen_map(smax_ckpt, tmp_path, capfd):
    """tools/replay.py on 4m (unseen by marine_easy): one frame per step and one for the end, of the figure's
    size, and its time printed."""
    from PIL import Image

    from tools import replay
    out = tmp_path / "replay.gif"
    replay.main(["--ckpt", str(smax_ckpt), "--task", "4m", "--out", str(out), "--episode", "1"])
    agent, _, _ = attention.load_agent(smax_ckpt)
    ep = figures.record_episode(agent, envs.get_task("4m", "smax"), 0, 1, "cpu")
    with Image.open(out) as im:
        assert im.n_frames == len(ep.attn) + 1 and im.size == (9 * 72, round(4.5 * 72))
    printed = capfd.readouterr().out                                          # jaxmarl's import resets sys.stdout
    assert f"{len(ep.attn) + 1} frames ({len(ep.attn)} steps) in " in printed and printed.rstrip().endswith(" s")


def test_replay_reads_who_attacks_whom_and_the_attention_rows(smax_ckpt):
    """On a 3m episode: an ally's attack as the others observe it one step later is its greedy action
    (feature 5 x (n_enemies + 4): the encoding enemy_targets reads for the enemies, whose actions count
    n_allies + 5); decoded enemy attacks hit allies alive before the step; the attention rows and lines
    are the own token's query row of the recorded map, placed by unit index (explicit loops)."""
    from tools import replay
    agent, _, _ = attention.load_agent(smax_ckpt)
    task = envs.get_task("3m", "smax")
    ep = figures.record_episode(agent, task, 0, 0, "cpu")
    N, K, T = task.n_agents, task.n_entities, len(ep.attn)
    seen_ally = enemy_shots = 0
    for t in range(T):
        health = replay.units(task, ep.state[t])[0]
        for i in range(N):
            for o in range(N):                                                  # ally o observing ally i
                slot = i if i < o else i - 1
                f = ep.obs[t + 1, o, task.oa_idx[slot]]
                if o != i and f.any() and ep.actions[t, i] >= task.n_base_actions:
                    assert round(float(f[5]) * (K + 4)) == ep.actions[t, i]
                    seen_ally += 1
        targets = replay.enemy_targets(task, ep.obs[t + 1])
        assert all(health[i] > 0 for i in targets if i >= 0)
        enemy_shots += int((targets >= 0).sum())
        rows, lines = replay.own_rows(task, ep, t), replay.frame_lines(task, ep, t)
        for i in range(N):
            others = [j for j in range(N) if j != i]
            if not ep.live[t, i, 0]:
                assert np.isnan(rows[i]).all() and not [x for x in lines if x[0] == i]
                continue
            want = [ep.attn[t, i, 0, 0]] + [ep.attn[t, i, 0, 1 + others.index(j)] if j != i else np.nan
                                            for j in range(N)]
            np.testing.assert_array_equal(rows[i], np.array(want + list(ep.attn[t, i, 0, N:])))
            mine = {u: w for a, u, w in lines if a == i}
            units = others + list(range(N, N + K))
            assert mine == {u: float(ep.attn[t, i, 0, 1 + k]) for k, u in enumerate(units) if ep.live[t, i, 1 + k]}
    assert seen_ally > 0 and enemy_shots > 0


def test_replay_of_the_grid_world(cn_run, tmp_path):
    """A CN checkpoint's replay: one frame per step and one for the end; the units are the state's
    cells, x = column and y = size - 1 - row (explicit loop)."""
    from PIL import Image

    from tools import replay
    replay.main(["--ckpt", str(cn_run / "ckpt.pt"), "--task", "cn-2", "--out", str(tmp_path / "cn.gif"), "--dpi", "40"])
    agent, _, _ = attention.load_agent(cn_run / "ckpt.pt")
    task = envs.get_task("cn-2", "grid")
    ep = figures.record_episode(agent, task, 0, 0, "cpu")
    with Image.open(tmp_path / "cn.gif") as im:
        assert im.n_frames == len(ep.attn) + 1 and im.size == (9 * 40, round(4.5 * 40))
    health, pos = replay.units(task, ep.state[0])
    for u in range(2 * task.n_agents):
        row, col = np.rint(ep.state[0, 2 * u:2 * u + 2]).astype(int) - 1
        assert health[u] == 1 and tuple(pos[u]) == (col, task.size - 1 - row)


# ----------------------------------------------------------------------------------------------
# in the results: the report's attention table and the claim


def fake_sweep(out, entropies: dict[str, list[float]]):
    """A cn sweep folder of finished trials (expert data) whose attention.json has the given
    own-query entropies of the last layer application, per algorithm and seed (None: no file)."""
    ts = envs.TASK_SETS["cn"]
    (out / "cn").mkdir(parents=True)
    for algo, values in entropies.items():
        for seed, h in enumerate(values):
            d = out / f"cn-expert-{algo}" / f"seed{seed}"
            d.mkdir(parents=True)
            r = {n: {"win_rate": 0.5, "return": 1.0, "length": 10.0} for n in ts.eval}
            (d / "config.json").write_text(json.dumps({"args": {"task_set": "cn", "quality": "expert", "seed": seed,
                                                                "steps": 4}}))
            (d / "metrics.jsonl").write_text("".join(json.dumps({"update": u, "eval": r}) + "\n" for u in (4, 8, 12))
                                             + json.dumps({"update": 12, "updates_per_s": 0.5}) + "\n")
            (d / "summary.json").write_text(json.dumps({"results": r, "dormant_ratio": 0.1}))
            if h is not None:
                own = {"entropy": h, "history_mass": h / 2, "attacked_mass": None}
                (d / "attention.json").write_text(json.dumps({"last_layer": "layer1.rec1",
                                                              "all": {"layer1.rec1": {"own": own}}}))


def test_report_and_claims_show_the_attention_of_the_trials(tmp_path):
    """The report's attention table: mean ± sample std over the seeds of the own-query entropy and history
    mass in %, n/a without an attacked enemy; the claim's measured values and verdict follow the
    rule (evidence.judge on Welch's test, Holm over the table) on those seeds, and the claim has no
    row while a side has fewer than 2 seeds."""
    from tools import pages
    from training import evidence, report
    results = tmp_path / "results"
    updet, ours = [0.95, 0.97, 0.96], [0.50, 0.51]
    fake_sweep(results / "cn-sweep", {"stairs": ours, "updet-m": updet})
    md = report.report(results / "cn-sweep")
    fmt = lambda v: f"{100 * np.mean(v):.1f} ± {100 * np.std(v, ddof=1):.1f}"
    assert f"| stairs (expert) | 2 | {fmt(ours)} | {fmt(np.array(ours) / 2)} | n/a |" in md
    assert f"| updet-m (expert) | 3 | {fmt(updet)} |" in md
    # folded table
    assert f"| stairs (expert) | layer1.rec1 | own | 2 | {fmt(ours)} | {fmt(np.array(ours) / 2)} | n/a |" in md
    assert "attention of the final greedy policy" in (results / "cn-sweep" / "cn-expert-stairs"
                                                      / "results.md").read_text()
    claim = [c for c in pages.CLAIMS if c[6] == "attention" and c[2:4] == ("cn", "expert")]
    (row,) = pages.claim_rows(results, claim)
    a, b = 100 * np.array(updet), 100 * np.array(ours)
    family = [r for r in pages.claim_rows(results) if "p" in r]                     # Holm's family: every tested row
    p_holm = evidence.holm([r["p"] for r in family])[[r["claim"] for r in family].index(row["claim"])]
    assert (row["measured"], row["seeds"], row["p"], row["p_holm"]) == (f"{fmt(updet)} vs {fmt(ours)}", "3 + 2",
                                                                        evidence.welch(a, b)[3], p_holm)
    assert row["verdict"] == evidence.judge(a, b, p_holm, evidence.DELTA_POINTS) == "held"
    assert row["a"] == "updet-m" and "sharper" in row["claim"]
    fake_sweep(tmp_path / "one" / "cn-sweep", {"stairs": [0.5, None], "updet-m": updet})
    assert pages.claim_rows(tmp_path / "one", claim) == []
    assert "| stairs (expert) | 1 | 50.0 |" in report.report(tmp_path / "one" / "cn-sweep")


def test_bad_input_names_the_problem(cn_run, capsys):
    ckpt = str(cn_run / "ckpt.pt")
    for argv, message in ((["average", "--ckpt", ckpt, "--task-set", "cn", "--episodes", "0", "--out", "x.png"],
                           "--episodes 0: must be 1 or more"),
                          (["average", "--ckpt", ckpt, "--task-set", "nope", "--out", "x.png"],
                           "--task-set 'nope': valid: "),
                          (["temporal", "--ckpt", ckpt, "--task", "3m", "--out", "x.png"],
                           "unknown grid task '3m'; valid: "),
                          (["temporal", "--ckpt", ckpt, "--task", "cn-3", "--episode", "32", "--out", "x.png"],
                           "--episode 32: valid 0 .. 31"),
                          (["stats", str(cn_run.parent)], "ckpt.pt' does not exist")):
        with pytest.raises(SystemExit) as e:
            figures.main(argv)
        assert e.value.code == 2 and message in capsys.readouterr().err, argv


def test_a_task_of_another_kind_is_named():
    agent = small_agent(envs.get_task("cn-3", "grid"))
    with pytest.raises(RunError, match=r"--task 3m \(smax\) does not fit the checkpoint's model: "
                                       r"d_own 10 \(the model's 2\)"):
        attention.checked_task(agent, "3m", "smax")
