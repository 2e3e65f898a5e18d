"""The specification of ODIS (models/odis.py): its networks' symmetries (agents, entities, any entity
counts with one set of weights), each loss term against a slow per-sample loop, which parameters
each stage trains, the acting policy (available actions only, the same actions as the batch pass),
the parameter counts against the authors' layer shapes, and bad input; small configurations, no
simulator. Marked `train`: the train.py command line across the stage boundary and resume equality
across it, on the tiny CN world. One test reads the authors' 3m file from ../shared (skipped without)."""
import dataclasses
import json
import math
import shutil
import subprocess
import sys
import types

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

import envs
import stairs
import train
from conftest import ODIS, ROOT, needs_shared
from models import odis
from training import algorithms, baselines, learners
from worlds import datasets

torch.set_num_threads(1)
ODIS_3M = ODIS / "3m" / "medium" / "part_0.h5"
N_BASE, D_OWN, D_OA, D_EN, D_SA, D_SE = 3, 3, 2, 3, 2, 2


def small_config(entity_actions: bool = True, **kw) -> odis.ODISConfig:
    return odis.ODISConfig(**{**dict(d_own=D_OWN, d_oa=D_OA, d_en=D_EN, n_base_actions=N_BASE,
                                     entity_actions=entity_actions, d_state_ally=D_SA, d_state_en=D_SE, embed_dim=8,
                                     ffn_mult=2, state_attn_dim=4, mixer_dim=4, mixer_entity_dim=8, mixer_attn_dim=4,
                                     hypernet_dim=8, pretrain_steps=1), **kw})


def learner_args(target_interval: int) -> learners.TrainingConfig:
    return learners.TrainingConfig(target_interval=target_interval)


def make_agent(cfg, seed=0, dtype=torch.float64):
    torch.manual_seed(seed)
    return odis.ODISAgent(cfg).to(dtype), odis.build_mixer(cfg).to(dtype)


def make_batch(N: int, Ke: int, lens, entity_actions: bool = True, seed: int = 0, dtype=torch.float64) -> stairs.Batch:
    """Random episodes of lengths `lens`: actions drawn among the available ones on real steps (0
    elsewhere, as EpisodeStore gives them), some episodes terminated at their last step."""
    g = torch.Generator().manual_seed(seed)
    lens = np.asarray(lens)
    B, T1, A = len(lens), int(lens.max()) + 1, N_BASE + (Ke if entity_actions else 0)
    t = np.arange(T1)[None]
    filled, stored = torch.as_tensor(t < lens[:, None]), torch.as_tensor(t <= lens[:, None])
    avail = (torch.rand(B, T1, N, A, generator=g) < 0.6) | (torch.arange(A) == 0)
    avail &= stored[..., None, None]
    r = lambda *s: torch.randn(*s, generator=g, dtype=dtype)
    actions = torch.where(avail, torch.rand(B, T1, N, A, generator=g), -1.0).argmax(-1) * filled[..., None]
    ends = torch.rand(B, generator=g) < 0.5
    terminated = torch.as_tensor(t == lens[:, None] - 1) & ends[:, None]
    return stairs.Batch(r(B, T1, N, D_OWN), r(B, T1, N, N - 1, D_OA), r(B, T1, N, Ke, D_EN), r(B, T1, N, D_SA),
                        r(B, T1, Ke, D_SE), actions, avail, r(B, T1) * filled, terminated, filled)


sizes = st.tuples(st.integers(2, 5), st.integers(1, 5))                        # (N, Ke): 2m .. 5m and uneven
episode_lens = st.lists(st.integers(1, 5), min_size=1, max_size=3)


def permute_agents(b: stairs.Batch, p: torch.Tensor) -> stairs.Batch:
    """Agent i of the new batch is agent p[i] of the old (each agent's other-agent tokens are a set)."""
    return b._replace(own=b.own[:, :, p], oa=b.oa[:, :, p], en=b.en[:, :, p], state_ally=b.state_ally[:, :, p],
                      actions=b.actions[:, :, p], avail=b.avail[:, :, p])


def permute_entities(b: stairs.Batch, p: torch.Tensor) -> stairs.Batch:
    """Entity j of the new batch is entity p[j] of the old; an attack on old entity k is on new pinv[k]."""
    pinv = torch.argsort(p)
    attack = b.actions >= N_BASE
    actions = torch.where(attack, N_BASE + pinv[(b.actions - N_BASE).clamp(min=0)], b.actions)
    cols = torch.cat([torch.arange(N_BASE), N_BASE + p])
    return b._replace(en=b.en[:, :, :, p], state_en=b.state_en[:, :, p], actions=actions, avail=b.avail[..., cols])


@given(sizes, episode_lens, st.booleans(), st.integers(0, 2**16))
@settings(max_examples=10)
def test_networks_and_losses_are_equivariant_over_agents(nk, lens, ea, seed):
    """Permuting the agents permutes every per-agent output (skill logits, decoder logits, features)
    and leaves the policy loss unchanged (the mixer is a symmetric function of the agents)."""
    N, Ke = nk
    cfg = small_config(ea)
    agent, mixer = make_agent(cfg, seed)
    b = make_batch(N, Ke, lens, ea, seed)
    p = torch.randperm(N, generator=torch.Generator().manual_seed(seed))
    bp = permute_agents(b, p)
    n = b.filled.sum(1)
    z = torch.softmax(torch.randn(*b.actions.shape, cfg.skill_dim, dtype=torch.float64), -1)
    torch.testing.assert_close(agent.skill_logits(bp), agent.skill_logits(b)[:, :, p])
    torch.testing.assert_close(agent.decode(bp, z[:, :, p], n), agent.decode(b, z, n)[:, :, p])
    torch.testing.assert_close(agent.features(bp, n), agent.features(b, n)[:, :, p])
    loss, _ = odis.policy_loss(agent, mixer, agent, mixer, b)
    loss_p, _ = odis.policy_loss(agent, mixer, agent, mixer, bp)
    torch.testing.assert_close(loss_p, loss)


@given(sizes, episode_lens, st.booleans(), st.integers(0, 2**16))
@settings(max_examples=10)
def test_networks_and_losses_are_equivariant_over_entities(nk, lens, ea, seed):
    """Permuting the entities (tokens, state entities, attack actions and their availability) leaves
    skills, features and both losses unchanged and permutes the attack logits."""
    N, Ke = nk
    cfg = small_config(ea)
    agent, mixer = make_agent(cfg, seed)
    b = make_batch(N, Ke, lens, ea, seed)
    p = torch.randperm(Ke, generator=torch.Generator().manual_seed(seed + 1))
    bp = permute_entities(b, p) if ea else b._replace(en=b.en[:, :, :, p], state_en=b.state_en[:, :, p])
    n = b.filled.sum(1)
    z = torch.softmax(torch.randn(*b.actions.shape, cfg.skill_dim, dtype=torch.float64), -1)
    torch.testing.assert_close(agent.skill_logits(bp), agent.skill_logits(b))
    torch.testing.assert_close(agent.features(bp, n), agent.features(b, n))
    cols = torch.cat([torch.arange(N_BASE), N_BASE + p]) if ea else torch.arange(N_BASE)
    torch.testing.assert_close(agent.decode(bp, z, n), agent.decode(b, z, n)[..., cols])
    torch.testing.assert_close(odis.policy_loss(agent, mixer, agent, mixer, bp)[0],
                               odis.policy_loss(agent, mixer, agent, mixer, b)[0])
    gen = lambda: torch.Generator().manual_seed(seed)
    torch.testing.assert_close(odis.skill_loss(agent, bp, gen())[0], odis.skill_loss(agent, b, gen())[0])


@given(st.integers(1, 4), st.integers(1, 4), st.integers(0, 2**16))
@settings(max_examples=15)
def test_skill_encoder_reads_a_set_of_entities_of_any_size(N, Ke, seed):
    """One set of weights for any entity counts: a state whose every ally and enemy appears twice
    gives each ally the skill logits of the original state (the attention is a mean over a set)."""
    cfg = small_config()
    agent, _ = make_agent(cfg, seed)
    g = torch.Generator().manual_seed(seed)
    ally = torch.randn(2, N, cfg.state_sizes[0], generator=g, dtype=torch.float64)
    enemy = torch.randn(2, Ke, cfg.state_sizes[1], generator=g, dtype=torch.float64)
    twice = agent.skill_encoder(torch.cat([ally, ally], 1), torch.cat([enemy, enemy], 1))
    torch.testing.assert_close(twice, agent.skill_encoder(ally, enemy).repeat(1, 2, 1))


def test_one_set_of_weights_runs_3m_and_5m_batches():
    """The same learner trains on a 3m-sized and a 5m-sized batch in both stages: the action logits
    have n_base + Ke columns for each, and every reported value is finite."""
    cfg = small_config(pretrain_steps=2)
    learner = baselines.ODISLearner(cfg, learner_args(target_interval=80), torch.device("cpu"))
    gen = torch.Generator().manual_seed(0)
    for update in range(4):
        N = (3, 5)[update % 2]
        b = make_batch(N, N, [4, 2, 3], seed=update, dtype=torch.float32)
        info, gnorm = learner.update(b, gen, update)
        assert all(math.isfinite(float(v)) for v in info.values()) and math.isfinite(float(gnorm))
        assert ("td" in info) == (update >= 2)
        assert learner.unroll(b).shape == (3, b.filled.shape[1], N, N_BASE + N)


# ----------------------------------------------------------------------------------------------
# each loss term against a slow per-sample loop


def slow_steps(net, tokens_of, lens, B, N, T1):
    """net.step one (episode, agent) row at a time from a zero history: {(b, t, i): output}."""
    out = {}
    for b in range(B):
        for i in range(N):
            h, _ = net.initial_history(1)
            for t in range(int(lens[b])):
                e = net.embed(*[x[b, t, i][None] for x in tokens_of])
                o = net.step(e, tokens_of[2].shape[-2], h, None, t)
                h = o.h_L
                out[b, t, i] = o.q[0]
    return out


def nll(logits: torch.Tensor, a: int) -> float:
    lse = math.log(sum(math.exp(float(v)) for v in logits))
    return lse - float(logits[a])


@given(st.integers(1, 3), st.integers(1, 4), st.integers(2, 5), st.integers(0, 2**16))
@settings(max_examples=15)
@torch.no_grad()
def test_prior_kl_against_a_loop(B, T, Z, seed):
    g = torch.Generator().manual_seed(seed)
    y = torch.softmax(torch.randn(B, T, 2, Z, generator=g, dtype=torch.float64) * 3, -1)
    mask = torch.rand(B, T, generator=g) < 0.7
    total, rows = 0.0, 0
    for b in range(B):
        for t in range(T):
            if mask[b, t]:
                for i in range(2):
                    total += sum(float(y[b, t, i, k]) * (math.log(float(y[b, t, i, k])) - math.log(1 / Z))
                                 for k in range(Z))
                    rows += 1
    want = total / max(rows * Z, 1)
    assert float(odis.prior_kl(y, mask)) == pytest.approx(want, rel=1e-9, abs=1e-12)


def test_gumbel_softmax_samples_the_skill_distribution():
    """The argmax of the Gumbel-softmax sample is distributed as softmax(logits) (Gumbel-max), and
    each sample is a distribution."""
    logits = torch.tensor([1.0, -0.5, 0.3], dtype=torch.float64).expand(40000, 3)
    y = odis.gumbel_softmax(logits, 1.0, torch.Generator().manual_seed(0))
    torch.testing.assert_close(y.sum(-1), torch.ones(40000, dtype=torch.float64))
    freq = torch.bincount(y.argmax(-1), minlength=3).double() / 40000
    torch.testing.assert_close(freq, logits[0].softmax(-1), atol=0.01, rtol=0)


@given(sizes, episode_lens, st.booleans(), st.integers(0, 2**16))
@settings(max_examples=10)
@torch.no_grad()
def test_skill_loss_against_a_loop(nk, lens, ea, seed):
    """Stage 1: mean over real (t, i) of -log p(a | tau, z) + beta * the KL entries' mean, the decoder
    stepped one row at a time on the same Gumbel sample."""
    N, Ke = nk
    cfg = small_config(ea, beta=0.3)
    agent, _ = make_agent(cfg, seed)
    b = make_batch(N, Ke, lens, ea, seed)
    B, T1 = b.filled.shape
    loss, info = odis.skill_loss(agent, b, torch.Generator().manual_seed(seed))
    u = torch.rand((B, T1 - 1, N, cfg.skill_dim), generator=torch.Generator().manual_seed(seed), dtype=torch.float64)
    logits = agent.skill_logits(b)[:, :-1]
    z = torch.softmax(logits - torch.log(-torch.log(u)), -1)                     # tau = 1
    z = torch.cat([z, torch.zeros_like(z[:, :1])], 1)
    obs = odis.observation_tokens(b, cfg)
    dec = slow_steps(agent.decoder, (*obs, z), lens, B, N, T1)
    ce = [nll(dec[k], int(b.actions[k])) for k in dec]
    kl = [sum(float(z[k][j]) * math.log(float(z[k][j]) * cfg.skill_dim) for j in range(cfg.skill_dim)) / cfg.skill_dim
          for k in dec]
    assert float(info["dec"]) == pytest.approx(np.mean(ce), rel=1e-7)
    assert float(info["kl"]) == pytest.approx(np.mean(kl), rel=1e-7)
    assert float(loss) == pytest.approx(np.mean(ce) + cfg.beta * np.mean(kl), rel=1e-7)


@given(sizes, episode_lens, st.booleans(), st.booleans(), st.integers(0, 2**16))
@settings(max_examples=10)
@torch.no_grad()
def test_policy_loss_against_a_loop(nk, lens, ea, double_q, seed):
    """Stage 2, step by step: the data's skill z = argmax q(z | s, a); y_t = r_t + gamma (1 - d_t)
    Q_tot^-(s_{t+1}, z*) with z* the online (double Q) or target argmax at t+1; TD over steps with a
    bootstrap; cons = mean over real steps of Q_tot(s_t, argmax Q) - Q_tot(s_t, z_t); dist = mean
    over real (t, i) of the frozen skill head's cross-entropy on x_t against z_t."""
    N, Ke = nk
    cfg = small_config(ea, double_q=double_q)
    agent, mixer = make_agent(cfg, seed)
    target, target_mixer = make_agent(cfg, seed + 7)
    b = make_batch(N, Ke, lens, ea, seed)
    B, T1 = b.filled.shape
    loss, info = odis.policy_loss(agent, mixer, target, target_mixer, b)
    obs = odis.observation_tokens(b, cfg)
    n_next = [min(n + 1, T1) for n in lens]
    x, x_tgt = (slow_steps(agent.obs_encoder, obs, n_next, B, N, T1),
                slow_steps(target.obs_encoder, obs, n_next, B, N, T1))
    labels = agent.skill_logits(b).argmax(-1)
    ally, en = b.state_ally, b.state_en
    mix = lambda m, qs, bb, t: float(m(torch.stack(qs)[None], ally[bb, t][None], en[bb, t][None])[0])
    td, cons, dist, n_td, n_real = 0.0, 0.0, [], 0, 0
    for bb in range(B):
        for t in range(lens[bb]):
            q = [agent.q_skill(x[bb, t, i]) for i in range(N)]
            chosen = [q[i][labels[bb, t, i]] for i in range(N)]
            greedy = [q[i].max() for i in range(N)]
            q_tot = mix(mixer, chosen, bb, t)
            cons += mix(mixer, greedy, bb, t) - q_tot
            n_real += 1
            dist += [nll(agent.skill_encoder.skill_head(x[bb, t, i]), int(labels[bb, t, i])) for i in range(N)]
            done = bool(b.terminated[bb, t])
            if not done and not b.avail[bb, t + 1].any():
                continue                                                         # no bootstrap: no TD term
            if done:
                y = float(b.reward[bb, t])
            else:
                nxt = []
                for i in range(N):
                    qt = target.q_skill(x_tgt[bb, t + 1, i])
                    nxt.append(qt[agent.q_skill(x[bb, t + 1, i]).argmax()] if double_q else qt.max())
                y = float(b.reward[bb, t]) + cfg.gamma * mix(target_mixer, nxt, bb, t + 1)
            td += (q_tot - y) ** 2
            n_td += 1
    want_td, want_cons, want_dist = td / max(n_td, 1), cons / n_real, np.mean(dist)
    assert float(info["td"]) == pytest.approx(want_td, rel=1e-7, abs=1e-10)
    assert float(info["cons"]) == pytest.approx(want_cons, rel=1e-7, abs=1e-10)
    assert float(info["dist"]) == pytest.approx(want_dist, rel=1e-7)
    want = want_td + cfg.coef_conservative * want_cons + cfg.coef_dist * want_dist
    assert float(loss) == pytest.approx(want, rel=1e-7)


# ----------------------------------------------------------------------------------------------
# which parameters each stage trains


def snapshot(module):
    return {k: v.detach().clone() for k, v in module.state_dict().items()}


def changed(before, module, prefix=""):
    return {k for k, v in module.state_dict().items() if k.startswith(prefix) and not torch.equal(v, before[k])}


def test_each_stage_trains_only_its_networks():
    """Stage 1 moves the skill encoder and decoder only; stage 2 the observation encoder, Q head and
    mixer only (the stage-1 networks frozen, no gradient), and the targets only at their copy."""
    args = learner_args(target_interval=2)
    learner = baselines.ODISLearner(small_config(pretrain_steps=1), args, torch.device("cpu"))
    nets, gen = learner.nets, torch.Generator().manual_seed(0)
    b = make_batch(3, 2, [4, 3, 2], dtype=torch.float32)
    skill = {f"{p}." for p in odis.ODISAgent.SKILL_PARTS}
    before = {k: snapshot(m) for k, m in nets.items()}
    learner.update(b, gen, 0)                                                    # stage 1
    moved = changed(before["agent"], nets["agent"])
    assert moved and all(any(k.startswith(p) for p in skill) for k in moved)
    assert {k.split(".")[0] for k in moved} == set(odis.ODISAgent.SKILL_PARTS)
    assert not changed(before["mixer"], nets["mixer"]) and not changed(before["target_agent"], nets["target_agent"])
    before = {k: snapshot(m) for k, m in nets.items()}
    learner.update(b, gen, 1)                                                    # stage 2, first update
    moved = changed(before["agent"], nets["agent"])
    assert {k.split(".")[0] for k in moved} == set(odis.ODISAgent.POLICY_PARTS)
    assert changed(before["mixer"], nets["mixer"])
    assert all(p.grad is None for p in nets["agent"].parts(odis.ODISAgent.SKILL_PARTS))
    assert (not changed(before["target_agent"], nets["target_agent"])
            and not changed(before["target_mixer"], nets["target_mixer"]))
    learner.update(b, gen, 2)                                                    # second of the stage: target copy
    for name in ("agent", "mixer"):
        for k, v in nets[name].state_dict().items():
            assert torch.equal(v, nets[f"target_{name}"].state_dict()[k]), (name, k)


# ----------------------------------------------------------------------------------------------
# acting


def stub_task(N: int, Ke: int):
    """What SkillPolicy reads of an envs.Task; observation = [own, other agents, entities] flat."""
    def split_obs(x):
        own, rest = x[..., :D_OWN], x[..., D_OWN:]
        oa, en = rest[..., :(N - 1) * D_OA], rest[..., (N - 1) * D_OA:]
        return own, oa.unflatten(-1, (N - 1, D_OA)), en.unflatten(-1, (Ke, D_EN))
    return types.SimpleNamespace(n_agents=N, n_entities=Ke, split_obs=split_obs,
                                 obs_dim=D_OWN + (N - 1) * D_OA + Ke * D_EN)


@given(sizes, st.integers(1, 3), st.integers(1, 5), st.booleans(), st.booleans(), st.integers(0, 2**16))
@settings(max_examples=10)
def test_acting_picks_available_actions_as_the_batch_pass_does(nk, E, T, ea, agent_id, seed):
    """The policy only picks available actions, and over an episode it picks the actions of the
    batch pass (`ODISLearner.unroll`: greedy skill, then the decoder) given what it saw and did (with and
    without the agent-id option)."""
    N, Ke = nk
    cfg = small_config(ea, agent_id=agent_id)
    agent, _ = make_agent(cfg, seed, torch.float32)
    task, A = stub_task(N, Ke), N_BASE + (Ke if ea else 0)
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(E, T, N, task.obs_dim, generator=g)
    avail = (torch.rand(E, T, N, A, generator=g) < 0.4)
    avail[..., 0] |= ~avail.any(-1)                                              # at least one available action
    policy = baselines.SkillPolicy(agent, task, torch.device("cpu"))
    policy.reset(E)
    acts = []
    for t in range(T):
        a = policy.act(obs[:, t].numpy(), None, avail[:, t].numpy(), t, np.ones(E, bool))
        assert avail[:, t].gather(-1, torch.as_tensor(a)[..., None]).all()
        acts.append(torch.as_tensor(a))
    actions = torch.stack(acts, 1)                                               # [E, T, N]
    own, oa, en = task.split_obs(obs)
    pad = lambda x: torch.cat([x, torch.zeros_like(x[:, :1])], 1)               # + a bootstrap slot
    b = stairs.Batch(pad(own), pad(oa), pad(en), torch.zeros(E, T + 1, N, D_SA), torch.zeros(E, T + 1, Ke, D_SE),
                     pad(actions), pad(avail), torch.zeros(E, T + 1), torch.zeros(E, T + 1, dtype=torch.bool),
                     torch.arange(T + 1)[None].expand(E, -1) < T)
    logits = agent.greedy_logits(b)[:, :T]
    torch.testing.assert_close(stairs.masked_max(logits, avail)[1], actions)


def test_config_refuses_what_it_does_not_implement():
    with pytest.raises(ValueError, match="c_step must be 1"):
        small_config(c_step=2)
    with pytest.raises(ValueError, match="mixer must be one of qatten, mt_qattn"):
        small_config(mixer="qmix")
    with pytest.raises(ValueError, match="skill_dim must be an integer >= 2"):
        small_config(skill_dim=1)


# ----------------------------------------------------------------------------------------------
# the trainer: both stages end to end, resume across the stage boundary

TINY = ["--task-set", "cn", "--quality", "expert", "--episodes", "12", "--eval-episodes", "3", "--batch-size", "4",
        "--eval-interval", "0", "--threads", "1", "--algo", "odis", "--cfg", "pretrain_steps=3"]


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("data")


def run_params(run_root):
    (seed_dir,) = run_root.glob("*/seed0")
    return torch.load(seed_dir / "ckpt.pt", weights_only=True), seed_dir


@pytest.mark.train
def test_cli_trains_both_stages_and_writes_the_run(tmp_path, data_dir):
    """`python train.py --algo odis` on the tiny CN world: 3 pre-training updates, then 2 steps over the
    2 training tasks; metrics.jsonl has the pre-training stage's records (skill-discovery terms, no TD)
    and then the main stage's (TD, conservative and consistency terms), the table has every task; the
    pre-training stage's last record and summary.json carry the skill diagnostics."""
    out = subprocess.run([sys.executable, str(ROOT / "train.py"), *TINY, "--steps", "2", "--data-dir", str(data_dir),
                          "--out", str(tmp_path)], capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert out.returncode == 0, out.stderr[-3000:]
    ckpt, seed_dir = run_params(tmp_path)
    assert ckpt["update"] == 3 + 2 * 2 and ckpt["config"]["pretrain_steps"] == 3
    recs = [r for r in map(json.loads, (seed_dir / "metrics.jsonl").read_text().splitlines()) if "loss" in r]
    pre, main = [r for r in recs if r.get("stage") == "pretrain"], [r for r in recs if "stage" not in r]
    assert [r["update"] for r in pre] == [3] and {"dec", "kl"} <= set(pre[0]) and "td" not in pre[0]
    assert [r["update"] for r in main] == [7] and {"td", "cons", "dist"} <= set(main[0])
    assert main[0]["loss"] == pytest.approx(main[0]["td"] + 5 * main[0]["cons"] + 5 * main[0]["dist"], rel=1e-5)
    for t in ("cn-2", "cn-3", "cn-4", "cn-5"):
        assert f"| {t} |" in out.stdout
    for f in ("config.json", "learning_curve.png", "summary.json"):
        assert (seed_dir / f).stat().st_size > 0
    assert {"label_entropy", "dec_skill_sens", "dec_skill_tv"} <= set(pre[0]) and "greedy_mismatch" not in pre[0]
    diag = json.loads((seed_dir / "summary.json").read_text())["odis_diagnostics"]    # the final networks, per task
    assert set(diag) == {"cn-2", "cn-4"}
    for d in diag.values():
        assert len(d["label_share"]) == 3 and sum(d["label_share"]) == pytest.approx(1.0)
        assert all(0 <= d[k] <= 1 for k in ("label_entropy", "greedy_mismatch", "dec_skill_sens", "dec_skill_tv"))


@pytest.mark.train
def test_resume_across_the_stage_boundary_gives_the_same_weights(tmp_path, data_dir, monkeypatch):
    """Training straight through (3 pre-training updates + 2 steps x 2 tasks) equals stopping at update 2,
    inside the pre-training stage, and resuming to the end; the stopped weights differ from the final ones."""
    common = [*TINY, "--data-dir", str(data_dir), "--save-interval", "1", "--steps", "2"]
    train.main([*common, "--out", str(tmp_path / "a")])
    save = train.Run.save

    def save_and_keep(run):
        save(run)
        if run.update == 2:
            shutil.copy(run.ckpt, tmp_path / "mid.pt")
    monkeypatch.setattr(train.Run, "save", save_and_keep)
    train.main([*common, "--out", str(tmp_path / "b")])
    monkeypatch.setattr(train.Run, "save", save)
    _, seed_b = run_params(tmp_path / "b")
    shutil.copy(tmp_path / "mid.pt", seed_b / "ckpt.pt")
    mid = torch.load(seed_b / "ckpt.pt", weights_only=True)
    assert mid["update"] == 2
    train.main([*common, "--resume", str(seed_b / "ckpt.pt")])
    a, _ = run_params(tmp_path / "a")
    b, _ = run_params(tmp_path / "b")
    assert a["update"] == b["update"] == 7
    for key in ("model", "mixer", "target_model", "target_mixer"):
        for name, value in a[key].items():
            assert torch.equal(value, b[key][name]), (key, name)
    for stage in ("pretrain", "train"):
        assert a["optimizer"][stage]["state"].keys() == b["optimizer"][stage]["state"].keys()
    assert not all(torch.equal(v, mid["model"][k]) for k, v in a["model"].items())
    assert not all(torch.equal(v, mid["mixer"][k]) for k, v in a["mixer"].items())   # the main stage trained it


def test_agent_id_is_i_plus_1_in_binary_most_significant_bit_first():
    cfg = small_config(agent_id=True, last_action=False)
    own, _ = odis.observation_features(torch.zeros(2, 3, D_OWN), torch.zeros(2, 3, 1, D_EN), None, None, cfg)
    assert own[0, :, D_OWN:].tolist() == [[0, 0, 0, 1], [0, 0, 1, 0], [0, 0, 1, 1]] and torch.equal(own[0], own[1])
    with pytest.raises(ValueError, match="16 agents need more than id_length=4 bits"):
        odis.observation_features(torch.zeros(16, D_OWN), torch.zeros(16, 1, D_EN), None, None, cfg)


@torch.no_grad()
def test_bf16_losses_are_the_fp32_losses_to_bf16_accuracy():
    cfg = small_config()
    agent, mixer = make_agent(cfg, 0, torch.float32)
    b = make_batch(3, 3, [5, 3], seed=1, dtype=torch.float32)
    for loss in (lambda p: odis.skill_loss(agent, b, torch.Generator().manual_seed(0), p)[0],
                 lambda p: odis.policy_loss(agent, mixer, agent, mixer, b, p)[0]):
        assert float(loss("bf16")) == pytest.approx(float(loss("fp32")), rel=0.05)


@pytest.mark.parametrize("flags, message", [
    (dict(public_code=True), "--public-code selects STAIRS-Former's public-code variants"),
    (dict(overlap=True), "--overlap"),
    (dict(cfg=["skill_dims=4"]), "KEY one of skill_dim, embed_dim"),
    (dict(cfg=["c_step=2"]), "c_step must be 1"),
])
def test_bad_arguments_name_the_problem(flags, message):
    with pytest.raises(learners.RunError, match=message):
        algorithms.model_config(run_args(**flags), stub_sizes("smax"))


def stub_sizes(env: str):
    """What ODISLearner.config reads of an envs.Task."""
    return types.SimpleNamespace(env=env, continuous=False, d_own=D_OWN, d_oa=D_OA, d_en=D_EN, n_base_actions=N_BASE,
                                 entity_actions=env != "grid", d_state_ally=D_SA, d_state_en=D_SE)


def run_args(**flags):
    """What ODISLearner.config reads of train.Args."""
    return types.SimpleNamespace(**{**dict(public_code=False, obs_norm=False, overlap=False, cfg=[], algo="odis",
                                           task_set="cn"), **flags})


def test_the_skill_encoder_reads_the_previous_joint_action_on_starcraft():
    """As the authors' worlds: their StarCraft state carries the last actions (added to SMAX's state;
    the real SMAC's has them already), their CN state not."""
    assert algorithms.model_config(run_args(), stub_sizes("smax")).state_last_action
    for env in ("smac", "grid"):
        assert not algorithms.model_config(run_args(), stub_sizes(env)).state_last_action
    assert algorithms.model_config(run_args(cfg=["state_last_action=true"]), stub_sizes("grid")).state_last_action


@needs_shared(ODIS_3M, "the authors' ODIS SMAC 3m medium dataset")
def test_skill_discovery_fits_the_authors_3m_data():
    """On the real SMAC token layout (the authors' 3m medium file, whose state already holds the last
    actions): the actions have n_base + 3 logits, and ten skill-discovery updates on one batch lower
    the decoder's cross-entropy."""
    task = envs.get_task("3m", "smac")
    store = datasets.EpisodeStore(task, datasets.load_dataset(ODIS_3M, task), torch.device("cpu"))
    cfg = baselines.ODISLearner.config(run_args(task_set="marine_easy"), task)
    assert not cfg.state_last_action
    torch.manual_seed(0)
    learner = baselines.ODISLearner(dataclasses.replace(cfg, embed_dim=16, pretrain_steps=10, lr=3e-3),
                                    learner_args(80), torch.device("cpu"))
    b, gen = store.batch(np.arange(4)), torch.Generator().manual_seed(0)
    first = float(learner.update(b, gen, 0)[0]["dec"])
    for update in range(1, 10):
        last = float(learner.update(b, gen, update)[0]["dec"])
    assert last < first - 0.25
    assert learner.unroll(b).shape[-1] == task.n_actions == 9


@pytest.mark.parametrize("depth", [2, 1])
def test_parameter_counts_are_the_authors_up_to_the_qkv_biases(depth):
    """The networks at the authors' configuration (SMAC marine sizes, agent id on) against their
    odis_agent.py's layer shapes: own token 5 + 4 id bits + 7 action features, ally 5, enemy 5 + 1;
    state ally 4 + 7 + 7 (action, previous action), enemy 3 + 1; D = 64, FFN 4D, Z = 3, 6 base actions.
    Their transformer layers' q/k/v have no bias, stairs.SpatialLayer's have: 3D more per layer. depth 2
    is the STAIRS-Former repository's odis.yaml, 1 the original ODIS repository's."""
    D, Z, A0 = 64, 3, 6
    lin = lambda i, o, bias=True: i * o + (o if bias else 0)
    block = 3 * lin(D, D, False) + lin(D, D) + 2 * 2 * D + lin(D, 4 * D) + lin(4 * D, D)  # attention, 2 LayerNorms, FFN
    trunk = lin(16, D) + lin(5, D) + lin(6, D) + depth * block + lin(D, D)             # embeddings, layers, toprobs
    authors = {"skill_encoder": lin(18, D) + lin(4, D) + 2 * lin(D, 8) + lin(D, Z),   # StateEncoder + Encoder
               "decoder": trunk + lin(Z, D) + lin(2 * D, A0), "obs_encoder": trunk, "q_skill": lin(D, Z)}
    cfg = odis.ODISConfig(d_own=5, d_oa=5, d_en=5, n_base_actions=A0, d_state_ally=4, d_state_en=3, agent_id=True,
                          depth=depth)
    agent = odis.ODISAgent(cfg)
    bias = {"decoder": depth * 3 * D, "obs_encoder": depth * 3 * D}
    for part, n in authors.items():
        assert stairs.count_parameters(getattr(agent, part)) == n + bias.get(part, 0), part
    if depth == 2:
        assert sum(authors.values()) == 215_324                                       # tools/bench.py params' reference


# ----------------------------------------------------------------------------------------------
# diagnostics (odis.skill_diagnostics): known answers on hand-set networks


def first_skill_encoder(agent):
    """Zero the skill head's weights and bias 1 on skill 0: every row is labelled skill 0."""
    with torch.no_grad():
        head = agent.skill_encoder.skill_head
        head.weight.zero_(), head.bias.zero_(), head.bias[0].fill_(1.0)


def test_label_shares_and_entropy_of_known_labels():
    real = torch.tensor([[True, True, False]])                                  # [B=1, T=3]: 2 real steps
    labels = torch.tensor([[[0, 1], [1, 1], [2, 2]]])                           # [1, 3, N=2]: the last step not real
    shares = odis.label_shares(labels, real, 3)
    assert shares.tolist() == [0.25, 0.75, 0.0]
    assert float(odis.share_entropy(shares)) == pytest.approx(-(0.25 * math.log(0.25) + 0.75 * math.log(0.75))
                                                              / math.log(3))
    assert float(odis.share_entropy(torch.tensor([1.0, 0.0, 0.0]))) == 0.0
    assert float(odis.share_entropy(torch.full((4,), 0.25))) == pytest.approx(1.0)
    # argmax 0 1 / 2 1 / -
    q = torch.tensor([[[[1.0, 0, 0], [0, 2, 0]], [[0, 0, 3], [0, 1, 0]], [[0, 0, 0], [9, 0, 0]]]])
    assert float(odis.greedy_mismatch(q, labels, real)) == 0.25                 # one real row of four (step 1, agent 0)


def test_skill_sensitivity_of_known_logits():
    """Two skills, one row where skill 1 moves the greedy available action, one where it moves only an
    unavailable action's logit, one not real."""
    logits = torch.tensor([[[[[2.0, 1, 0]], [[2.0, 1, 0]], [[0.0, 0, 0]]]],
                           [[[[0.0, 1, 0]], [[2.0, 1, 5]], [[0.0, 9, 0]]]]])    # [Z=2, B=1, T=3, N=1, A=3]
    avail = torch.tensor([[[[True, True, True]], [[True, True, False]], [[True, True, True]]]])
    labels, real = torch.zeros(1, 3, 1, dtype=torch.long), torch.tensor([[True, True, False]])
    sens, tv = odis.skill_sensitivity(logits, avail, labels, real)
    assert float(sens) == 0.5
    p0, p1 = torch.tensor([2.0, 1, 0]).softmax(0), torch.tensor([0.0, 1, 0]).softmax(0)
    assert float(tv) == pytest.approx(0.5 * float(0.5 * (p0 - p1).abs().sum()))   # the second row: same over A 0, 1
    assert odis.skill_sensitivity(logits, avail, torch.ones_like(labels), real)[0] == 0.5   # either skill as the label


@pytest.mark.parametrize("ea", [True, False])
def test_diagnostics_of_an_encoder_with_one_skill_and_a_decoder_that_ignores_it(ea):
    """Skill head labelling every row skill 0: shares [1, 0, 0], entropy 0; the decoder's skill
    embedding zeroed: no skill changes its action (sens 0, TV 0); then, with a skill embedding that
    makes each one-hot skill raise one base action by a large margin (all available), every real row
    changes with the skill (sens 1). Q favouring skill 1 everywhere: every row mismatches its label 0."""
    cfg = small_config(ea)
    agent, _ = make_agent(cfg, 0, torch.float32)
    b = make_batch(3, 2, [4, 2, 3], ea, dtype=torch.float32)
    first_skill_encoder(agent)
    with torch.no_grad():
        agent.decoder.W_z.weight.zero_(), agent.decoder.W_z.bias.zero_()
        agent.q_skill.weight.zero_(), agent.q_skill.bias.copy_(torch.tensor([0.0, 1.0, 0.0]))
    d = odis.skill_diagnostics(agent, b)
    assert [float(d[f"label_share{k}"]) for k in range(3)] == [1.0, 0.0, 0.0]
    assert float(d["label_entropy"]) == 0.0 and float(d["greedy_mismatch"]) == 1.0
    assert float(d["dec_skill_sens"]) == 0.0 and float(d["dec_skill_tv"]) == 0.0
    D = cfg.embed_dim
    with torch.no_grad():                                       # s = W_z z = 100 e_k; logit of base action k gets s_k
        agent.decoder.W_z.weight.copy_(100 * torch.eye(D, cfg.skill_dim))
        agent.decoder.head.weight[:, D:].copy_(torch.eye(N_BASE, D))
    b = b._replace(avail=torch.ones_like(b.avail))
    d = odis.skill_diagnostics(agent, b, policy=False)
    assert "greedy_mismatch" not in d and float(d["dec_skill_sens"]) == 1.0 and float(d["dec_skill_tv"]) > 0.9


def test_diagnostics_consume_no_randomness_and_leave_the_update_unchanged():
    """An update that logs the diagnostics (update 19, DIAGNOSE_EVERY = train.LOG_EVERY) trains the
    same weights and loss terms from the same generator state as the same update without them, in
    both stages, and leaves the global and the update's generators where they were."""
    assert baselines.ODISLearner.DIAGNOSE_EVERY == train.LOG_EVERY
    b = make_batch(3, 2, [4, 3, 2], dtype=torch.float32)
    for pretrain in (100, 0):                                                    # stage 1, stage 2
        runs = []
        for diagnose in (True, False):
            torch.manual_seed(0)
            learner = baselines.ODISLearner(small_config(pretrain_steps=pretrain), learner_args(80),
                                            torch.device("cpu"))
            learner.DIAGNOSE_EVERY = 20 if diagnose else 10 ** 9
            gen = torch.Generator().manual_seed(1)
            info, gnorm = learner.update(b, gen, 19)
            runs.append((info, gnorm, snapshot(learner.nets), gen.get_state(), torch.get_rng_state()))
        (info_a, g_a, w_a, s_a, r_a), (info_b, g_b, w_b, s_b, r_b) = runs
        assert {"label_entropy", "dec_skill_sens", "dec_skill_tv"} <= set(info_a) and "dec_skill_sens" not in info_b
        assert ("greedy_mismatch" in info_a) == (pretrain == 0)
        assert all(torch.equal(info_a[k], info_b[k]) for k in info_b) and torch.equal(g_a, g_b)
        assert all(torch.equal(w_a[k], w_b[k]) for k in w_b)
        assert torch.equal(s_a, s_b) and torch.equal(r_a, r_b)
