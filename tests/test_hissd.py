"""Executable specification of models/hissd.py (HiSSD, as its authors' code specifies it: the module docstring).

Properties over hypothesis-drawn sizes and oracles (fast == an obvious per-sample loop), in float64:
the networks are equivariant over agents, other-agent tokens and entities and run on any N, Ke with
one set of weights; the batched unrolls equal a per-agent step loop; every loss term (action loss,
contrastive loss, expectile value loss, next-state prediction, VQ commitment, the codebook's nearest
code and EMA step, the advantage weight) equals its loop oracle; each objective trains only its own
parameters (stop-gradients: the positive, the negatives, the planner's weight); the stages, the
target copies and the checkpoint; acting picks only available actions. The tests marked train run
the trainer's command line on the tiny grid-CN data, through the pre-training stage and a resume
across the stage boundary.
"""
import math
import signal

import pytest
import torch
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from test_stairs import SIZES, close, episodes_st, make_batch, randn, seeds

import stairs
import train
from models import hissd
from training import algorithms, baselines, learners

torch.set_num_threads(1)

SMALL = dict(embed_dim=8, hidden=8, n_codes=6, code_dim=3, attn_dim=4, mixer_dim=4, mixer_entity_dim=4,
             hypernet_dim=4)
ARGS = learners.TrainingConfig(target_interval=3)


def make_config(**overrides) -> hissd.HissdConfig:
    return hissd.HissdConfig(**{**SIZES, **SMALL, **overrides})


def make_learner(seed=0, **overrides) -> baselines.HissdLearner:
    """A learner in float64 whose target networks differ from the online ones (so they matter)."""
    torch.manual_seed(seed)
    learner = baselines.HissdLearner(make_config(**overrides), ARGS, torch.device("cpu"))
    for net in learner.nets.values():
        net.double()
    with torch.no_grad():
        for name in ("target_task_skill", "target_value", "target_mixer"):
            for p in learner.nets[name].parameters():
                p.add_(0.1 * torch.randn_like(p))
    return learner


def batch_of(cfg, episodes, N, Ke, seed):
    return make_batch(cfg, episodes, N, N - 1, Ke, seed)


def params_of(module) -> dict:
    return {n: p.detach().clone() for n, p in module.named_parameters()}


# ----------------------------------------------------------------------------------------------
# tokens


@given(B=st.integers(1, 3), N=st.integers(1, 4), Ke=st.integers(0, 4), entity=st.booleans(), seed=seeds)
def test_action_features_are_the_authors_summary(B, N, Ke, entity, seed):
    """Oracle: own part = one-hot of a base action + "acted on an entity" bit, entity part = 1 on the
    entity acted on; the previous action is none (-1, all zeros) at t = 0 and the one of t - 1 after."""
    cfg = make_config(entity_actions=entity)
    gen = torch.Generator().manual_seed(seed)
    A = cfg.n_base_actions + (Ke if entity else 0)
    actions = torch.randint(0, A, (B, 3, N), generator=gen)
    prev = hissd.last_actions(actions)
    assert (prev[:, 0] == -1).all() and torch.equal(prev[:, 1:], actions[:, :-1])
    own_x, ent = hissd.action_features(prev, cfg.n_base_actions, Ke, entity)
    for idx in torch.cartesian_prod(*(torch.arange(s) for s in prev.shape)).tolist():
        a = int(prev[tuple(idx)])
        want_own, want_ent = torch.zeros(cfg.n_base_actions + 1), torch.zeros(Ke)
        if 0 <= a < cfg.n_base_actions:
            want_own[a] = 1
        elif a >= cfg.n_base_actions:
            want_own[-1], want_ent[a - cfg.n_base_actions] = 1, 1
        assert torch.equal(own_x[tuple(idx)], want_own) and torch.equal(ent[tuple(idx)], want_ent)


# ----------------------------------------------------------------------------------------------
# permutation equivariance and variable entity counts


def permuted(batch: stairs.Batch, cfg, pa, po, pe) -> stairs.Batch:
    """The batch with agents reordered by pa, every agent's other-agent tokens by po and the entities
    by pe (their actions renumbered: entity pe[j] is now entity j)."""
    nb = cfg.n_base_actions
    inv = torch.argsort(pe)
    a = batch.actions[:, :, pa]
    a = torch.where(a >= nb, nb + inv[(a - nb).clamp(min=0)], a)
    avail = batch.avail[:, :, pa]
    avail = torch.cat([avail[..., :nb], avail[..., nb:][..., pe]], -1)
    return batch._replace(own=batch.own[:, :, pa], oa=batch.oa[:, :, pa][:, :, :, po],
                          en=batch.en[:, :, pa][:, :, :, pe], state_ally=batch.state_ally[:, :, pa],
                          state_en=batch.state_en[:, :, pe], actions=a, avail=avail)


@settings(max_examples=10)
@given(episodes=episodes_st, N=st.integers(1, 3), Ke=st.integers(1, 3), seed=seeds)
def test_networks_are_equivariant_over_agents_allies_and_entities(episodes, N, Ke, seed):
    """Reordering agents, each agent's other-agent tokens and the entities (their actions renumbered)
    reorders the logits (entity actions with their entities), the common-skill codes, the values and the
    next-state predictions the same way, and leaves the mixed values unchanged."""
    learner = make_learner(seed)
    cfg, agent = learner.cfg, learner.policy
    batch = batch_of(cfg, episodes, N, Ke, seed)
    gen = torch.Generator().manual_seed(seed)
    pa, po, pe = (torch.randperm(n, generator=gen) for n in (N, N - 1, Ke))
    pb = permuted(batch, cfg, pa, po, pe)
    tok, ptok = hissd.batch_tokens(batch, cfg), hissd.batch_tokens(pb, cfg)
    u, pu = hissd.unroll_policy(agent, tok), hissd.unroll_policy(agent, ptok)
    nb = cfg.n_base_actions
    want = u.logits[:, :, pa]
    close(pu.logits, torch.cat([want[..., :nb], want[..., nb:][..., pe]], -1))
    token_order = torch.cat([torch.tensor([0]), 1 + po, N + pe])                  # own, others, entities
    assert torch.equal(pu.idx, u.idx[:, :, pa][:, :, :, token_order])
    v, pv = hissd.unroll_value(learner.nets["value"], tok), hissd.unroll_value(learner.nets["value"], ptok)
    close(pv, v[:, :, pa])
    mix = lambda b, x: stairs.mix(learner.nets["mixer"], x, b.state_ally, b.state_en)
    close(mix(pb, pv), mix(batch, v))
    ally, ent = hissd.unroll_predictor(agent.planner.predictor, u.skill, tok)
    pally, pent = hissd.unroll_predictor(agent.planner.predictor, pu.skill, ptok)
    close(pally, ally[:, :, pa])
    close(pent, ent[:, :, pe])


def step_loop(agent: hissd.HissdAgent, tok: hissd.Tokens, b: int, i: int) -> torch.Tensor:
    """Oracle: agent i of episode b alone, one decision step after another from zero histories -> logits [T1, A]."""
    h_plan, h_dec = agent.initial_history(1)
    out = []
    for t in range(tok.own.shape[1]):
        q, plan, h_dec, _ = agent.step(tok.own[b:b + 1, t, i], tok.oa[b:b + 1, t, i], tok.en[b:b + 1, t, i],
                                       h_plan, h_dec)
        h_plan = plan.h
        out.append(q[0])
    return torch.stack(out)


@settings(max_examples=5)
@given(seed=seeds)
def test_one_set_of_weights_trains_and_acts_on_3m_and_5m_sized_batches(seed):
    """Variable entity counts: one learner updates on a 3m-sized (N = Ke = 3) and a 5m-sized (N = Ke = 5)
    batch in turn; the second task's contrastive term then has the first's negatives (and the term is
    > 0), and after training the batched unroll equals the per-agent step loop on both sizes (at the
    stored steps: the unroll skips the others)."""
    learner = make_learner(seed)
    cfg, gen = learner.cfg, torch.Generator().manual_seed(seed)
    b3 = batch_of(cfg, [(3, True, False), (2, False, True)], 3, 3, seed)
    b5 = batch_of(cfg, [(2, True, False), (4, False, True)], 5, 5, seed + 1)
    info3, _ = learner.update(b3, gen, 0)
    info5, _ = learner.update(b5, gen, 1)
    assert float(info3["ssl"]) == 0.0 and float(info5["ssl"]) > 0.0
    assert set(learner.stored) == {"3,3", "5,5"}
    for batch in (b3, b5):
        tok = hissd.batch_tokens(batch, cfg)
        logits = learner.unroll(batch)
        B, T1, N, A = logits.shape
        assert A == cfg.n_base_actions + batch.en.shape[3]
        for b in range(B):
            stored = int(batch.filled[b].sum()) + 1
            for i in range(N):
                close(logits[b, :stored, i], step_loop(learner.policy, tok, b, i)[:stored])


@settings(max_examples=10)
@given(episodes=episodes_st, N=st.integers(1, 3), Ke=st.integers(1, 3), seed=seeds)
def test_skipping_finished_episodes_changes_no_stored_step(episodes, N, Ke, seed):
    """A batch sorted by length (`by_length`) is unrolled over the episodes still stored at each step
    only; at every stored step (t <= length) the policy, value and predictor outputs are those of the
    unroll over every row and step, and zero after."""
    learner = make_learner(seed)
    cfg, agent = learner.cfg, learner.policy
    batch = hissd.by_length(batch_of(cfg, episodes, N, Ke, seed))
    tok = hissd.batch_tokens(batch, cfg)
    full = tok._replace(live=None)
    lens = batch.filled.sum(1)
    assert tok.live == [int((lens >= t).sum()) for t in range(batch.filled.shape[1])]
    stored = (torch.arange(batch.filled.shape[1])[None] <= lens[:, None])             # [B, T1]
    u, uf = hissd.unroll_policy(agent, tok), hissd.unroll_policy(agent, full)
    close(u.logits[stored], uf.logits[stored])
    assert (u.logits[~stored] == 0).all() and torch.equal(u.idx[stored], uf.idx[stored])
    close(hissd.unroll_value(learner.nets["value"], tok)[stored],
          hissd.unroll_value(learner.nets["value"], full)[stored])
    (a, e), (af, ef) = (hissd.unroll_predictor(agent.planner.predictor, x.skill, k) for x, k in ((u, tok), (uf, full)))
    real = batch.filled[:, :-1]
    close(a[real], af[real])
    close(e[real], ef[real])


# ----------------------------------------------------------------------------------------------
# the loss terms against loops


@given(episodes=episodes_st, N=st.integers(1, 3), A=st.integers(2, 5), seed=seeds)
def test_action_loss_is_the_mean_cross_entropy_over_real_rows(episodes, N, A, seed):
    gen = torch.Generator().manual_seed(seed)
    B, T1 = len(episodes), max(n for n, _, _ in episodes) + 1
    logits, actions = randn(gen, B, T1, N, A), torch.randint(0, A, (B, T1, N), generator=gen)
    filled = torch.zeros(B, T1, dtype=torch.bool)
    for b, (n, _, _) in enumerate(episodes):
        filled[b, :n] = True
    terms = [-math.log(math.exp(logits[b, t, i, actions[b, t, i]]) / logits[b, t, i].exp().sum())
             for b in range(B) for t in range(T1) for i in range(N) if filled[b, t]]
    close(hissd.action_loss(logits, actions, filled), torch.tensor(sum(terms) / len(terms), dtype=torch.float64))


@given(M=st.integers(1, 4), P=st.integers(1, 5), D=st.integers(1, 4), seed=seeds)
def test_contrastive_loss_is_infonce_with_the_bilinear_score(M, P, D, seed):
    """-log exp(a W p) / (exp(a W p) + sum_k exp(a W n_k)), averaged over anchors."""
    gen = torch.Generator().manual_seed(seed)
    a, p, n, W = randn(gen, M, D), randn(gen, M, D), randn(gen, P, D), randn(gen, D, D)
    score = lambda x, y: float(x @ W @ y)
    want = sum(-score(a[m], p[m]) + math.log(math.exp(score(a[m], p[m]))
                                             + sum(math.exp(score(a[m], n[k])) for k in range(P)))
               for m in range(M)) / M
    close(hissd.contrastive_loss(a, p, n, W), torch.tensor(want, dtype=torch.float64))


@given(B=st.integers(1, 3), T=st.integers(1, 4), e=st.floats(0.05, 0.95), seed=seeds)
def test_expectile_value_loss_is_the_authors_mean_weight_times_mean_square(B, T, e, seed):
    gen = torch.Generator().manual_seed(seed)
    delta, mask = randn(gen, B, T), torch.rand(B, T, generator=gen) < 0.7
    cells = [(b, t) for b in range(B) for t in range(T) if mask[b, t]]
    if not cells:
        assert float(hissd.expectile_value_loss(delta, mask, e)) == 0.0
        return
    w = sum(abs(e - (1.0 if delta[c] < 0 else 0.0)) for c in cells) / len(cells)
    sq = sum(float(delta[c]) ** 2 for c in cells) / len(cells)
    close(hissd.expectile_value_loss(delta, mask, e), torch.tensor(w * sq, dtype=torch.float64))


@given(B=st.integers(1, 3), T=st.integers(1, 3), N=st.integers(1, 3), Ke=st.integers(1, 3), seed=seeds)
def test_prediction_and_commitment_losses_against_loops(B, T, N, Ke, seed):
    gen = torch.Generator().manual_seed(seed)
    ap, at, ep, et = randn(gen, B, T, N, 4), randn(gen, B, T, N, 4), randn(gen, B, T, Ke, 2), randn(gen, B, T, Ke, 2)
    mask = torch.rand(B, T, generator=gen) < 0.7
    cells = [(b, t) for b in range(B) for t in range(T) if mask[b, t]]
    per = lambda b, t: float(((ap[b, t] - at[b, t]) ** 2).mean() + ((ep[b, t] - et[b, t]) ** 2).mean())
    want = sum(per(*c) for c in cells) / max(len(cells), 1)
    close(hissd.prediction_loss(ap, at, ep, et, mask), torch.tensor(want, dtype=torch.float64))
    z, code = randn(gen, B, T, N, 2, 3), randn(gen, B, T, N, 2, 3)
    want = sum(float(((z[c] - code[c]) ** 2).mean()) for c in cells) / max(len(cells), 1)
    close(hissd.commitment_loss(z, code, mask), torch.tensor(want, dtype=torch.float64))


@given(B=st.integers(1, 3), T=st.integers(1, 3), seed=seeds)
def test_advantage_weight_is_the_clamped_exponential_of_the_mean_advantage(B, T, seed):
    gen = torch.Generator().manual_seed(seed)
    adv, mask = 0.5 * randn(gen, B, T), torch.rand(B, T, generator=gen) < 0.7
    cells = [float(adv[b, t]) for b in range(B) for t in range(T) if mask[b, t]]
    mean = sum(cells) / len(cells) if cells else 0.0
    close(hissd.advantage_weight(adv, mask, 10.0, 100.0),
          torch.tensor(min(math.exp(10 * mean), 100.0), dtype=torch.float64))


@given(M=st.integers(1, 12), n_codes=st.integers(1, 5), C=st.integers(1, 3), seed=seeds)
def test_codebook_nearest_code_and_ema_step_against_loops(M, n_codes, C, seed):
    """Nearest code by Euclidean distance; the EMA step per code k: n_k = max(count, 1),
    cluster_k <- d cluster_k + (1 - d) n_k, avg_k <- d avg_k + (1 - d) sum of its vectors,
    code_k = avg_k / ((cluster_k + eps) / (sum cluster + n_codes eps) * sum cluster)."""
    torch.manual_seed(seed)
    book = hissd.Codebook(make_config(n_codes=n_codes, code_dim=C)).double()
    with torch.no_grad():
        book.cluster_size.copy_(torch.rand(n_codes, dtype=torch.float64))
    gen = torch.Generator().manual_seed(seed)
    z = randn(gen, M, C)
    code, idx = book.quantise(z)
    for m in range(M):
        d = [float(((z[m] - book.weight[k]) ** 2).sum()) for k in range(n_codes)]
        assert d[int(idx[m])] == min(d) and torch.equal(code[m], book.weight[int(idx[m])])
    d_, eps = book.decay, book.eps
    cluster = [d_ * float(book.cluster_size[k]) + (1 - d_) * max(int((idx == k).sum()), 1) for k in range(n_codes)]
    avg = [d_ * book.embed_avg[k] + (1 - d_) * z[idx == k].sum(0) for k in range(n_codes)]
    total = sum(cluster)
    want = torch.stack([avg[k] / ((cluster[k] + eps) / (total + n_codes * eps) * total) for k in range(n_codes)])
    book.ema_update(z, idx)
    close(book.cluster_size, torch.tensor(cluster, dtype=torch.float64))
    close(book.weight, want)


@settings(max_examples=10)
@given(episodes=episodes_st, N=st.integers(1, 3), Ke=st.integers(1, 3), seed=seeds)
def test_value_loss_and_planner_weight_against_per_step_loops(episodes, N, Ke, seed):
    """The value term's delta_t = V_tot(t) - r_t - gamma (1 - term_t) V_tot(t+1; target) on the TD steps, and
    the planner's advantage r_t + gamma (1 - term_t) V_tot(skill tokens of t+1; target) - V_tot(t), each mixed
    step by step; the planner loss is weight * (prediction + commitment) with the prediction targets
    [s_{t+1}, summary of a_t] at the real steps."""
    learner = make_learner(seed)
    cfg, nets, agent = learner.cfg, learner.nets, learner.policy
    batch = batch_of(cfg, episodes, N, Ke, seed)
    tok = hissd.batch_tokens(batch, cfg)
    B, T1 = batch.filled.shape
    m_td = stairs.td_mask(batch.filled, batch.terminated, batch.avail)

    def mixed(mixer, v, b, t):
        return float(mixer(v[b, t][None], batch.state_ally[b, t][None], batch.state_en[b, t][None]))

    def y(v_next, b, t):
        return (float(batch.reward[b, t])
                + cfg.gamma * (1 - float(batch.terminated[b, t])) * mixed(nets["target_mixer"], v_next, b, t + 1))

    with torch.no_grad():
        v, vt = hissd.unroll_value(nets["value"], tok), hissd.unroll_value(nets["target_value"], tok)
        plan = hissd.unroll_planner(agent.planner, tok)
        vs = hissd.unroll_value(nets["target_value"], tok,
                                agent.planner.by_type(agent.planner.value_ff, plan.skill, N - 1))
        cells = [(b, t) for b in range(B) for t in range(T1 - 1) if m_td[b, t]]
        delta = torch.zeros(B, T1 - 1, dtype=torch.float64)
        adv = torch.zeros(B, T1 - 1, dtype=torch.float64)
        for b, t in cells:
            delta[b, t] = mixed(nets["mixer"], v, b, t) - y(vt, b, t)
            adv[b, t] = y(vs, b, t) - mixed(nets["mixer"], v, b, t)
        loss, got_mask = hissd.value_loss(nets["value"], nets["mixer"], nets["target_value"], nets["target_mixer"],
                                          batch, tok, cfg)
        assert torch.equal(got_mask, m_td)
        close(loss, hissd.expectile_value_loss(delta, m_td, cfg.expectile))
        p_loss, info, _ = hissd.planner_loss(agent, nets["mixer"], nets["value"], nets["target_value"],
                                             nets["target_mixer"], batch, tok, cfg)
        close(info["weight"], hissd.advantage_weight(adv, m_td, cfg.td_weight, cfg.weight_max))
        ally_tgt, en_tgt = hissd.prediction_targets(batch, cfg)
        for b in range(B):
            for t in range(T1 - 1):
                if batch.filled[b, t]:
                    own_x, ent = hissd.action_features(batch.actions[b, t], cfg.n_base_actions, Ke, cfg.entity_actions)
                    close(ally_tgt[b, t], torch.cat([batch.state_ally[b, t + 1], own_x.double()], -1))
                    close(en_tgt[b, t], torch.cat([batch.state_en[b, t + 1], (ent.sum(0) > 0).double()[:, None]], -1))
        ally, ent = hissd.unroll_predictor(agent.planner.predictor, plan.skill, tok)
        pred = hissd.prediction_loss(ally, ally_tgt, ent, en_tgt, batch.filled[:, :-1])
        commit = cfg.commit_coef * hissd.commitment_loss(plan.z_e, plan.code, batch.filled)
        close(p_loss, info["weight"] * (pred + commit))


# ----------------------------------------------------------------------------------------------
# which parameters each objective trains


GROUPS = {
    "planner core": lambda L: [L.policy.planner.embed, L.policy.planner.transformer, L.policy.planner.skill_encoder],
    "skill decoder": lambda L: [L.policy.planner.skill_decoder],
    "act_ff": lambda L: [L.policy.planner.act_ff],
    "value_ff": lambda L: [L.policy.planner.value_ff],
    "predictor": lambda L: [L.policy.planner.predictor],
    "task skill core": lambda L: [L.policy.task_skill.embed, L.policy.task_skill.transformer],
    "ssl_proj + W": lambda L: [L.policy.task_skill.ssl_proj, L.policy.task_skill.W],
    "act_proj": lambda L: [L.policy.task_skill.act_proj],
    "controller": lambda L: [L.policy.controller],
    "value": lambda L: [L.nets["value"]],
    "mixer": lambda L: [L.nets["mixer"]],
}


def trained_groups(learner, loss) -> set:
    """The GROUPS that `loss` trains: the backward pass reaches every parameter tensor of the group and
    moves some; in every other group it moves none. (Reached, not moved, for each tensor: at these
    small widths a head's ReLU units can all be dead on a batch, which zeroes its first layer's gradient.)"""
    for p in learner.params:
        p.grad = None
    loss.backward()
    out = set()
    for name, get in GROUPS.items():
        ps = [p for m in get(learner) for p in ([m] if isinstance(m, torch.nn.Parameter) else m.parameters())]
        reached = [p.grad is not None for p in ps]
        moved = [p.grad is not None and bool(p.grad.abs().sum() > 0) for p in ps]
        assert all(reached) or not any(moved), (name, reached, moved)
        if all(reached) and any(moved):
            out.add(name)
    for name in ("target_task_skill", "target_value", "target_mixer"):
        assert all(p.grad is None for p in learner.nets[name].parameters())
    return out


def trained_batch(seed):
    """A learner that has seen another task (so the contrastive term is on) and a batch of this task."""
    learner = make_learner(seed)
    gen = torch.Generator().manual_seed(seed)
    learner.update(batch_of(learner.cfg, [(3, False, True)], 2, 2, seed + 7), gen, 0)
    return learner, batch_of(learner.cfg, [(3, True, False), (4, False, True)], 3, 2, seed), gen


@settings(max_examples=4)
@given(seed=seeds)
def test_each_objective_trains_only_its_parameters(seed):
    """Skill step: action loss -> planner (not its predictor / value_ff), task skill's z^s path, controller;
    contrastive loss -> only the task skill's embedding path (ssl_proj, W), not z^s. Value step -> value
    net and mixer. Planner step -> the planner's encoder, skill decoder and predictor (not act_ff).
    No objective trains value_ff or a target network."""
    learner, batch, gen = trained_batch(seed)
    cfg, nets = learner.cfg, learner.nets
    tok = hissd.batch_tokens(batch, cfg)
    neg = learner.negatives(baselines.task_key(batch))
    dec, ssl, _ = hissd.skill_losses(learner.policy, batch, tok, neg, gen, cfg)
    assert trained_groups(learner, dec) == {"planner core", "skill decoder", "act_ff", "task skill core",
                                            "act_proj", "controller"}
    dec, ssl, _ = hissd.skill_losses(learner.policy, batch, tok, neg, gen, cfg)
    assert trained_groups(learner, ssl) == {"task skill core", "ssl_proj + W"}
    v_loss, _ = hissd.value_loss(nets["value"], nets["mixer"], nets["target_value"], nets["target_mixer"],
                                 batch, tok, cfg)
    assert trained_groups(learner, v_loss) == {"value", "mixer"}
    p_loss, _, _ = hissd.planner_loss(learner.policy, nets["mixer"], nets["value"], nets["target_value"],
                                      nets["target_mixer"], batch, tok, cfg)
    assert trained_groups(learner, p_loss) == {"planner core", "skill decoder", "predictor"}


@settings(max_examples=4)
@given(seed=seeds)
def test_stop_gradients_positive_and_planner_weight(seed):
    """The contrastive positive is detached (the gradient equals that of the loss with a constant
    positive, and differs from one through it); the planner's weight is a constant factor (the gradient
    is weight x that of prediction + commitment); the commitment term moves z_e only (codes are buffers);
    the straight-through skill passes the gradient to z_e unchanged."""
    learner, batch, gen = trained_batch(seed)
    cfg, nets, agent = learner.cfg, learner.nets, learner.policy
    tok = hissd.batch_tokens(batch, cfg)
    neg = learner.negatives(baselines.task_key(batch))
    W = agent.task_skill.ssl_proj[0].weight
    state = gen.get_state()
    _, ssl, u = hissd.skill_losses(agent, batch, tok, neg, gen, cfg)
    (g,) = torch.autograd.grad(ssl, W)
    gen.set_state(state)
    t = int(torch.randint(batch.filled.shape[1] - 1, (1,), generator=gen))
    i = int(torch.randint(3, (1,), generator=gen))
    j = (i + 1 + int(torch.randint(2, (1,), generator=gen))) % 3
    live = batch.filled[:, t]
    emb, _ = agent.task_skill(tok.own, tok.oa, tok.en)
    through = hissd.contrastive_loss(emb[live, t, i], emb[live, t, j], neg, agent.task_skill.W)
    (g_through,) = torch.autograd.grad(through, W, retain_graph=True)
    constant = hissd.contrastive_loss(emb[live, t, i], emb[live, t, j].detach(), neg, agent.task_skill.W)
    (g_const,) = torch.autograd.grad(constant, W)
    close(g, g_const)
    # the two can be told apart only where the positive's own gradient reaches W: not when every ReLU unit
    # on its path is dead on this batch (seed 91 at this width)
    assume(not torch.allclose(g_through, g_const))
    assert not torch.allclose(g, g_through)
    p_loss, info, plan = hissd.planner_loss(agent, nets["mixer"], nets["value"], nets["target_value"],
                                            nets["target_mixer"], batch, tok, cfg)
    enc = agent.planner.transformer.out.weight
    (g_p,) = torch.autograd.grad(p_loss, enc, retain_graph=True)
    ally, ent = hissd.unroll_predictor(agent.planner.predictor, plan.skill, tok)
    ally_t, en_t = hissd.prediction_targets(batch, cfg)
    inner = (hissd.prediction_loss(ally, ally_t, ent, en_t, batch.filled[:, :-1])
             + cfg.commit_coef * hissd.commitment_loss(plan.z_e, plan.code, batch.filled))
    (g_inner,) = torch.autograd.grad(inner, enc)
    close(g_p, info["weight"] * g_inner)
    z = randn(torch.Generator().manual_seed(seed), 4, cfg.code_dim).requires_grad_(True)
    code, _ = agent.planner.codebook.quantise(z)
    st_ = z + (code - z).detach()
    close(st_, code)
    (g_z,) = torch.autograd.grad((st_ * 3.0).sum(), z)
    close(g_z, torch.full_like(z, 3.0))


# ----------------------------------------------------------------------------------------------
# stages, targets, checkpoint, acting


def changed(before: dict, module) -> bool:
    return any(not torch.equal(before[n], p) for n, p in module.named_parameters())


def test_pretraining_stage_trains_the_skills_only_then_the_main_stage_everything():
    """pretrain_steps = 2: updates 0, 1 step the pre-training optimiser on the action loss only (value and
    mixer untouched, no negatives stored, the main optimiser unused); update 2 is the main stage."""
    learner = make_learner(0, pretrain_steps=2)
    assert learner.pretrain_updates == 2
    cfg, gen = learner.cfg, torch.Generator().manual_seed(0)
    b3, b5 = (batch_of(cfg, [(3, True, False), (2, False, True)], n, n, n) for n in (3, 5))
    value, mixer, policy = (params_of(learner.nets[k]) for k in ("value", "mixer", "agent"))
    for u, b in enumerate((b3, b5)):
        info, _ = learner.update(b, gen, u)
        assert set(info) == {"loss", "dec", "ssl", "codes_used"} and float(info["ssl"]) == 0.0
    assert not changed(value, learner.nets["value"]) and not changed(mixer, learner.nets["mixer"])
    assert changed(policy, learner.policy) and not learner.stored
    assert learner.pre_opt.state and not learner.opt.state
    info, _ = learner.update(b3, gen, 2)
    assert {"td", "planner", "weight"} <= set(info) and changed(value, learner.nets["value"])
    assert learner.opt.state and set(learner.stored) == {"3,3"}


def test_targets_are_hard_copies_every_target_interval_main_stage_updates():
    learner = make_learner(0, pretrain_steps=1)
    gen = torch.Generator().manual_seed(0)
    batch = batch_of(learner.cfg, [(3, True, False), (2, False, True)], 2, 2, 0)
    pairs = (("target_task_skill", learner.policy.task_skill), ("target_value", learner.nets["value"]),
             ("target_mixer", learner.nets["mixer"]))
    for u in range(1 + ARGS.target_interval):
        learner.update(batch, gen, u)
        same = [not changed(params_of(online), learner.nets[name]) for name, online in pairs]
        assert all(same) == (u == ARGS.target_interval), (u, same)                 # 3 main-stage updates done


def test_checkpoint_resumes_exactly_across_the_stage_boundary(tmp_path):
    """Updates 0..5 (pre-training 0, 1) in one go equal 0, 1, a checkpoint through torch's safe loader into a
    fresh learner, then 2..5: every network, the codebook, both optimisers and the stored negatives."""
    cfg = make_config(pretrain_steps=2)
    batches = [batch_of(cfg, [(3, True, False), (2, False, True)], n, n, k) for k, n in enumerate((3, 2, 3, 2, 3, 2))]

    def run(learner, gen, updates):
        for u in updates:
            learner.update(batches[u], gen, u)
    a, gen_a = make_learner(0, pretrain_steps=2), torch.Generator().manual_seed(5)
    run(a, gen_a, range(6))
    b, gen_b = make_learner(0, pretrain_steps=2), torch.Generator().manual_seed(5)
    run(b, gen_b, range(2))
    torch.save(b.state_dict(), tmp_path / "ckpt.pt")
    c = make_learner(1, pretrain_steps=2)
    c.load_state_dict(torch.load(tmp_path / "ckpt.pt", weights_only=True))
    run(c, gen_b, range(2, 6))
    sa, sc = a.state_dict(), c.state_dict()
    for name in a.nets:
        for k, v in sa["nets"][name].items():
            assert torch.equal(v, sc["nets"][name][k]), (name, k)
    assert sa["stored"].keys() == sc["stored"].keys()
    assert all(torch.equal(sa["stored"][k][f], sc["stored"][k][f]) for k in sa["stored"] for f in sa["stored"][k])
    la, lc = flat(sa["optimizer"]), flat(sc["optimizer"])
    assert len(la) == len(lc) and all(torch.equal(x, y) if torch.is_tensor(x) else x == y for x, y in zip(la, lc))


class StubTask:
    """What acting reads of a task: n_agents and split_obs (obs = [own, others, entities] flattened)."""

    def __init__(self, N, Ke):
        self.n_agents, self.Ke = N, Ke

    def split_obs(self, x):
        d_own, d_oa, d_en = SIZES["d_own"], SIZES["d_oa"], SIZES["d_en"]
        Ka = self.n_agents - 1
        return (x[..., :d_own], x[..., d_own:d_own + Ka * d_oa].unflatten(-1, (Ka, d_oa)),
                x[..., d_own + Ka * d_oa:].unflatten(-1, (self.Ke, d_en)))


@settings(max_examples=10)
@given(E=st.integers(1, 3), N=st.integers(1, 4), Ke=st.integers(1, 3), entity=st.booleans(), seed=seeds)
def test_acting_picks_only_available_actions_and_is_the_unroll(E, N, Ke, entity, seed):
    """Every action the policy takes is available (random masks with at least one available action), and
    the logits it acts on are the batched unroll's on the same observations and its own previous actions."""
    learner = make_learner(seed, entity_actions=entity)
    for net in learner.nets.values():
        net.float()
    cfg, agent = learner.cfg, learner.policy
    task = StubTask(N, Ke)
    A = cfg.n_base_actions + (Ke if entity else 0)
    gen = torch.Generator().manual_seed(seed)
    obs_dim = SIZES["d_own"] + (N - 1) * SIZES["d_oa"] + Ke * SIZES["d_en"]
    T = 4
    obs = torch.randn(T, E, N, obs_dim, generator=gen)
    avail = torch.rand(T, E, N, A, generator=gen) < 0.4
    avail[..., int(torch.randint(A, (1,), generator=gen))] = True
    policy = baselines.HissdLearner.acting(agent, task, torch.device("cpu"))
    policy.reset(E)
    taken = []
    for t in range(T):
        a = torch.as_tensor(policy.act(obs[t].numpy(), None, avail[t].numpy(), t,
                                       torch.ones(E, dtype=torch.bool).numpy()))
        assert avail[t].gather(-1, a[..., None]).all()
        taken.append(a)
    own, oa, en = task.split_obs(obs.transpose(0, 1))                                # [E, T, N, ...]
    actions = torch.stack(taken, 1)                                                   # [E, T, N]
    own, en = hissd.with_last_action(own, en, hissd.last_actions(actions), cfg)
    with torch.no_grad():
        logits = hissd.unroll_policy(agent, hissd.Tokens(own, oa, en)).logits
    _, greedy = stairs.masked_max(logits, avail.transpose(0, 1))
    assert torch.equal(greedy, actions)


def test_training_tasks_are_told_apart_by_their_agent_and_entity_counts():
    """The contrastive negatives are kept per task key (N, Ke): distinct across the training tasks of
    every discrete task set, so no task's negatives overwrite another's."""
    import envs
    for name, ts in envs.TASK_SETS.items():
        tasks = [envs.get_task(t, ts.env) for t in ts.train]
        if not tasks[0].continuous:
            keys = [f"{t.n_agents},{t.n_entities}" for t in tasks]
            assert len(set(keys)) == len(keys), (name, keys)


def test_bad_config_names_the_problem():
    with pytest.raises(ValueError, match="expectile must be in"):
        make_config(expectile=1.5)
    with pytest.raises(ValueError, match="embed_dim .* divisible by n_heads"):
        make_config(embed_dim=6, n_heads=4)
    with pytest.raises(ValueError, match="n_codes must be an integer >= 1"):
        make_config(n_codes=0)


@pytest.mark.parametrize("flags, message", [
    (dict(public_code=True), "--public-code"),
    (dict(overlap=True), "--overlap: the second-thread target pass is STAIRS's"),
    (dict(precision="bf16"), "--precision bf16: --algo hissd runs in fp32 only"),
    (dict(cfg=["expectile=2"]), "expectile must be in"),
])
def test_flags_hissd_does_not_take_are_refused_by_name(flags, message):
    """No flag is silently ignored: the trainer's flags that HiSSD has no use for stop the run."""
    import envs
    from training import learners
    task = envs.get_task("3m", "smax")
    assert isinstance(algorithms.model_config(train.Args(algo="hissd"), task), hissd.HissdConfig)
    with pytest.raises(learners.RunError, match=message):
        algorithms.model_config(train.Args(algo="hissd", **flags), task)


# ----------------------------------------------------------------------------------------------
# the trainer's command line (tiny grid-CN data)


TINY = ["--task-set", "cn", "--quality", "expert", "--episodes", "12", "--eval-episodes", "3", "--batch-size", "4",
        "--eval-interval", "0", "--threads", "1", "--algo", "hissd", "--cfg", "embed_dim=16", "--cfg", "hidden=16"]


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("data")


@pytest.mark.train
def test_train_cli_runs_hissd_with_a_pretraining_stage(tmp_path, data_dir):
    """`train.py --algo hissd`: the pre-training stage's records (action loss only) come first, then the
    main stage's with the value TD term; the run writes its results, and --eval-only reads its checkpoint."""
    import json
    train.main([*TINY, "--cfg", "pretrain_steps=2", "--steps", "2", "--data-dir", str(data_dir), "--save-interval", "1",
                "--out", str(tmp_path / "a")])
    (seed_dir,) = (tmp_path / "a").glob("*/seed0")
    recs = [json.loads(line) for line in open(seed_dir / "metrics.jsonl") if '"loss"' in line]
    assert [r["update"] for r in recs] == [2, 6] and recs[0]["stage"] == "pretrain" and "td" not in recs[0]
    assert "stage" not in recs[1] and math.isfinite(recs[1]["td"]) and recs[1]["loss"] > 0
    config = json.loads((seed_dir / "config.json").read_text())
    assert config["model"]["pretrain_steps"] == 2 and config["parameters"]["agent"] > 0
    ckpt = torch.load(seed_dir / "ckpt.pt", weights_only=True)
    assert ckpt["update"] == 6 and set(ckpt["stored"]) == {"2,2", "4,4"}
    train.main(["--eval-only", str(seed_dir / "ckpt.pt"), "--eval-episodes", "2", "--threads", "1"])


@pytest.mark.train
def test_train_cli_resume_across_the_stage_boundary_equals_an_uninterrupted_run(tmp_path, data_dir, monkeypatch):
    """A run stopped by SIGTERM inside its pre-training stage (after update 2 of 3) and resumed from its
    checkpoint ends with the parameters, codebook, optimisers and negatives of the uninterrupted run."""
    common = [*TINY, "--cfg", "pretrain_steps=3", "--steps", "2", "--data-dir", str(data_dir), "--save-interval", "100"]
    train.main([*common, "--out", str(tmp_path / "a")])
    real_step = train.train_step

    def stop_after_two(run):
        out = real_step(run)
        if run.update == 2:
            signal.raise_signal(signal.SIGTERM)
        return out
    monkeypatch.setattr(train, "train_step", stop_after_two)
    with pytest.raises(SystemExit):
        train.main([*common, "--out", str(tmp_path / "b")])
    monkeypatch.setattr(train, "train_step", real_step)
    (path_b,) = (tmp_path / "b").glob("*/seed0/ckpt.pt")
    assert torch.load(path_b, weights_only=True)["update"] == 2
    train.main([*common, "--resume", str(path_b)])
    (path_a,) = (tmp_path / "a").glob("*/seed0/ckpt.pt")
    a, b = (torch.load(p, weights_only=True) for p in (path_a, path_b))
    assert a["update"] == b["update"] == 3 + 2 * 2
    for key in ("nets", "optimizer", "stored"):
        la, lb = flat(a[key]), flat(b[key])
        assert len(la) == len(lb) and all(torch.equal(x, y) if torch.is_tensor(x) else x == y
                                          for x, y in zip(la, lb)), key


def flat(tree):
    """The leaves of a nested dict / list (a state_dict, an optimizer state), in key order."""
    if isinstance(tree, dict):
        return [leaf for k in sorted(tree, key=str) for leaf in flat(tree[k])]
    if isinstance(tree, (list, tuple)):
        return [leaf for x in tree for leaf in flat(x)]
    return [tree]
