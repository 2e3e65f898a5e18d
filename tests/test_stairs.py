"""Executable specification of stairs.py's model against the paper (paper/stairs-former.tex).

Each test is a property over hypothesis-drawn sizes and cites the section / equation it checks:
eq. (2) entity embeddings, eq. (3) recursive Spatial-Former, eq. (4) temporal module, eq. (5)
dual FFN, §4.3 token dropout, the unroll over whole episodes, bad input and the configurations
(§4.4's mixer and loss are test_stairs_loss.py's). Comparisons against oracles written out here run
in float64 (modules and inputs are `.double()`d). The configuration under test is `make_config` and
`build_agent`, `build_mixer`, `stairs_loss` below (the paper's; test_stairs_loss.py imports them and
the helpers from here); test_stairs_public.py runs the same properties on the public code's variants
by swapping them in both files, so the oracles read the options they implement from the config.
"""
import contextlib
import functools
import math

import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

import stairs
from models import stairs_public

torch.set_num_threads(1)

SIZES = dict(d_own=3, d_oa=4, d_en=5, n_base_actions=4, d_state_ally=3, d_state_en=2)
SMALL = dict(embed_dim=16, ffn_mult=2, mixer_dim=8, mixer_heads=2)
seeds = st.integers(0, 2**16)
close = torch.testing.assert_close  # float64 defaults: rtol 1e-7, atol 1e-7


def make_config(algo="stairs", **overrides):
    """The configuration under test: `algo` with the sizes above and `overrides`."""
    return stairs.make_config(algo, **{**SIZES, **overrides})


build_agent, build_mixer, stairs_loss = stairs.StairsAgent, stairs.make_mixer, stairs.stairs_loss


def option(cfg, key: str):
    """cfg's value of a public-code option (test_stairs_public runs these properties on
    stairs_public.PublicConfig); the paper's value for a StairsConfig, which has none."""
    return getattr(cfg, key, stairs_public.PAPER_VALUES[key])


def make_agent(algo="stairs", seed=0, **overrides):
    """A float64 agent with small dims; `overrides` go to make_config."""
    torch.manual_seed(seed)
    return build_agent(make_config(algo, **{**SMALL, **overrides})).double()


def make_mixer(cfg, seed=0):
    """A float64 mixer of the kind cfg.mixer names."""
    torch.manual_seed(seed)
    return build_mixer(cfg).double()


def randn(gen, *shape):
    return torch.randn(*shape, generator=gen, dtype=torch.float64)


def tokens(gen, lead, Ka, Ke):
    """Random raw tokens own [*lead, d_own], oa [*lead, Ka, d_oa], en [*lead, Ke, d_en]."""
    return (randn(gen, *lead, SIZES["d_own"]), randn(gen, *lead, Ka, SIZES["d_oa"]),
            randn(gen, *lead, Ke, SIZES["d_en"]))


def histories(agent, gen, R):
    """Non-zero histories (h_L, h_H) so that the history tokens matter."""
    D = agent.cfg.embed_dim
    return randn(gen, R, D), (randn(gen, R, D) if agent.cfg.temporal else None)


def make_batch(cfg, episodes, N, Ka, Ke, seed, extra_pad=0):
    """A stairs.Batch of len(episodes) whole episodes, as stored in ODIS files.

    episodes: list of (length >= 1, terminated at the last real step, bootstrap slot t=length
    stored). T1 = longest + 1 + extra_pad. Real steps: at least one available action per agent and
    the dataset action available. The slot t=length holds an observation with available actions
    only when "stored" (a timeout), otherwise its avail is all-zero, as are later slots.
    Observations and states are random everywhere (padding must not matter).
    """
    gen = torch.Generator().manual_seed(seed)
    B, T1 = len(episodes), max(n for n, _, _ in episodes) + 1 + extra_pad
    A = cfg.n_base_actions + (Ke if cfg.entity_actions else 0)
    own, oa, en = tokens(gen, (B, T1, N), Ka, Ke)
    actions = torch.randint(0, A, (B, T1, N), generator=gen)
    avail = (torch.rand(B, T1, N, A, generator=gen) < 0.5) | torch.nn.functional.one_hot(actions, A).bool()
    filled = torch.zeros(B, T1, dtype=torch.bool)
    terminated = torch.zeros(B, T1, dtype=torch.bool)
    for b, (n, term, stored) in enumerate(episodes):
        filled[b, :n] = True
        terminated[b, n - 1] = term
        avail[b, n + (1 if stored else 0):] = False
        actions[b, n:] = 0
    reward = randn(gen, B, T1) * filled
    return stairs.Batch(own, oa, en, randn(gen, B, T1, N, cfg.d_state_ally), randn(gen, B, T1, Ke, cfg.d_state_en),
                        actions, avail, reward, terminated, filled)


episodes_st = st.lists(st.tuples(st.integers(1, 4), st.booleans(), st.booleans()), min_size=1, max_size=3)


def networks(algo, seed, **overrides):
    """Online and target agent + mixer (different weights, so the target really is another network)."""
    agent, target = (make_agent(algo, seed + i, **overrides) for i in (0, 1))
    return agent, make_mixer(agent.cfg, seed + 2), target, make_mixer(agent.cfg, seed + 3)


@contextlib.contextmanager
def recording_unroll():
    """Wrap stairs.unroll (as stairs_loss calls it) to record (agent, keep, Q) of every call."""
    calls, real_unroll = [], stairs.unroll

    def spy(agent, own, oa, en, n_steps, keep=None, precision="fp32"):
        q = real_unroll(agent, own, oa, en, n_steps, keep, precision)
        calls.append((agent, keep, q))
        return q
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(stairs, "unroll", spy)
        yield calls


def step_loop(agent, own, oa, en, n, keep=None):
    """Per-step oracle of one episode: agent.forward for t = 0 .. n-1 from zero histories -> list of [N, A]."""
    h_L, h_H = agent.initial_history(own.shape[1])
    qs = []
    for t in range(n):
        out = agent(own[t], oa[t], en[t], h_L, h_H, t, None if keep is None else keep[t])
        qs.append(out.q)
        h_L, h_H = out.h_L, out.h_H
    return qs


# ----------------------------------------------------------------------------------------------
# Entity tokens: permutations, any counts, padding (eq. 2)


@given(R=st.integers(1, 3), Ka=st.integers(0, 4), Ke=st.integers(0, 4), t=st.integers(0, 6),
       seed=seeds)
def test_token_order_is_irrelevant_one_step(R, Ka, Ke, t, seed):
    """eq. (2)-(3): the tokens form a set. Permuting oa tokens changes no Q-value; permuting en tokens
    permutes the entity-action values Q[n_base + j] the same way; base-action values and histories stay."""
    agent, gen = make_agent(seed=seed), torch.Generator().manual_seed(seed)
    own, oa, en = tokens(gen, (R,), Ka, Ke)
    h_L, h_H = histories(agent, gen, R)
    pa, pe = torch.randperm(Ka, generator=gen), torch.randperm(Ke, generator=gen)
    out, perm = agent(own, oa, en, h_L, h_H, t), agent(own, oa[:, pa], en[:, pe], h_L, h_H, t)
    n = agent.cfg.n_base_actions
    close(perm.q[:, :n], out.q[:, :n])
    close(perm.q[:, n:], out.q[:, n + pe])
    close(perm.h_L, out.h_L)
    if h_H is not None:
        close(perm.h_H, out.h_H)


@given(episodes=episodes_st, N=st.integers(1, 3), Ka=st.integers(0, 3), Ke=st.integers(1, 3),
       seed=seeds)
def test_token_order_is_irrelevant_whole_episode(episodes, N, Ka, Ke, seed):
    """eq. (2)-(4) over an unrolled episode: a different random token order at every step, agent and
    episode leaves the base-action Q unchanged and permutes the entity-action Q with the en tokens
    (so the histories carried between steps are permutation-invariant too)."""
    agent, gen = make_agent(seed=seed), torch.Generator().manual_seed(seed)
    b = make_batch(agent.cfg, episodes, N, Ka, Ke, seed)
    lens = b.filled.sum(1)
    pa = torch.rand(*b.oa.shape[:-1], generator=gen).argsort(-1)            # [B, T1, N, Ka]
    pe = torch.rand(*b.en.shape[:-1], generator=gen).argsort(-1)            # [B, T1, N, Ke]
    oa_p = b.oa.gather(-2, pa[..., None].expand_as(b.oa))
    en_p = b.en.gather(-2, pe[..., None].expand_as(b.en))
    q, qp = stairs.unroll(agent, b.own, b.oa, b.en, lens), stairs.unroll(agent, b.own, oa_p, en_p, lens)
    n = agent.cfg.n_base_actions
    close(qp[..., :n], q[..., :n])
    close(qp[..., n:], q[..., n:].gather(-1, pe))


@given(R=st.integers(1, 3), Ka=st.integers(0, 4), Ke=st.integers(0, 4), entity_actions=st.booleans(), seed=seeds)
def test_one_set_of_weights_for_any_entity_count(R, Ka, Ke, entity_actions, seed):
    """eq. (2): one linear map per entity type, so the same weights take any Ka, Ke (also Ka = 0, Ke = 0);
    A = n_base + Ke with entity actions (UPDeT head), n_base without; the parameter count is fixed
    by the config alone."""
    agent, gen = make_agent(seed=seed, entity_actions=entity_actions), torch.Generator().manual_seed(seed)
    n_params = stairs.count_parameters(agent)
    own, oa, en = tokens(gen, (R,), Ka, Ke)
    out = agent(own, oa, en, *histories(agent, gen, R), 0)
    assert out.q.shape == (R, agent.cfg.n_base_actions + (Ke if entity_actions else 0)) == (R, agent.n_actions(Ke))
    assert torch.isfinite(out.q).all()
    assert stairs.count_parameters(agent) == n_params
    assert stairs.count_parameters(make_agent(seed=seed + 1, entity_actions=entity_actions)) == n_params


@given(R=st.integers(1, 3), Ka=st.integers(0, 3), Ke=st.integers(0, 3), Pa=st.integers(0, 2), Pe=st.integers(0, 2),
       t=st.integers(0, 5), seed=seeds)
def test_padded_tokens_change_nothing_one_step(R, Ka, Ke, Pa, Pe, t, seed):
    """Padding mask (keep=False): junk oa/en tokens appended to a real observation give the same
    base-action Q, the same Q for the real entities and the same histories."""
    agent, gen = make_agent(seed=seed), torch.Generator().manual_seed(seed)
    own, oa, en = tokens(gen, (R,), Ka, Ke)
    _, junk_oa, junk_en = tokens(gen, (R,), Pa, Pe)
    h_L, h_H = histories(agent, gen, R)
    keep = torch.cat([torch.ones(R, 1 + Ka, dtype=torch.bool), torch.zeros(R, Pa, dtype=torch.bool),
                      torch.ones(R, Ke, dtype=torch.bool), torch.zeros(R, Pe, dtype=torch.bool)], 1)
    real = agent(own, oa, en, h_L, h_H, t)
    padded = agent(own, torch.cat([oa, junk_oa], 1), torch.cat([en, 100 * junk_en], 1), h_L, h_H, t, keep=keep)
    close(padded.q[:, :agent.n_actions(Ke)], real.q)
    close(padded.h_L, real.h_L)
    close(padded.h_H, real.h_H)


@given(episodes=episodes_st, N=st.integers(1, 3), Ka=st.integers(0, 2), Ke=st.integers(0, 2),
       Pa=st.integers(1, 2), Pe=st.integers(0, 2), seed=seeds)
def test_padded_tokens_change_nothing_whole_episode(episodes, N, Ka, Ke, Pa, Pe, seed):
    """Mixing tasks with different entity counts in one batch: padding tokens (keep=False at every
    step) leave every Q of the real tokens unchanged over whole unrolled episodes (same histories)."""
    agent, gen = make_agent(seed=seed), torch.Generator().manual_seed(seed)
    b = make_batch(agent.cfg, episodes, N, Ka, Ke, seed)
    lens, lead = b.filled.sum(1), b.own.shape[:3]
    _, junk_oa, junk_en = tokens(gen, lead, Pa, Pe)
    mask = lambda k, value: torch.full((*lead, k), value)
    keep = torch.cat([mask(1 + Ka, True), mask(Pa, False), mask(Ke, True), mask(Pe, False)], -1)
    q = stairs.unroll(agent, b.own, b.oa, b.en, lens)
    qp = stairs.unroll(agent, b.own, torch.cat([b.oa, junk_oa], -2), torch.cat([b.en, junk_en], -2), lens, keep)
    close(qp[..., :agent.n_actions(Ke)], q)


# ----------------------------------------------------------------------------------------------
# Temporal module (eq. 4)


@given(T=st.integers(1, 7), T_H=st.integers(1, 9), R=st.integers(1, 2), seed=seeds)
def test_history_schedule(T, T_H, R, seed):
    """eq. (4): h_L_t = z_sp[-2] changes every step; h_H_t = GRU(h_H_{t-1}, h_L_t) exactly when
    t mod T_H == 0, else h_H_{t-1} (also T_H = 1 and T_H > T); both histories are zero at t = 0.
    With the public code's `gru_before_spatial` the GRU runs on h_L_{t-1} before the spatial pass
    (also at t = 0, on zeros) and its output is the h_H token of the same step."""
    agent, gen = make_agent(seed=seed, T_H=T_H), torch.Generator().manual_seed(seed)
    own, oa, en = tokens(gen, (T, R), 2, 2)
    h_L, h_H = agent.initial_history(R)
    assert not h_L.any() and not h_H.any()                                   # zero at t = 0
    q0 = stairs.unroll(agent, own[None], oa[None], en[None], torch.tensor([T]))  # unroll starts from zeros too
    for t in range(T):
        out = agent(own[t], oa[t], en[t], h_L, h_H, t)
        if t == 0:
            close(q0[0, 0], out.q)
        fires = t % T_H == 0
        assert (out.h_L != h_L).any(-1).all(), f"h_L did not change at t={t}"
        if not fires:
            assert torch.equal(out.h_H, h_H), f"h_H changed at t={t}, T_H={T_H}"
        elif option(agent.cfg, "gru_before_spatial"):
            close(out.h_H, agent.gru(h_L, h_H))
            if T_H > 1:  # the fresh h_H is the token of this step: same Q as a non-firing step fed it
                close(out.q, agent(own[t], oa[t], en[t], h_L, agent.gru(h_L, h_H), 1).q)
        else:
            close(out.h_H, agent.gru(out.h_L, h_H))
        if fires:
            assert (out.h_H != h_H).any(-1).all(), f"h_H did not change at t={t}"
        h_L, h_H = out.h_L, out.h_H


@given(episodes=episodes_st, N=st.integers(1, 2), cut=st.integers(0, 3), algo=st.sampled_from(stairs.ALGOS),
       seed=seeds)
def test_causality(episodes, N, cut, algo, seed):
    """eq. (4) is a recurrence: Q at step t depends on inputs at steps <= t only. Changing every
    input after step `cut` leaves Q at steps <= cut unchanged (and does change Q after it)."""
    agent, gen = make_agent(algo, seed), torch.Generator().manual_seed(seed)
    b = make_batch(agent.cfg, episodes, N, 2, 2, seed)
    lens = b.filled.sum(1)
    later = torch.arange(b.own.shape[1]) > cut                                # [T1]

    def perturb(x):                                                             # x [B, T1, ...]
        return x + later.view(1, -1, *[1] * (x.dim() - 2)) * randn(gen, *x.shape)
    q = stairs.unroll(agent, b.own, b.oa, b.en, lens)
    q2 = stairs.unroll(agent, perturb(b.own), perturb(b.oa), perturb(b.en), lens)
    close(q2[:, :cut + 1], q[:, :cut + 1], rtol=0, atol=0)
    real_later = b.filled[:, cut + 1:]
    if real_later.any():
        assert not torch.allclose(q2[:, cut + 1:][real_later], q[:, cut + 1:][real_later])


# ----------------------------------------------------------------------------------------------
# Spatial-Former (eq. 3) and dual FFN (eq. 5)


def spatial_oracle(agent, own, oa, en, h_L, h_H):
    """eq. (2)-(4) written out: z^0 = [e, h_L, h_H]; per layer l: z^l_0 = 0, z^l_{j+1} = f(z^l_j + z^{l-1}),
    z^l = z^l_{nu_l}; Q from the own token (base actions) and the en tokens; h_L = z_sp[-2] (or [-1]).
    The public code's `one_step_grad`: no gradient through the first recursion of layer 1 (if nu_1 > 1),
    and its `out_proj` before the Q head."""
    e = torch.cat([agent.W_own(own)[:, None], agent.W_oa(oa), agent.W_en(en)], 1)        # eq. (2)
    z = torch.cat([e, h_L[:, None]] + ([h_H[:, None]] if h_H is not None else []), 1)    # z^0
    for l, nu_l in enumerate(agent.cfg.nu):
        z_l = torch.zeros_like(z)                                                        # z^l_0 = 0
        for j in range(nu_l):
            z_l = agent.layers[l](z_l + z, None)[0]                                     # eq. (3)
            if option(agent.cfg, "one_step_grad") and l == 0 and j == 0 and nu_l > 1:
                z_l = z_l.detach()
        z = z_l
    out = z if getattr(agent, "out_proj", None) is None else agent.out_proj(z)
    Ke, K = en.shape[1], e.shape[1]
    q = agent.q_base(out[:, 0])
    if agent.cfg.entity_actions:
        q = torch.cat([q, agent.q_entity(out[:, K - Ke:K]).squeeze(-1)], 1)
    return q, z[:, K]


@given(nu=st.lists(st.integers(1, 3), min_size=1, max_size=3), R=st.integers(1, 3), Ka=st.integers(0, 3),
       Ke=st.integers(0, 3), temporal=st.booleans(), dual_ffn=st.booleans(),
       n_heads=st.sampled_from([1, 2, 4]), t=st.integers(1, 5), seed=seeds)
def test_spatial_former_equals_eq3_loop(nu, R, Ka, Ke, temporal, dual_ffn, n_heads, t, seed):
    """Oracle for eq. (3): agent.forward equals the slow loop over recursions in spatial_oracle, for
    any nu = (nu_1, .., nu_M), in value and in the gradient of every parameter."""
    agent = make_agent(seed=seed, nu=tuple(nu), temporal=temporal, dual_ffn=dual_ffn, n_heads=n_heads,
                       T_H=100)                                     # t = 1..5: no GRU update here
    gen = torch.Generator().manual_seed(seed)
    own, oa, en = tokens(gen, (R,), Ka, Ke)
    h_L, h_H = histories(agent, gen, R)
    out = agent(own, oa, en, h_L, h_H, t)
    q, h_L_new = spatial_oracle(agent, own, oa, en, h_L, h_H)
    close(out.q, q)
    close(out.h_L, h_L_new)
    params, w = list(agent.parameters()), randn(gen, *q.shape)

    def grads(y):
        gs = torch.autograd.grad(y, params, allow_unused=True, retain_graph=True)
        return [torch.zeros_like(p) if g is None else g for p, g in zip(params, gs)]
    for g, g_oracle in zip(grads((out.q * w).sum() + out.h_L.sum()), grads((q * w).sum() + h_L_new.sum())):
        close(g, g_oracle)


@given(episodes=st.lists(st.tuples(st.integers(0, 5), st.booleans(), st.booleans()), min_size=1, max_size=4),
       N=st.integers(1, 3), Ka=st.integers(0, 2), Ke=st.integers(0, 2), p=st.sampled_from([0.0, 0.5]),
       algo=st.sampled_from(stairs.ALGOS), seed=seeds)
def test_unroll_equals_plain_unroll_and_step_loop(episodes, N, Ka, Ke, p, algo, seed):
    """Oracle for the packing / sorting / scatter of unroll: Q of episodes of different lengths (also 0)
    equals stairs.unroll_plain (every row through every step) and a per-episode loop of agent.forward
    from zero histories written here (eq. 4), with the same token keep mask; Q is exactly zero beyond
    n_steps."""
    agent = make_agent(algo, seed)
    gen = torch.Generator().manual_seed(seed)
    lens = torch.tensor([n for n, _, _ in episodes])
    B, T1 = len(episodes), int(lens.max()) + 1
    own, oa, en = tokens(gen, (B, T1, N), Ka, Ke)
    keep = stairs.token_keep_mask((B, T1, N), Ka, Ke, p, generator=gen)
    q = stairs.unroll(agent, own, oa, en, lens, keep)
    assert q.shape == (B, T1, N, agent.n_actions(Ke))
    close(q, stairs.unroll_plain(agent, own, oa, en, lens, keep))
    for b in range(B):
        n = int(lens[b])
        for t, q_t in enumerate(step_loop(agent, own[b], oa[b], en[b], n, keep[b])):
            close(q[b, t], q_t)
        assert not q[b, n:].any()


def test_entity_outputs_ignore_ffn_his_with_one_layer_one_recursion():
    """eq. (5) dual FFN: with M = 1, nu = (1,) the history tokens' FFN_his output is never read by
    the Q head at that step, so all Q-values have exactly zero gradient w.r.t. FFN_his (while h_L
    does depend on it). With a second recursion or a shared FFN (dual_ffn=False) it is non-zero."""
    def grads(**kw):
        agent, gen = make_agent(seed=0, **kw), torch.Generator().manual_seed(0)
        own, oa, en = tokens(gen, (3,), 2, 3)
        out = agent(own, oa, en, *histories(agent, gen, 3), 1)
        ffn = agent.layers[0].ffn_his if agent.cfg.dual_ffn else agent.layers[0].ffn_obs
        g_q = torch.autograd.grad(out.q.sum(), list(ffn.parameters()), allow_unused=True, retain_graph=True)
        w = torch.randn(out.h_L.shape, generator=gen)                # not .sum(): a LayerNorm output sums to a constant
        g_h = torch.autograd.grad((out.h_L * w).sum(), list(ffn.parameters()), allow_unused=True)
        norm = lambda gs: sum(0.0 if g is None else g.abs().sum().item() for g in gs)
        return norm(g_q), norm(g_h)
    g_q, g_h = grads(nu=(1,), dual_ffn=True)
    assert g_q == 0.0 and g_h > 0
    assert grads(nu=(2,), dual_ffn=True)[0] > 0
    assert grads(nu=(1, 1), dual_ffn=True)[0] > 0
    assert make_agent(nu=(1,), dual_ffn=False).layers[0].ffn_his is None
    assert grads(nu=(1,), dual_ffn=False)[0] > 0   # the one shared FFN carries the entity tokens too


@given(nu=st.lists(st.integers(1, 2), min_size=1, max_size=2), R=st.integers(1, 3), Ka=st.integers(0, 2),
       Ke=st.integers(0, 3), n_heads=st.sampled_from([1, 2]), tau=st.sampled_from([1.0, 0.5, 0.1]),
       seed=seeds)
def test_attention_weights_for_inspection(nu, R, Ka, Ke, n_heads, tau, seed):
    """Attention maps (appendix figures, attention sharpening): want_attn=True returns one [R, H, L, L]
    tensor per layer application; rows are softmax(q k^T / (tau sqrt(Dh))) and sum to 1; a dropped key
    column is exactly zero (with the public code's "attn_mask" a dropped token's own row is uniform)."""
    agent = make_agent(seed=seed, nu=tuple(nu), n_heads=n_heads, tau=tau)
    gen = torch.Generator().manual_seed(seed)
    own, oa, en = tokens(gen, (R,), Ka, Ke)
    h_L, h_H = histories(agent, gen, R)
    L = 3 + Ka + Ke
    keep = stairs.token_keep_mask((R,), Ka, Ke, 0.5, generator=gen)
    out = agent(own, oa, en, h_L, h_H, 1, keep=keep, want_attn=True)
    keep_all = torch.cat([keep, torch.ones(R, 2, dtype=torch.bool)], 1)                # [R, L]
    assert len(out.attn) == sum(nu)
    for a in out.attn:
        assert a.shape == (R, n_heads, L, L)
        close(a.sum(-1), torch.ones(R, n_heads, L, dtype=a.dtype))
        kept_query = keep_all[:, None, :, None].expand_as(a)
        dropped_key = ~keep_all[:, None, None, :].expand_as(a)
        assert not a[kept_query & dropped_key].any()
        if option(agent.cfg, "dropout_mode") == "remove":
            assert not a[dropped_key].any()
        else:
            close(a[~kept_query], torch.full_like(a[~kept_query], 1 / L))
    # the training path (fused scaled_dot_product_attention) computes the same outputs
    fused = agent(own, oa, en, h_L, h_H, 1, keep=keep)
    assert fused.attn is None
    for x, y in zip(fused[:3], out[:3]):
        close(x, y)
    # first application, by hand: z^0 = [e, h_L, h_H] with no bias where every token is kept
    full = agent(own, oa, en, h_L, h_H, 1, want_attn=True).attn[0]
    z0 = torch.cat([agent.embed(own, oa, en), h_L[:, None], h_H[:, None]], 1)
    q_, k_, _ = agent.layers[0].qkv(z0).view(R, L, 3, n_heads, -1).permute(2, 0, 3, 1, 4)
    close(full, (q_ @ k_.transpose(-1, -2) / (tau * math.sqrt(agent.cfg.embed_dim // n_heads))).softmax(-1))


@given(R=st.integers(1, 4), K=st.integers(1, 6), n_heads=st.sampled_from([1, 2]), p=st.floats(0.0, 0.9),
       want_attn=st.booleans(), seed=seeds)
def test_layer_gradients_equal_masked_fill_attention(R, K, n_heads, p, want_attn, seed):
    """Oracle, forward *and* backward: a Spatial-Former layer under a dropout bias equals the same layer
    written with softmax(masked_fill(q k^T * scale, mask == 0, -1e9)) v (with the public code's
    "attn_mask" a dropped token's row is masked entirely: uniform, no gradient to q or k). float32,
    the training dtype."""
    torch.manual_seed(seed)
    agent = build_agent(make_config(**SMALL, n_heads=n_heads))
    cfg, layer, mode = agent.cfg, agent.layers[0], option(agent.cfg, "dropout_mode")
    n_his, D, H = cfg.n_his, cfg.embed_dim, n_heads
    L = K + n_his
    gen = torch.Generator().manual_seed(seed)
    keep = torch.rand(R, K, generator=gen) >= p
    keep[:, 0] = True                                                         # the own token, never dropped
    z = torch.randn(R, L, D, generator=gen, requires_grad=True)
    w = torch.randn(R, L, D, generator=gen)                                   # a weighted sum: LayerNorm rows sum to 0
    params = [z, *layer.parameters()]
    y, _ = layer(z, agent.attention_bias(keep), want_attn)
    g = torch.autograd.grad((y * w).sum(), params)
    q, k, v = layer.qkv(z).view(R, L, 3, H, D // H).transpose(1, 3).unbind(2)  # [R, H, L, Dh] each
    kept = torch.cat([keep, torch.ones(R, n_his, dtype=torch.bool)], 1)       # [R, L]
    pair = kept[:, None, :] & (kept[:, :, None] if mode == "attn_mask" else True)  # [R, query, key]
    a = (q @ k.transpose(-1, -2) * layer.scale).masked_fill(~pair[:, None], -1e9).softmax(-1)
    x = layer.ln1(z + layer.proj((a @ v).transpose(1, 2).reshape(R, L, D)))   # [R, H, L, Dh] -> [R, L, D]
    y_ref = layer.ln2(x + torch.cat([layer.ffn_obs(x[:, :-n_his]), layer.ffn_his(x[:, -n_his:])], 1))
    g_ref = torch.autograd.grad((y_ref * w).sum(), params)
    torch.testing.assert_close(y, y_ref, atol=1e-5, rtol=1e-4)
    for name, a_, b_ in zip(["z", *(n for n, _ in layer.named_parameters())], g, g_ref):
        torch.testing.assert_close(a_, b_, atol=1e-4, rtol=1e-3, msg=lambda m: f"d/d{name}: {m}")


# ----------------------------------------------------------------------------------------------
# Token dropout (§4.3)


@given(lead=st.tuples(st.integers(1, 50), st.integers(1, 4)), Ka=st.integers(0, 4), Ke=st.integers(0, 4),
       p=st.floats(0.0, 0.99), seed=seeds)
def test_dropout_exclusions(lead, Ka, Ke, p, seed):
    """§4.3: a token is never dropped if it is (1) the own token, (2) a history token (not part of the
    keep mask: in attention_bias every kept query, history tokens included, masks exactly the dropped
    entity keys, never the last n_his columns), or (3) the entity token tied to the dataset action."""
    gen = torch.Generator().manual_seed(seed)
    target = torch.randint(-1, Ke, lead, generator=gen)
    for _ in range(20):
        keep = stairs.token_keep_mask(lead, Ka, Ke, p, target, gen)
        assert keep.shape == (*lead, 1 + Ka + Ke) and keep.dtype == torch.bool
        assert keep[..., 0].all()                                                        # (1)
        tied = target >= 0
        assert keep[..., 1 + Ka:][tied].gather(-1, target[tied][:, None]).all()         # (3)
        for n_his in (1, 2):                                                              # (2)
            flat = keep.reshape(-1, 1 + Ka + Ke)
            R, L = flat.shape[0], flat.shape[1] + n_his
            keep_all = torch.cat([flat, torch.ones(R, n_his, dtype=torch.bool)], 1)   # [R, L]
            bias = stairs.attention_bias(flat, n_his)
            masked = (bias < -1e30).squeeze(1).expand(R, L, L)                         # [R, query, key]
            # every kept query (own, kept entities, history tokens) sees exactly the kept tokens
            assert torch.equal(masked[keep_all], (~keep_all)[:, None, :].expand(R, L, L)[keep_all])
            assert not bias[..., -n_his:].any()


def test_dropout_keeps_the_dataset_action_entity_inside_the_loss():
    """§4.3 (3) inside stairs_loss: the keep mask passed to the online unroll keeps, at every real
    step, the en token whose entity action is the dataset action (also with p close to 1); other
    tokens are dropped, which changes the training loss but not the evaluation loss."""
    agent, mixer, target, target_mixer = networks("stairs", 0, p_drop=0.9)
    b = make_batch(agent.cfg, [(4, True, False), (3, False, True)], 3, 2, 3, seed=0)
    with recording_unroll() as calls:
        loss, _ = stairs_loss(agent, mixer, target, target_mixer, b, torch.Generator().manual_seed(0))
    assert not torch.allclose(loss, stairs_loss(agent, mixer, target, target_mixer, b, train=False)[0])
    keep = calls[0][1]                                        # [B, T1, N, K] of the online pass
    n, Ka = agent.cfg.n_base_actions, 2
    acts = b.actions[b.filled]
    on_entity = acts >= n
    assert on_entity.any()
    assert keep[b.filled][on_entity].gather(-1, (1 + Ka + acts[on_entity] - n)[:, None]).all()
    assert not keep.all()
    assert all(k is None for _, k, _ in calls[1:])           # the target pass has no dropout


@pytest.mark.parametrize("p", [0.05, 0.1, 0.3, 0.7])
def test_dropout_rate_matches_p(p):
    """§4.3: every eligible token (oa, and en not tied to the action) is dropped with probability p.
    Fixed seed and a 6-sigma bound over 2.4e5 eligible draws: cannot flake."""
    gen = torch.Generator().manual_seed(1234)
    Ka, Ke, shape = 2, 3, (20000, 4)
    target = torch.randint(-1, Ke, shape, generator=gen)
    keep = stairs.token_keep_mask(shape, Ka, Ke, p, target, gen)
    eligible = torch.ones(*shape, 1 + Ka + Ke, dtype=torch.bool)
    eligible[..., 0] = False
    eligible[..., 1 + Ka:] &= ~torch.nn.functional.one_hot(target + 1, Ke + 1)[..., 1:].bool()
    n = int(eligible.sum())
    assert n >= 100_000
    rate = 1 - keep[eligible].double().mean().item()
    assert abs(rate - p) < 6 * math.sqrt(p * (1 - p) / n)


@given(episodes=episodes_st, N=st.integers(1, 2), Ka=st.integers(0, 2), Ke=st.integers(1, 2),
       algo=st.sampled_from(["stairs", "wo_temporal", "wo_spatial"]), seed=seeds)
def test_no_dropout_at_evaluation(episodes, N, Ka, Ke, algo, seed):
    """§4.3 dropout is for training only: stairs_loss(train=False) is deterministic (any generator)
    and equals the loss of the same weights with p_drop = 0, as does unroll without a keep mask."""
    agent, mixer, target, target_mixer = nets = networks(algo, seed, p_drop=0.5)
    b = make_batch(agent.cfg, episodes, N, Ka, Ke, seed)
    evals = [stairs_loss(*nets, b, torch.Generator().manual_seed(s), train=False)[0] for s in (0, 1)]
    no_drop = networks(algo, seed, p_drop=0.0)
    close(evals[0], evals[1], rtol=0, atol=0)
    close(evals[0], stairs_loss(*no_drop, b, train=True)[0])
    lens = b.filled.sum(1)
    q, q_no_drop = (stairs.unroll(ag, b.own, b.oa, b.en, lens) for ag in (agent, no_drop[0]))
    close(q, q_no_drop, rtol=0, atol=0)


@given(R=st.integers(1, 3), kept_oa=st.lists(st.booleans(), max_size=4), kept_en=st.lists(st.booleans(), max_size=4),
       t=st.integers(0, 4), seed=seeds)
def test_dropping_by_mask_equals_removing_the_token(R, kept_oa, kept_en, t, seed):
    """§4.3: dropping tokens through the keep mask gives, for the kept tokens, the same outputs as
    physically removing them from the input: base-action Q, Q of kept entities, h_L and h_H."""
    agent = make_agent(seed=seed)
    gen = torch.Generator().manual_seed(seed)
    Ka, Ke = len(kept_oa), len(kept_en)
    own, oa, en = tokens(gen, (R,), Ka, Ke)
    h_L, h_H = histories(agent, gen, R)
    ka, ke = torch.tensor(kept_oa, dtype=torch.bool), torch.tensor(kept_en, dtype=torch.bool)
    keep = torch.cat([torch.ones(1, dtype=torch.bool), ka, ke])[None].expand(R, -1)
    masked = agent(own, oa, en, h_L, h_H, t, keep=keep)
    removed = agent(own, oa[:, ka], en[:, ke], h_L, h_H, t)
    n = agent.cfg.n_base_actions
    close(masked.q[:, :n], removed.q[:, :n])
    close(masked.q[:, n:][:, ke], removed.q[:, n:])
    close(masked.h_L, removed.h_L)
    close(masked.h_H, removed.h_H)


# ----------------------------------------------------------------------------------------------
# Bad input: ValueError naming the argument and the expected shape / range


@functools.cache
def _bad_inputs():
    """case -> (call, regex the ValueError message must match)."""
    a, z = make_agent(), (lambda *shape: torch.zeros(*shape, dtype=torch.float64))
    own, oa, en, h = z(2, 3), z(2, 1, 4), z(2, 2, 5), z(2, 16)                # R = 2, Ka = 1, Ke = 2
    ep = z(1, 2, 1, 3), z(1, 2, 1, 0, 4)                                     # one episode, T1 = 2, N = 1
    cfg = lambda **kw: stairs.make_config(**SIZES, **kw)
    b = make_batch(a.cfg, [(3, True, False)], 2, 1, 2, seed=0)               # A = n_base + Ke = 6
    bad_action = b.actions.clone()
    bad_action[0, 1, 0] = 6
    nets = networks("stairs", 0)
    return {
        "own rank": (lambda: a.check_inputs(own[0], oa, en), r"own must have shape \[\.\.\., d_own\]"),
        "oa features": (lambda: a.check_inputs(own, z(2, 1, 7), en), r"oa must have shape .*d_oa=4.*\(2, 1, 7\)"),
        "en rank": (lambda: a.check_inputs(own, oa, z(2, 5)), r"en must have shape \[\.\.\., Ke, d_en\]"),
        "leading dims": (lambda: a.check_inputs(own, oa, z(3, 2, 5)), r"leading dims differ"),
        "forward rank": (lambda: a(own[None], oa[None], en[None], h, h, 0), r"own must have shape \[R, d_own\]"),
        "unroll rank": (lambda: stairs.unroll(a, own, oa, en, torch.tensor([1, 1])),
                        r"own must have shape \[B, T1, N, d_own\]"),
        "unroll en features": (lambda: stairs.unroll(a, *ep, z(1, 2, 1, 1, 6), torch.tensor([1])),
                               r"en must have shape .*d_en=5"),
        "n_steps range": (lambda: stairs.unroll(a, *ep, z(1, 2, 1, 1, 5), torch.tensor([3])),
                          r"n_steps must be \[B=1\] with values in \[0, T1=2\]"),
        "action out of range": (lambda: stairs_loss(*nets, b._replace(actions=bad_action)),
                                r"actions must be in \[0, 6\) on real steps"),
        "T_H": (lambda: cfg(T_H=0), r"T_H must be an integer >= 1"),
        "p_drop = 1": (lambda: cfg(p_drop=1.0), r"p_drop must be in \[0, 1\)"),
        "p_drop < 0": (lambda: cfg(p_drop=-0.1), r"p_drop must be in \[0, 1\)"),
        "p of token_keep_mask": (lambda: stairs.token_keep_mask((2,), 1, 1, 1.5), r"p must be in \[0, 1\)"),
        "target_entity shape": (lambda: stairs.token_keep_mask((2,), 1, 1, 0.1, torch.zeros(3, dtype=torch.long)),
                                r"target_entity must have shape \(2,\)"),
        "unknown algo": (lambda: stairs.make_config("qmix", **SIZES), r"unknown algo 'qmix'; valid: stairs"),
        "nu": (lambda: cfg(nu=()), r"nu must be a non-empty tuple"),
        "heads": (lambda: cfg(embed_dim=10, n_heads=4), r"embed_dim \(10\) must be divisible by n_heads \(4\)"),
        "tau": (lambda: cfg(tau=0.0), r"tau .* must be > 0"),
        "mixer sizes": (lambda: stairs.QattenMixer(stairs.make_config(d_own=1, d_oa=1, d_en=1, n_base_actions=1)),
                        r"d_state_ally >= 1"),
        "plain unroll n_steps": (lambda: stairs.unroll_plain(a, *ep, z(1, 2, 1, 1, 5), torch.tensor([3])),
                                 r"n_steps must be \[B=1\] with values in \[0, T1=2\]"),
    }


@pytest.mark.parametrize("case", list(_bad_inputs()))
def test_bad_input_raises_named_value_error(case):
    """Bad input fails early with a ValueError naming the argument and the expected shape / range."""
    fn, match = _bad_inputs()[case]
    with pytest.raises(ValueError, match=match):
        fn()


# ----------------------------------------------------------------------------------------------
# Configurations (appendix table "Hyper-parameters of STAIRS-Former", the ablations, UPDeT-m)


def test_paper_defaults():
    """Appendix table: D = 64, 1 head, M = 2 with nu = (2, 1), T_H = 3, p = 0.1, tau = 1, lambda = 1,
    gamma = 0.99, Adam 5e-4, and none of the public code's options (those are stairs_public.PublicConfig's)."""
    c = stairs.make_config(**SIZES)
    assert (c.embed_dim, c.n_heads, c.nu, c.T_H, c.p_drop, c.tau) == (64, 1, (2, 1), 3, 0.1, 1.0)
    assert (c.lam, c.gamma, c.lr) == (1.0, 0.99, 5e-4)
    assert c.dual_ffn and c.temporal and c.n_his == 2 and c.regulariser == "bc"
    assert type(c) is stairs.StairsConfig and not any(hasattr(c, k) for k in stairs_public.PAPER_VALUES)
    u = stairs.make_config("updet-m", **SIZES)
    assert len(u.nu) == 1 and u.nu == (1,) and u.n_his == 1 and not u.dual_ffn and u.p_drop == 0
    assert u.regulariser == "conservative" and u.lam == 5.0
    assert stairs.make_config("wo_dropout", **SIZES, T_H=4).T_H == 4           # overrides pass through


def test_parameter_counts_of_the_ablations():
    """The ablations: recursions share weights (nu adds no parameters); w/o Spatial drops one layer,
    w/o Temporal the GRU, w/o dual FFN one FFN per layer, w/o Dropout nothing; UPDeT-m is the smallest."""
    D, m = 64, 4
    n = {a: stairs.count_parameters(build_agent(make_config(a))) for a in stairs.ALGOS}
    ffn = D * m * D + m * D + m * D * D + D
    layer = 3 * D * D + 3 * D + D * D + D + 4 * D + 2 * ffn               # qkv, proj, 2 LayerNorms, dual FFN
    gru = 6 * D * D + 6 * D
    count = lambda **kw: stairs.count_parameters(build_agent(make_config(**kw)))
    assert count(nu=(1, 1)) == count(nu=(3, 2)) == n["stairs"]
    assert n["stairs"] - n["wo_spatial"] == layer
    assert n["stairs"] - n["wo_temporal"] == gru
    assert n["stairs"] - n["wo_dual_ffn"] == 2 * ffn
    assert n["wo_dropout"] == n["stairs"] and n["wo_std"] == n["wo_st"] == n["wo_spatial"] - gru
    assert n["updet-m"] == n["wo_st"] - ffn == min(n.values())
