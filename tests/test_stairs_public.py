"""Executable specification of models/stairs_public.py: the public code's variants (a)-(f) and double Q.

The properties of test_stairs.py and test_stairs_loss.py run again here on the public code's
configurations (`variant` swaps the configuration under test of both: stairs_public's build_config,
build_agent, build_mixer and objective with one option, or all of them), followed by the properties
that only the variants have and the checks that the variants build the paper's parameters in the
same order.
"""
import contextlib
import math

import pytest
import test_stairs as paper
import test_stairs_loss as paper_loss
import torch
from hypothesis import given
from hypothesis import strategies as st
from test_stairs import (
    SIZES,
    SMALL,
    close,
    episodes_st,
    make_batch,
    networks,
    randn,
    seeds,
)

import stairs
from models import stairs_public

torch.set_num_threads(1)

OPTIONS = [*stairs_public.PUBLIC_CODE, "all"]
options = st.sampled_from(OPTIONS)
EVERY = {k: v for option in stairs_public.PUBLIC_CODE.values() for k, v in option.items()}
SMALL_MT = dict(mixer_entity_dim=8, hypernet_dim=8)          # (f)'s mixer at test_stairs.SMALL's scale


@contextlib.contextmanager
def variant(option: str, **overrides):
    """The configuration under test of test_stairs.py and test_stairs_loss.py becomes the public
    code's `option` ("all": public_code=True), with `overrides` on top."""
    keys = {**(EVERY if option == "all" else stairs_public.PUBLIC_CODE[option]), **overrides}
    with pytest.MonkeyPatch.context() as mp:
        for module in (paper, paper_loss):
            mp.setattr(module, "make_config", lambda algo="stairs", **kw: stairs_public.build_config(
                algo, **{**SIZES, **SMALL_MT, **keys, **kw}))
            mp.setattr(module, "build_agent", stairs_public.build_agent)
            mp.setattr(module, "build_mixer", stairs_public.build_mixer)
            mp.setattr(module, "stairs_loss", stairs_public.objective)
        yield


def run(test, option, **kw):
    """One example of a hypothesis property of test_stairs.py or test_stairs_loss.py under `variant(option)`."""
    with variant(option):
        test.hypothesis.inner_test(**kw)


# ----------------------------------------------------------------------------------------------
# The paper's properties on the public code's variants


@given(R=st.integers(1, 3), Ka=st.integers(0, 4), Ke=st.integers(0, 4), t=st.integers(0, 6), option=options, seed=seeds)
def test_token_order_is_irrelevant(R, Ka, Ke, t, option, seed):
    run(paper.test_token_order_is_irrelevant_one_step, option, R=R, Ka=Ka, Ke=Ke, t=t, seed=seed)


@given(episodes=episodes_st, N=st.integers(1, 2), Ka=st.integers(0, 3), Ke=st.integers(1, 2),
       option=options, seed=seeds)
def test_token_order_is_irrelevant_over_episodes(episodes, N, Ka, Ke, option, seed):
    run(paper.test_token_order_is_irrelevant_whole_episode, option, episodes=episodes, N=N, Ka=Ka, Ke=Ke, seed=seed)


@given(R=st.integers(1, 3), Ka=st.integers(0, 3), Ke=st.integers(0, 3), Pa=st.integers(0, 2), Pe=st.integers(0, 2),
       t=st.integers(0, 5), option=options, seed=seeds)
def test_padded_tokens_change_nothing(R, Ka, Ke, Pa, Pe, t, option, seed):
    run(paper.test_padded_tokens_change_nothing_one_step, option, R=R, Ka=Ka, Ke=Ke, Pa=Pa, Pe=Pe, t=t, seed=seed)


@given(T=st.integers(1, 7), T_H=st.integers(1, 9), R=st.integers(1, 2),
       option=st.sampled_from(["c", "all"]), seed=seeds)
def test_history_schedule_with_the_gru_first(T, T_H, R, option, seed):
    """(c): the GRU runs on h_L_{t-1} before the spatial pass and its output is this step's h_H token."""
    run(paper.test_history_schedule, option, T=T, T_H=T_H, R=R, seed=seed)


@given(episodes=episodes_st, N=st.integers(1, 2), cut=st.integers(0, 3), algo=st.sampled_from(stairs.ALGOS),
       option=options, seed=seeds)
def test_causality(episodes, N, cut, algo, option, seed):
    run(paper.test_causality, option, episodes=episodes, N=N, cut=cut, algo=algo, seed=seed)


@given(nu=st.lists(st.integers(1, 3), min_size=1, max_size=3), R=st.integers(1, 3), Ka=st.integers(0, 3),
       Ke=st.integers(0, 3), temporal=st.booleans(), dual_ffn=st.booleans(), n_heads=st.sampled_from([1, 2, 4]),
       t=st.integers(1, 5), option=st.sampled_from(["a", "all"]), seed=seeds)
def test_one_step_gradient_and_out_proj_equal_the_eq3_loop(nu, R, Ka, Ke, temporal, dual_ffn, n_heads, t, option, seed):
    """(a): the slow loop of eq. (3) with the first recursion of layer 1 detached and out_proj before f_O."""
    run(paper.test_spatial_former_equals_eq3_loop, option, nu=nu, R=R, Ka=Ka, Ke=Ke, temporal=temporal,
        dual_ffn=dual_ffn, n_heads=n_heads, t=t, seed=seed)


@given(episodes=st.lists(st.tuples(st.integers(0, 5), st.booleans(), st.booleans()), min_size=1, max_size=3),
       N=st.integers(1, 2), Ka=st.integers(0, 2), Ke=st.integers(0, 2), p=st.sampled_from([0.0, 0.5]),
       algo=st.sampled_from(stairs.ALGOS), option=options, seed=seeds)
def test_unroll_equals_plain_unroll_and_step_loop(episodes, N, Ka, Ke, p, algo, option, seed):
    run(paper.test_unroll_equals_plain_unroll_and_step_loop, option, episodes=episodes, N=N, Ka=Ka, Ke=Ke, p=p,
        algo=algo, seed=seed)


@given(nu=st.lists(st.integers(1, 2), min_size=1, max_size=2), R=st.integers(1, 3), Ka=st.integers(0, 2),
       Ke=st.integers(0, 3), n_heads=st.sampled_from([1, 2]), tau=st.sampled_from([1.0, 0.1]),
       option=st.sampled_from(["d", "all"]), seed=seeds)
def test_attention_weights_with_pair_masks(nu, R, Ka, Ke, n_heads, tau, option, seed):
    """(d): a dropped token's own attention row is uniform; kept queries never see a dropped key."""
    run(paper.test_attention_weights_for_inspection, option, nu=nu, R=R, Ka=Ka, Ke=Ke, n_heads=n_heads, tau=tau,
        seed=seed)


@given(R=st.integers(1, 4), K=st.integers(1, 6), n_heads=st.sampled_from([1, 2]), p=st.floats(0.0, 0.9),
       want_attn=st.booleans(), option=st.sampled_from(["d", "all"]), seed=seeds)
def test_layer_gradients_equal_the_public_codes_masked_fill_attention(R, K, n_heads, p, want_attn, option, seed):
    """(d), forward and backward: the public code's masked_fill(-1e9) attention, where a dropped token's
    row is masked entirely (uniform, no gradient to q or k); the fused kernel's backward on fully
    masked rows is wrong, which PublicSpatialLayer avoids."""
    run(paper.test_layer_gradients_equal_masked_fill_attention, option, R=R, K=K, n_heads=n_heads, p=p,
        want_attn=want_attn, seed=seed)


@given(episodes=episodes_st, N=st.integers(1, 2), Ka=st.integers(0, 2), Ke=st.integers(1, 2),
       algo=st.sampled_from(["stairs", "wo_temporal", "wo_spatial"]), option=options, seed=seeds)
def test_no_dropout_at_evaluation(episodes, N, Ka, Ke, algo, option, seed):
    run(paper.test_no_dropout_at_evaluation, option, episodes=episodes, N=N, Ka=Ka, Ke=Ke, algo=algo, seed=seed)


@given(R=st.integers(1, 3), kept_oa=st.lists(st.booleans(), max_size=4), kept_en=st.lists(st.booleans(), max_size=4),
       t=st.integers(0, 4), option=options, seed=seeds)
def test_dropping_by_mask_equals_removing_the_token(R, kept_oa, kept_en, t, option, seed):
    run(paper.test_dropping_by_mask_equals_removing_the_token, option, R=R, kept_oa=kept_oa, kept_en=kept_en, t=t,
        seed=seed)


@given(M=st.integers(1, 3), N=st.integers(1, 15), Ke=st.integers(0, 5), seed=seeds)
def test_mt_qattn_is_monotone_permutation_invariant_and_ignores_padding(M, N, Ke, seed):
    """(f): the mixer properties of test_stairs_loss.py for mt_qattn."""
    for test in (paper_loss.test_mixer_is_monotone, paper_loss.test_mixer_is_permutation_invariant):
        run(test, "f", M=M, N=N, Ke=Ke, seed=seed)
    run(paper_loss.test_mixer_padding_changes_nothing, "f", M=M, N=min(N, 12), Ke=min(Ke, 4), Pn=2, Pe=1, seed=seed)


@given(episodes=st.lists(st.tuples(st.integers(1, 6), st.booleans(), st.booleans()), min_size=1, max_size=3),
       N=st.integers(1, 3), Ka=st.integers(0, 2), Ke=st.integers(0, 3), extra=st.integers(0, 1),
       algo=st.sampled_from(stairs.ALGOS), train=st.booleans(), entity_actions=st.booleans(), option=options,
       seed=seeds)
def test_loss_equals_per_step_oracle(episodes, N, Ka, Ke, extra, algo, train, entity_actions, option, seed):
    """(d), (e), double Q: stairs_public.objective equals test_stairs_loss.loss_oracle, which reads them from cfg."""
    run(paper_loss.test_loss_equals_per_step_oracle, option, episodes=episodes, N=N, Ka=Ka, Ke=Ke, extra=extra,
        algo=algo, train=train, entity_actions=entity_actions, seed=seed)


@given(episodes=episodes_st, N=st.integers(1, 2), Ke=st.integers(1, 2), algo=st.sampled_from(stairs.ALGOS),
       train=st.booleans(), option=options, seed=seeds)
def test_padded_steps_contribute_nothing(episodes, N, Ke, algo, train, option, seed):
    run(paper_loss.test_padded_steps_contribute_nothing, option, episodes=episodes, N=N, Ke=Ke, algo=algo, train=train,
        seed=seed)


@given(algo=st.sampled_from(stairs.ALGOS), option=options, seed=seeds)
def test_no_gradient_reaches_the_target_network(algo, option, seed):
    """Also the double-Q argmax pass builds no autograd graph."""
    run(paper_loss.test_no_gradient_reaches_the_target_network, option, algo=algo, seed=seed)


@pytest.mark.parametrize("algo", stairs.ALGOS)
def test_every_configuration_trains(algo):
    with variant("all"):
        paper_loss.test_every_configuration_trains(algo)


@pytest.mark.parametrize("algo", ["stairs", "updet-m"])
def test_bf16_autocast_loss_is_close_to_fp32(algo):
    """A fully masked attention row of (d) stays uniform, not NaN, under bf16 autocast too: every
    option but double Q. Double Q's argmax of the online Q-values is not a continuous function of
    them: bf16 can pick the other of two near-tied actions, and the TD target jumps (it does on this
    batch on an AVX512-BF16 CPU without AMX); its gradients stay finite (the next test)."""
    with variant("all", double_q=False):
        paper_loss.test_bf16_autocast_loss_is_close_to_fp32(algo)


@pytest.mark.parametrize("algo", ["stairs", "updet-m"])
def test_bf16_autocast_with_double_q_gives_finite_gradients(algo):
    """Every option, double Q included, under bf16 autocast: float32 losses and finite gradients."""
    with variant("all"):
        paper_loss.losses_at_each_precision(algo)


@pytest.mark.parametrize("option", ["double_q", "all"])
def test_overlapped_target_pass_gives_the_same_loss_and_gradients(option):
    """The double-Q pass runs on the second thread too."""
    with variant(option):
        paper_loss.test_overlapped_target_pass_gives_the_same_loss_and_gradients()


# ----------------------------------------------------------------------------------------------
# Properties of the variants only


@given(lead=st.tuples(st.integers(1, 20), st.integers(1, 3)), Ka=st.integers(0, 4), Ke=st.integers(0, 4),
       p=st.floats(0.0, 0.99), n_his=st.sampled_from([1, 2]), seed=seeds)
def test_pair_bias_masks_every_pair_with_a_dropped_token(lead, Ka, Ke, p, n_his, seed):
    """(d): pair (i, j) is masked exactly when token i or token j is dropped; history tokens are
    never dropped; "remove" is the paper's key-only bias."""
    keep = stairs.token_keep_mask(lead, Ka, Ke, p,
                                  generator=torch.Generator().manual_seed(seed)).reshape(-1, 1 + Ka + Ke)
    kept = torch.cat([keep, torch.ones(keep.shape[0], n_his, dtype=torch.bool)], 1)        # [R, L]
    bias = stairs_public.attention_bias(keep, n_his)                                        # [R, 1, L, L]
    assert torch.equal(bias[:, 0] < 0, ~(kept[:, :, None] & kept[:, None, :]))
    assert torch.equal(stairs_public.attention_bias(keep, n_his, "remove"), stairs.attention_bias(keep, n_his))


def test_dropped_entity_keeps_its_action_with_attn_mask():
    """(d) in the BC term: with "attn_mask" an entity dropped by token dropout keeps its action in the
    softmax, with "remove" it has none, so the BC terms of the two modes differ on the same draw."""
    losses = {}
    for mode in ("remove", "attn_mask"):
        with variant("d"):
            nets = networks("stairs", 0, p_drop=0.9, dropout_mode=mode)
        b = make_batch(nets[0].cfg, [(4, True, False), (3, False, True)], 3, 2, 3, seed=0)
        losses[mode] = stairs_public.objective(*nets, b, torch.Generator().manual_seed(0))[1]["reg"]
    assert not torch.allclose(losses["remove"], losses["attn_mask"])


def pad_time(b, k):
    """The same episodes with k more empty slots at the end (zeros, action 0, nothing available)."""
    def pad(x):
        return torch.cat([x, torch.zeros(x.shape[0], k, *x.shape[2:], dtype=x.dtype)], 1)
    return stairs.Batch(*(pad(x) for x in b))


@given(episodes=episodes_st, N=st.integers(1, 2), Ke=st.integers(1, 2), k=st.integers(1, 2), seed=seeds)
def test_public_bc_counts_the_padded_rows(episodes, N, Ke, k, seed):
    """(e) `bc_padded`: the rows of the bootstrap slot and of the padding enter the BC
    sum and pass gradient, so k more empty slots at the end of the batch raise the BC term (the
    divisor, real steps + non-terminal bootstrap slots, stays) and change the gradients, while TD
    is unchanged. With the paper's masked mean (bc_padded=False) they change nothing."""
    for bc_padded in (False, True):
        with variant("all"):
            nets = networks("stairs", seed, bc_padded=bc_padded)
        b = make_batch(nets[0].cfg, episodes, N, 2, Ke, seed)

        def loss_and_grads(batch):
            for net in nets:
                net.zero_grad(set_to_none=True)
            loss, info = stairs_public.objective(*nets, batch, train=False)
            loss.backward()
            return info, [p.grad.clone() for p in nets[0].parameters() if p.grad is not None]
        (info, g), (info_k, g_k) = loss_and_grads(b), loss_and_grads(pad_time(b, k))
        close(info_k["td"], info["td"])
        if bc_padded:
            assert info_k["reg"] > info["reg"]
            assert not all(torch.allclose(x, y) for x, y in zip(g, g_k))
        else:
            close(info_k["reg"], info["reg"])
            for x, y in zip(g, g_k):
                close(y, x)


def mt_qattn_oracle(mixer, q, ally, en):
    """MTQattnMixer's docstring formula, one sample and one entity at a time."""
    out = []
    for m in range(q.shape[0]):
        x = [mixer.W_sa(a) for a in ally[m]] + [mixer.W_se(e) for e in en[m]]
        pooled = []
        for xk in x:                                                        # entity k attends over all j
            scores = torch.stack([mixer.W_q(xk) @ mixer.W_k(xj) for xj in x]) / math.sqrt(mixer.W_q.out_features)
            pooled.append(sum(w * xj for w, xj in zip(scores.softmax(0), x)))
        e_s = torch.stack(pooled).mean(0)
        w1 = [mixer.hyper_w1(torch.cat([e_s, x[i]])).abs() for i in range(len(ally[m]))]  # agent i's weights
        hidden = mixer.hyper_b1(e_s) + sum(q[m, i] * w for i, w in enumerate(w1))
        out.append(mixer.hyper_w2(e_s).abs() @ torch.nn.functional.elu(hidden) + mixer.V(e_s)[0])
    return torch.stack(out)


@given(M=st.integers(1, 2), N=st.integers(1, 5), Ke=st.integers(0, 3), seed=seeds)
def test_mt_qattn_equals_its_formula(M, N, Ke, seed):
    """(f), oracle: the batched mt_qattn equals its formula written as loops, in value
    and in the gradient w.r.t. the Q_i; its parameter count is fixed by the config alone."""
    with variant("f"):
        mixer, gen = paper_loss.random_mixer(seed), torch.Generator().manual_seed(seed)
    assert isinstance(mixer, stairs_public.MTQattnMixer)
    q, ally, en = randn(gen, M, N).requires_grad_(True), randn(gen, M, N, 3), randn(gen, M, Ke, 2)
    y, y_oracle = mixer(q, ally, en), mt_qattn_oracle(mixer, q, ally, en)
    close(y, y_oracle)
    close(torch.autograd.grad(y.sum(), q)[0], torch.autograd.grad(y_oracle.sum(), q)[0])


def test_mt_qattn_layout_matches_the_public_code_count():
    """(f): with the public code's 3m sizes (ally entity: 4 state features + 6 last
    non-attack actions + an "attacked" bit; enemy: 3) and its settings (entity embed 64, attention 8,
    mixing embed 32, two-layer hypernetworks of 64), mt_qattn has the 22,833 parameters measured
    from the public code on the real 3m file; Qatten is the paper's default and --cfg switches."""
    sizes = dict(d_own=16, d_oa=5, d_en=6, n_base_actions=6, d_state_ally=11, d_state_en=3)
    public = stairs_public.build_config("stairs", True, **sizes)
    assert public.mixer == "mt_qattn" and isinstance(stairs_public.build_mixer(public), stairs_public.MTQattnMixer)
    assert stairs.count_parameters(stairs_public.build_mixer(public)) == 22_833
    assert isinstance(stairs_public.build_mixer(stairs.make_config("stairs", **sizes)), stairs.QattenMixer)
    assert isinstance(stairs_public.build_mixer(stairs_public.build_config("stairs", True, **sizes, mixer="qatten")),
                      stairs.QattenMixer)




# ----------------------------------------------------------------------------------------------
# Configurations and parameters


def test_public_code_configuration():
    """public_code=True switches on (a)-(f) and double Q; a key given explicitly wins; each option of
    PUBLIC_CODE alone is the paper's configuration with only its keys changed."""
    p = stairs_public.build_config(public_code=True, **SIZES)
    assert p.T_H == 5 and p.one_step_grad and p.out_proj and p.gru_before_spatial and p.double_q
    assert p.dropout_mode == "attn_mask" and not p.bc_masked and p.bc_padded and p.mixer == "mt_qattn"
    assert stairs_public.build_config(public_code=True, **SIZES, mixer="qatten").mixer == "qatten"
    plain = stairs_public.build_config(**SIZES)
    assert {k: getattr(plain, k) for k in stairs.make_config(**SIZES).__dict__} == stairs.make_config(**SIZES).__dict__
    assert not any(plain.changes(part) for part in stairs_public.PARTS)
    for keys in stairs_public.PUBLIC_CODE.values():
        assert stairs_public.build_config(**SIZES, **keys) == stairs_public.PublicConfig(**{**plain.__dict__, **keys})


@pytest.mark.parametrize("option", OPTIONS)
def test_same_parameters_in_the_same_order_as_the_paper(option):
    """The public agent draws the paper agent's weights in the same order (same seed, same initial
    values under the same names), plus out_proj for (a); the paper's entry points are chosen when no
    option of their part is set."""
    cfg = paper.make_config()
    with variant(option):
        pcfg = paper.make_config()
    torch.manual_seed(0)
    ref = stairs.StairsAgent(cfg).state_dict()
    torch.manual_seed(0)
    agent = stairs_public.build_agent(pcfg)
    got = agent.state_dict()
    extra = {"out_proj.weight", "out_proj.bias"} if pcfg.out_proj else set()
    assert set(got) == set(ref) | extra
    if not pcfg.out_proj:                                   # out_proj is drawn before the Q head
        assert all(torch.equal(got[k], ref[k]) for k in ref)
    assert type(agent) is (stairs.StairsAgent if option in ("b", "e", "f", "double_q") else stairs_public.PublicAgent)
    D = pcfg.embed_dim
    assert (stairs.count_parameters(agent) - stairs.count_parameters(stairs.StairsAgent(cfg))
            == (D * D + D if pcfg.out_proj else 0))


def test_public_agent_without_options_is_the_paper_agent():
    """PublicAgent on the paper's configuration computes the paper agent's Q and histories bit for bit."""
    cfg = stairs_public.build_config(**SIZES, **SMALL)
    torch.manual_seed(0)
    a = stairs.StairsAgent(cfg)
    torch.manual_seed(0)
    b = stairs_public.PublicAgent(cfg)
    batch = make_batch(cfg, [(4, True, False), (2, False, True)], 2, 1, 2, seed=0)
    keep = stairs.token_keep_mask(batch.actions.shape, 1, 2, 0.5, generator=torch.Generator().manual_seed(0))
    args = (batch.own.float(), batch.oa.float(), batch.en.float(), batch.filled.sum(1), keep)
    assert torch.equal(stairs.unroll(a, *args), stairs.unroll(b, *args))


def _bad():
    tiny = dict(d_own=1, d_oa=1, d_en=1, n_base_actions=1)
    cfg = lambda **kw: stairs_public.build_config(**SIZES, **SMALL, **kw)
    nets = networks("stairs", 0)
    b = make_batch(nets[0].cfg, [(3, True, False)], 2, 1, 2, seed=0)
    return {
        "mt_qattn sizes": (lambda: stairs_public.build_mixer(stairs_public.build_config(**tiny, mixer="mt_qattn")),
                           r"MTQattnMixer needs d_state_ally >= 1"),
        "unknown algo": (lambda: stairs_public.build_config("qmix", True, **SIZES),
                         r"unknown algo 'qmix'; valid: stairs"),
        "bc_padded masked": (lambda: cfg(bc_padded=True), r"bc_padded=True .* needs bc_masked=False"),
        "dropout_mode": (lambda: cfg(dropout_mode="drop"), r"dropout_mode must be 'remove' or 'attn_mask'"),
        "mixer name": (lambda: cfg(mixer="qmix"), r"mixer must be one of qatten, mt_qattn, got 'qmix'"),
        # the paper's modules refuse the public code's options instead of ignoring them
        "agent with (a)": (lambda: stairs.StairsAgent(cfg(one_step_grad=True)),
                           r"StairsAgent is the paper's agent; one_step_grad=True changes it: build it with "
                           r"models.stairs_public's"),
        "agent with (d)": (lambda: stairs.StairsAgent(cfg(dropout_mode="attn_mask")), r"dropout_mode='attn_mask'"),
        "mixer (f)": (lambda: stairs.make_mixer(cfg(mixer="mt_qattn")),
                      r"make_mixer is the paper's mixer; mixer='mt_qattn'"),
        "loss with double Q": (lambda: stairs.stairs_loss(stairs_public.build_agent(cfg(double_q=True)).double(),
                                                          *nets[1:], b),
                               r"stairs_loss is the paper's loss; double_q=True"),
    }


@pytest.mark.parametrize("case", list(_bad()))
def test_bad_input_raises_named_value_error(case):
    fn, match = _bad()[case]
    with pytest.raises(ValueError, match=match):
        fn()
