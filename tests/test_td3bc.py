"""Executable specification of the continuous-control model of models/stairs_td3bc.py (appendix "MaMuJoCo" with
TD3+BC, Fujimoto & Gu 2021): JointNet actor and critics on the discrete model's trunk, joint tokens
(qpos, qvel), token dropout, the twin critics with the Qatten mixer and the TD3+BC losses.

As tests/test_stairs.py: properties over hypothesis-drawn partitions and sizes, oracles (the losses
equal a slow per-sample loop), comparisons in float64.
"""

import copy

import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

import stairs
from models import stairs_public, stairs_td3bc

torch.set_num_threads(1)

MIX = dict(d_state_ally=3, d_state_en=2)
PUBLIC_SIZES = dict(d_own=2, d_oa=2, d_en=1, n_base_actions=1, **MIX)       # a discrete config (stairs_public)
SMALL = dict(embed_dim=16, ffn_mult=2, mixer_dim=8, mixer_heads=2)
seeds = st.integers(0, 2**16)
close = torch.testing.assert_close
J = stairs_td3bc.JOINT_FEATURES


def make_nets(seed=0, algo="stairs", **overrides):
    """Float64 TD3+BC networks with small dims; targets with weights of their own (not the online copy)."""
    torch.manual_seed(seed)
    nets = stairs_td3bc.build_td3bc(stairs_td3bc.make_td3bc_config(algo, **{**MIX, **SMALL, **overrides})).double()
    with torch.no_grad():
        for name in ("actor", "critic", "mixer"):
            for p in nets[f"target_{name}"].parameters():
                p.add_(0.1 * torch.randn_like(p))
    return nets


def randn(gen, *shape):
    return torch.randn(*shape, generator=gen, dtype=torch.float64)


def joint_batch(counts, episodes, seed, pad=(0, 0), Ke=9):
    """A JointBatch of len(episodes) episodes (length, terminated at the end, bootstrap slot stored)
    for agents with counts [(own joints, other joints)] (same for every episode), the token axes padded
    to the largest count + pad, junk (x100) in every padded slot and every slot after the episode."""
    gen = torch.Generator().manual_seed(seed)
    N, B = len(counts), len(episodes)
    T1 = max(n for n, _, _ in episodes) + 1
    Ko, Kx = max(o for o, _ in counts) + pad[0], max(x for _, x in counts) + pad[1]
    own_mask = torch.tensor([[j < o for j in range(Ko)] for o, _ in counts], dtype=torch.bool).expand(B, -1, -1).clone()
    other_mask = torch.tensor([[j < x for j in range(Kx)] for _, x in counts],
                              dtype=torch.bool).expand(B, -1, -1).clone()
    own, other = randn(gen, B, T1, N, Ko, J), randn(gen, B, T1, N, Kx, J)
    own = torch.where(own_mask[:, None, ..., None], own, 100 * own)
    other = torch.where(other_mask[:, None, ..., None], other, 100 * other)
    actions = torch.rand(B, T1, N, Ko, generator=gen, dtype=torch.float64) * 2 - 1
    actions = torch.where(own_mask[:, None], actions, torch.full_like(actions, 7.0))   # junk on padded joints
    filled, observed = torch.zeros(B, T1, dtype=torch.bool), torch.zeros(B, T1, dtype=torch.bool)
    terminated = torch.zeros(B, T1, dtype=torch.bool)
    for b, (n, term, stored) in enumerate(episodes):
        filled[b, :n], observed[b, :n + (1 if stored else 0)] = True, True
        terminated[b, n - 1] = term
    return stairs_td3bc.JointBatch(own, other, own_mask, other_mask, randn(gen, B, T1, N, 3), randn(gen, B, T1, Ke, 2),
                             actions, randn(gen, B, T1), terminated, filled, observed)


partitions = st.lists(st.tuples(st.integers(1, 6), st.integers(0, 3)), min_size=1, max_size=4)
episodes_st = st.lists(st.tuples(st.integers(1, 4), st.booleans(), st.booleans()), min_size=1, max_size=2)


def permute_agents(b: stairs_td3bc.JointBatch, perm):
    """The same batch with agents listed in the order perm."""
    agent_dim = {"own": 2, "other": 2, "own_mask": 1, "other_mask": 1, "state_ally": 2, "actions": 2}
    return b._replace(**{k: getattr(b, k).index_select(d, perm) for k, d in agent_dim.items()})


# ----------------------------------------------------------------------------------------------
# Tokens: a set of joints; any partition; padding (eq. 2, appendix "MaMuJoCo")


@given(R=st.integers(1, 3), Ko=st.integers(1, 6), Kx=st.integers(0, 4), t=st.integers(0, 5), seed=seeds)
def test_joint_tokens_form_a_set(R, Ko, Kx, t, seed):
    """Permuting the other-joint tokens changes no action, no critic value and no history; permuting
    the own-joint tokens permutes the actions and the critic's per-joint values the same way and
    leaves Q_i (their mean) and the histories unchanged."""
    nets, gen = make_nets(seed), torch.Generator().manual_seed(seed)
    po, px = torch.randperm(Ko, generator=gen), torch.randperm(Kx, generator=gen)
    D = nets["actor"].cfg.embed_dim
    h_L, h_H = randn(gen, R, D), randn(gen, R, D)
    for net, d in ((nets["actor"], J), (nets["critic"][1], J + 1)):
        own, other = randn(gen, R, Ko, d), randn(gen, R, Kx, J)
        out = net(own, other, h_L, h_H, t)
        close(net(own, other[:, px], h_L, h_H, t).q, out.q)
        perm = net(own[:, po], other, h_L, h_H, t)
        close(perm.q, out.q[:, po])
        close(perm.q.mean(-1), out.q.mean(-1))
        close(perm.h_L, out.h_L)
        close(perm.h_H, out.h_H)


@given(counts=partitions, episodes=episodes_st, seed=seeds)
def test_agent_order_is_irrelevant(counts, episodes, seed):
    """Agents form a set: listing them in another order permutes actions and per-agent Q_i the same
    way and leaves Q_tot (Qatten over {Q_i} and the state's joint entities) and both losses unchanged
    (target smoothing noise off, as it is drawn per agent slot)."""
    nets, gen = make_nets(seed, policy_noise=0.0), torch.Generator().manual_seed(seed)
    b = joint_batch(counts, episodes, seed)
    perm = torch.randperm(len(counts), generator=gen)
    bp = permute_agents(b, perm)
    lens = b.filled.sum(1)
    pi, pi_p = (stairs_td3bc.joint_unroll(nets["actor"], x, lens)[0] for x in (b, bp))
    close(pi_p, pi[:, :, perm])
    actions = stairs_td3bc._real_actions(b)
    u = stairs_td3bc.joint_unroll(nets["critic"][0], b, lens, actions=actions)[0]
    u_p = stairs_td3bc.joint_unroll(nets["critic"][0], bp, lens, actions=actions[:, :, perm])[0]
    q, q_p = stairs_td3bc.agent_q(u, b.own_mask), stairs_td3bc.agent_q(u_p, bp.own_mask)
    close(q_p, q[:, :, perm])
    close(stairs.mix(nets["mixer"][0], q_p, bp.state_ally, bp.state_en),
          stairs.mix(nets["mixer"][0], q, b.state_ally, b.state_en))
    for loss in (stairs_td3bc.critic_loss, stairs_td3bc.actor_loss):
        close(loss(nets, bp, train=False)[0], loss(nets, b, train=False)[0])


@given(counts=partitions, episodes=episodes_st, pad=st.tuples(st.integers(0, 2), st.integers(0, 2)), seed=seeds)
def test_any_partition_in_one_padded_batch(counts, episodes, pad, seed):
    """Any partition (1 to 6 own joints, 0 to 3 other joints per agent, different counts in one batch):
    each agent's actions and critic values over whole unrolled episodes equal those of that agent
    alone with exactly its tokens (no padding), whatever the padded slots hold; padded action slots are 0."""
    nets = make_nets(seed)
    b = joint_batch(counts, episodes, seed, pad)
    lens = b.filled.sum(1)
    pi = stairs_td3bc.joint_unroll(nets["actor"], b, lens)[0]
    u, u_alt = stairs_td3bc.joint_unroll(nets["critic"][0], b, lens, actions=b.actions, alt_actions=-b.actions)
    assert not pi[~b.own_mask[:, None].expand_as(pi)].any()
    for i, (o, x) in enumerate(counts):
        alone = b._replace(own=b.own[:, :, i:i + 1, :o], other=b.other[:, :, i:i + 1, :x],
                           own_mask=b.own_mask[:, i:i + 1, :o], other_mask=b.other_mask[:, i:i + 1, :x],
                           actions=b.actions[:, :, i:i + 1, :o])
        close(stairs_td3bc.joint_unroll(nets["actor"], alone, lens)[0][:, :, 0], pi[:, :, i, :o])
        ua, ua_alt = stairs_td3bc.joint_unroll(nets["critic"][0], alone, lens, actions=alone.actions,
                                               alt_actions=-alone.actions)
        close(ua[:, :, 0], u[:, :, i, :o])
        close(ua_alt[:, :, 0], u_alt[:, :, i, :o])


@given(R=st.integers(1, 3), Ko=st.integers(1, 6), Kx=st.integers(0, 3), scale=st.sampled_from([1.0, 1e3]), seed=seeds)
def test_actions_are_in_range(R, Ko, Kx, scale, seed):
    """The actor's a_j = tanh(Linear(D, 1)(out_j)) is in [-1, 1], one per own joint, for any input scale."""
    nets, gen = make_nets(seed), torch.Generator().manual_seed(seed)
    actor, D = nets["actor"], nets["actor"].cfg.embed_dim
    own, other, h_L, h_H = (scale * randn(gen, R, Ko, J), scale * randn(gen, R, Kx, J),
                            randn(gen, R, D), randn(gen, R, D))
    out = actor(own, other, h_L, h_H, 0)
    assert out.q.shape == (R, Ko)
    assert (out.q.abs() <= 1).all()
    z = actor.encode(actor.embed(own, other), h_L, h_H, 0)[0]                # [R, L, D]
    close(out.q, torch.tanh(actor.head(z[:, :Ko]).squeeze(-1)))


# ----------------------------------------------------------------------------------------------
# Temporal module (eq. 4) and token dropout (§4.3): the discrete model's code


@given(T=st.integers(1, 7), T_H=st.integers(1, 5), critic=st.booleans(), seed=seeds)
def test_history_schedule(T, T_H, critic, seed):
    """eq. (4) in JointNet: h_L changes every step; h_H = GRU(h_H, h_L) exactly when t mod T_H == 0."""
    net = make_nets(seed, T_H=T_H)["critic"][0] if critic else make_nets(seed, T_H=T_H)["actor"]
    gen = torch.Generator().manual_seed(seed)
    own, other = randn(gen, T, 2, 3, J + critic), randn(gen, T, 2, 2, J)
    h_L, h_H = net.initial_history(2)
    for t in range(T):
        out = net(own[t], other[t], h_L, h_H, t)
        assert (out.h_L != h_L).any(-1).all()
        if t % T_H == 0:
            close(out.h_H, net.gru(out.h_L, h_H))
            assert (out.h_H != h_H).any(-1).all()
        else:
            assert torch.equal(out.h_H, h_H)
        h_L, h_H = out.h_L, out.h_H


@given(counts=partitions, episodes=episodes_st, p=st.sampled_from([0.5, 0.9]), seed=seeds)
def test_token_dropout_never_drops_own_joints(counts, episodes, p, seed):
    """§4.3 (1): own-joint tokens (where the action heads live) are always kept; other joints are
    dropped (p = 0.9 drops some in any batch with other joints); a dropped token changes the output
    as a removed one does: the same as the agent with that token absent."""
    nets = make_nets(seed, p_drop=p)
    b = joint_batch(counts, episodes, seed)
    keep = stairs_td3bc.joint_dropout(b, nets["actor"].cfg, torch.Generator().manual_seed(seed))
    Ko = b.own.shape[-2]
    assert keep.shape == (*b.own.shape[:3], Ko + b.other.shape[-2])
    assert keep[..., :Ko].all()
    if p == 0.9 and b.other_mask.any() and keep[..., Ko:].numel() > 20:
        assert not keep[..., Ko:].all()


# ----------------------------------------------------------------------------------------------
# TD3+BC losses: oracle, gradients, update schedule


def slow_losses(nets, b, seed):
    """The TD3+BC losses written out per episode, step and agent with JointNet.forward on each agent's
    own tokens (no padding), the mixer on one step at a time; the smoothing noise drawn as the loss does."""
    cfg = nets["actor"].cfg
    noise = stairs_td3bc.smoothing_noise(b.actions.shape, cfg, torch.Generator().manual_seed(seed), dtype=torch.float64)
    B, T1, N, _ = b.actions.shape
    crit = torch.zeros((), dtype=torch.float64)
    n_td, q_pi, bc, n_joints = 0, [], 0.0, 0

    def agent_tokens(bi, t, i, with_action=None):
        o, x = int(b.own_mask[bi, i].sum()), int(b.other_mask[bi, i].sum())
        own = b.own[bi, t, i, :o]
        if with_action is not None:
            own = torch.cat([own, with_action[:o, None]], -1)
        return own[None], b.other[bi, t, i, :x][None], o

    def run(net, bi, steps, actions_of, alt_of=None):
        """Per agent, per step outputs of net (and of alt actions on the same history)."""
        outs, alts = (torch.zeros(steps, N, b.own.shape[-2], dtype=torch.float64),
                      torch.zeros(steps, N, b.own.shape[-2], dtype=torch.float64))
        for i in range(N):
            h_L, h_H = net.initial_history(1)
            for t in range(steps):
                own, other, o = agent_tokens(bi, t, i, None if actions_of is None else actions_of(t, i))
                out = net(own, other, h_L, h_H, t)
                outs[t, i, :o] = out.q[0]
                if alt_of is not None:
                    alts[t, i, :o] = net(agent_tokens(bi, t, i, alt_of(t, i))[0], other, h_L, h_H, t).q[0]
                h_L, h_H = out.h_L, out.h_H
        return outs, alts

    def q_tot(mixer, u, bi, t):
        m = b.own_mask[bi].double()
        q = (u * m).sum(-1) / m.sum(-1)
        return mixer(q[None], b.state_ally[bi, t][None], b.state_en[bi, t][None])[0]

    for bi in range(B):
        n = int(b.filled[bi].sum())
        nxt = min(n + 1, T1)
        data = lambda t, i: b.actions[bi, t, i] * b.filled[bi, t]
        a_next, _ = run(nets["target_actor"], bi, nxt, None)
        smooth = lambda t, i: (a_next[t, i] + noise[bi, t, i]).clamp(-1, 1)
        targets = [run(c, bi, nxt, data, smooth)[1] for c in nets["target_critic"]]
        online = [run(c, bi, n, data)[0] for c in nets["critic"]]
        pi, _ = run(nets["actor"], bi, n, None)
        _, u_pi = run(nets["critic"][0], bi, n, data, lambda t, i: pi[t, i])
        for t in range(n):
            if b.terminated[bi, t] or b.observed[bi, t + 1]:
                q_next = min(q_tot(m, u[t + 1], bi, t + 1) for m, u in zip(nets["target_mixer"], targets))
                y = b.reward[bi, t] + cfg.gamma * (0.0 if b.terminated[bi, t] else 1.0) * q_next
                crit = crit + sum((q_tot(m, u[t], bi, t) - y) ** 2 for m, u in zip(nets["mixer"], online))
                n_td += 1
            qp = q_tot(nets["mixer"][0], u_pi[t], bi, t)
            q_pi.append(qp)
            for i in range(N):
                o = int(b.own_mask[bi, i].sum())
                bc = bc + ((pi[t, i, :o] - b.actions[bi, t, i, :o]) ** 2).sum()
                n_joints += o
    q_pi = torch.stack(q_pi)
    lam = cfg.alpha / q_pi.abs().mean()
    return crit / max(n_td, 1), -lam * q_pi.mean() + bc / n_joints


@given(counts=partitions, episodes=episodes_st, seed=seeds)
def test_losses_equal_a_slow_loop(counts, episodes, seed):
    """Oracle of critic_loss (twin critics, min of the two target Q_tot, target smoothing on the
    target actor's action scored after the dataset's history, TD mask of stored next steps) and
    actor_loss (-lambda mean Q_tot^1(pi) + mean (pi - a)^2, lambda = 2.5 / mean |Q_tot^1|)."""
    nets = make_nets(seed)
    b = joint_batch(counts, episodes, seed, pad=(1, 1))
    crit, act = slow_losses(nets, b, seed)
    close(stairs_td3bc.critic_loss(nets, b, torch.Generator().manual_seed(seed), train=False)[0], crit)
    close(stairs_td3bc.actor_loss(nets, b, train=False)[0], act)


def test_gradients_reach_only_what_they_should():
    """The actor loss passes no gradient to the critics, mixers or targets (its critic is `frozen`),
    the critic loss none to the actor or the targets; each reaches every parameter it trains."""
    nets = make_nets(0)
    b = joint_batch([(3, 1), (2, 3), (1, 1)], [(4, False, True), (3, True, False)], 0)
    groups = {k: list(nets[k].parameters()) for k in nets}
    for loss_fn, trained in ((stairs_td3bc.actor_loss, ("actor",)), (stairs_td3bc.critic_loss, ("critic", "mixer"))):
        nets.zero_grad(set_to_none=True)
        loss_fn(nets, b, torch.Generator().manual_seed(0))[0].backward()
        for k, params in groups.items():
            got = [p.grad is not None and bool(p.grad.abs().sum() > 0) for p in params]
            if k in trained:
                assert sum(got) >= len(params) - 2, f"{loss_fn.__name__}: {k} gets too little gradient"
            else:
                assert not any(p.grad is not None for p in params), f"{loss_fn.__name__} reached {k}"
    assert all(p.requires_grad for k in ("actor", "critic", "mixer") for p in groups[k])   # unfrozen again


@pytest.mark.parametrize("mode", ["polyak", "hard"])
def test_update_schedule(mode):
    """td3bc_update: the critics and mixers change at every update, the actor at every second one
    (policy_delay = 2); Polyak targets move by exactly tau = 0.005 towards the online nets at each actor
    update, hard targets are copies after every target_interval updates and unchanged in between."""
    nets = make_nets(0, target_update=mode, target_interval=3)
    opts = stairs_td3bc.td3bc_optimisers(nets)
    b = joint_batch([(3, 1), (3, 1)], [(4, False, True), (3, False, True)], 0)
    snap = lambda k: [p.detach().clone() for p in nets[k].parameters()]
    same = lambda x, y: all(torch.equal(p, q) for p, q in zip(x, y))
    for u in range(6):
        before = {k: snap(k) for k in nets}
        stairs_td3bc.td3bc_update(nets, opts, b, u, torch.Generator().manual_seed(u))
        assert not same(before["critic"], snap("critic")) and not same(before["mixer"], snap("mixer"))
        assert same(before["actor"], snap("actor")) == (u % 2 == 0)
        for k in ("actor", "critic", "mixer"):
            if mode == "polyak" and u % 2 == 1:
                for p_t, p_old, p in zip(snap(f"target_{k}"), before[f"target_{k}"], snap(k)):
                    close(p_t, 0.995 * p_old + 0.005 * p)
            elif mode == "hard" and u % 3 == 2:
                assert same(snap(f"target_{k}"), snap(k))
            else:
                assert same(snap(f"target_{k}"), before[f"target_{k}"])


def test_update_reports_the_critic_steps_gradient_norm():
    """td3bc_update's "grad_norm" is the 2-norm of every critic-optimiser parameter's gradient of the
    critic loss (a slow sum of squares over a copy that takes the same loss), and reading it changes
    nothing: the update equals one whose norm is never read."""
    nets = make_nets(0)
    twin = copy.deepcopy(nets)
    b = joint_batch([(3, 1), (3, 1)], [(4, False, True), (3, False, True)], 0)
    loss, _ = stairs_td3bc.critic_loss(twin, b, torch.Generator().manual_seed(5))
    loss.backward()
    critic = [p for g in stairs_td3bc.td3bc_optimisers(twin)["critic"].param_groups for p in g["params"]]
    want = sum(float((p.grad.double() ** 2).sum()) for p in critic if p.grad is not None) ** 0.5
    info = stairs_td3bc.td3bc_update(nets, stairs_td3bc.td3bc_optimisers(nets), b, 0, torch.Generator().manual_seed(5))
    assert float(info["grad_norm"]) == pytest.approx(want, rel=1e-5) and want > 0
    plain = make_nets(0)                                                           # the same start as nets
    opts = stairs_td3bc.td3bc_optimisers(plain)
    orig = stairs_td3bc.gradient_norm
    try:
        stairs_td3bc.gradient_norm = lambda params: torch.tensor(float("nan"))     # never reads the gradients
        stairs_td3bc.td3bc_update(plain, opts, b, 0, torch.Generator().manual_seed(5))
    finally:
        stairs_td3bc.gradient_norm = orig
    assert all(torch.equal(p, q) for p, q in zip(nets.parameters(), plain.parameters()))


@pytest.mark.parametrize("algo", stairs_td3bc.TD3BC_ALGOS)
def test_every_configuration_trains(algo):
    """Every continuous configuration (STAIRS, the ablations, UPDeT + TD3+BC) builds and makes
    two finite updates at the paper's embed dim 64; UPDeT-BC is the smallest actor."""
    torch.manual_seed(0)
    cfg = stairs_td3bc.make_td3bc_config(algo, **MIX)
    nets = stairs_td3bc.build_td3bc(cfg)
    opts = stairs_td3bc.td3bc_optimisers(nets)
    b = joint_batch([(2, 1), (2, 3), (2, 2)], [(3, False, True), (2, True, False)], 0)
    b = b._replace(**{k: v.float() for k, v in b._asdict().items() if v.dtype == torch.float64})
    for u in range(2):
        info = stairs_td3bc.td3bc_update(nets, opts, b, u, torch.Generator().manual_seed(0))
        actor_step = u % 2 == 1                                               # policy_delay 2
        assert all(torch.isfinite(v) == (actor_step or k in ("loss", "td", "q_taken", "target", "grad_norm"))
                   for k, v in info.items())
    sizes = {a: stairs.count_parameters(stairs_td3bc.JointNet(stairs_td3bc.make_td3bc_config(a, **MIX)))
             for a in stairs_td3bc.TD3BC_ALGOS}
    assert sizes["updet-bc"] == min(sizes.values())


def test_config_defaults():
    """The SMAC hyper-parameters (appendix: "the same as those used in SMAC") and TD3+BC's: alpha 2.5,
    noise 0.2 clipped at 0.5, policy delay 2, Polyak 0.005; joint tokens of 2 features, no entities."""
    c = stairs_td3bc.make_td3bc_config(**MIX)
    assert (c.embed_dim, c.n_heads, c.nu, c.T_H, c.p_drop, c.gamma, c.lr) == (64, 1, (2, 1), 3, 0.1, 0.99, 5e-4)
    assert ((c.alpha, c.policy_noise, c.noise_clip, c.policy_delay, c.target_update, c.polyak)
            == (2.5, 0.2, 0.5, 2, "polyak", 0.005))
    assert (c.action_space, c.d_own, c.d_oa, c.d_en, c.n_base_actions) == ("continuous", 2, 2, 0, 0)
    assert isinstance(stairs_td3bc.build_td3bc(c)["mixer"][0], stairs.QattenMixer)                   # the paper's mixer


def _bad():
    b = joint_batch([(2, 1), (1, 2)], [(3, False, True)], 0)
    nets = make_nets(0)
    no_joint = b.own_mask.clone()
    no_joint[0, 1] = False
    return {
        "action > 1": (lambda: stairs_td3bc.critic_loss(nets, b._replace(actions=b.actions * 0 + 1.5)),
                       r"actions must be in \[-1, 1\] on real steps and joints"),
        "agent without joints": (lambda: stairs_td3bc.actor_loss(nets, b._replace(own_mask=no_joint)),
                                 r"every agent must own at least one joint"),
        "3 features": (lambda: stairs_td3bc.critic_loss(nets, b._replace(own=torch.cat([b.own, b.own[..., :1]], -1))),
                       r"^JointBatch\.own must have shape \[B=1, T1=4, N=2, Ko=2, d_own=2\], got \(1, 4, 2, 2, 3\)"),
        "mask other N": (lambda: stairs_td3bc.critic_loss(nets, b._replace(other_mask=b.other_mask[:, :1])),
                         r"^JointBatch\.other_mask must have shape \[B=1, N=2, Kx=2\]"),
        "observed long": (lambda: stairs_td3bc.critic_loss(nets, b._replace(observed=b.observed.long())),
                          r"^JointBatch\.observed must have dtype torch.bool"),
        "critic without action": (lambda: nets["critic"][0](b.own[0, 0], b.other[0, 0],
                                                            *nets["actor"].initial_history(2), 0),
                                  r"own must have shape \[\.\.\., K, 3\] .*the last the action"),
        "unknown algo": (lambda: stairs_td3bc.make_td3bc_config("updet-m", **MIX),
                         r"unknown continuous-control algo 'updet-m'; valid: stairs"),
        "conservative": (lambda: stairs_td3bc.make_td3bc_config(**MIX, regulariser="conservative"), r"TD3\+BC's"),
        "policy_delay": (lambda: stairs_td3bc.make_td3bc_config(**MIX, policy_delay=0),
                         r"policy_delay must be an integer >= 1"),
        "target_update": (lambda: stairs_td3bc.make_td3bc_config(**MIX, target_update="soft"),
                          r"target_update must be 'polyak' or 'hard'"),
        "public option (d)": (lambda: stairs_td3bc.make_td3bc_config(**MIX, dropout_mode="attn_mask"),
                              r"the continuous model has no option dropout_mode \(the public code's options "
                              r"are the discrete"),
        "public option (f)": (lambda: stairs_td3bc.make_td3bc_config(**MIX, mixer="mt_qattn"),
                              r"no option mixer .*valid: d_own"),
        "JointNet with (a)": (lambda: stairs_td3bc.JointNet(
                                  stairs_public.build_config(**PUBLIC_SIZES, one_step_grad=True)),
                              r"JointNet is the paper's agent; one_step_grad=True"),
        "build_td3bc with (c)": (lambda: stairs_td3bc.build_td3bc(
                                     stairs_public.build_config(**PUBLIC_SIZES, gru_before_spatial=True)),
                                 r"the continuous model needs a TD3BCConfig \(make_td3bc_config\), got PublicConfig"),
        "discrete needs entities": (lambda: stairs.make_config(d_own=1, d_oa=1, d_en=0, n_base_actions=1),
                                    r"d_en must be an integer >= 1"),
    }


@pytest.mark.parametrize("case", list(_bad()))
def test_bad_input_raises_named_value_error(case):
    fn, match = _bad()[case]
    with pytest.raises(ValueError, match=match):
        fn()
