"""Executable specification of stairs.py's objective against the paper (paper/stairs-former.tex).

§4.4: the Qatten mixer (monotone, permutation invariant, padding changes nothing) and the loss (TD
target, BC or UPDeT-m's conservative regulariser) against `loss_oracle`, written per episode and
step; the Batch validation of check_batch; one loss evaluation and backward of every configuration,
also under bf16 autocast and with the overlapped target pass. Oracles run in float64. The
configuration under test (`make_config`, `build_agent`, `build_mixer`, `stairs_loss`) and the
helpers are test_stairs.py's; test_stairs_public.py swaps the configuration in both files.
"""
import functools
import math

import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st
from test_stairs import (
    SMALL,
    build_agent,
    build_mixer,
    close,
    episodes_st,
    make_agent,
    make_batch,
    make_config,
    make_mixer,
    networks,
    option,
    randn,
    recording_unroll,
    seeds,
    stairs_loss,
    step_loop,
)

import stairs

torch.set_num_threads(1)


# ----------------------------------------------------------------------------------------------
# Qatten mixer (§4.4)


def random_mixer(seed):
    """A mixer with large random weights (not just the initialisation)."""
    mixer, gen = make_mixer(make_config(**SMALL)), torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for prm in mixer.parameters():
            prm.copy_(randn(gen, *prm.shape))
    return mixer


@given(M=st.integers(1, 3), N=st.integers(1, 15), Ke=st.integers(0, 5), seed=seeds)
def test_mixer_is_monotone(M, N, Ke, seed):
    """§4.4 monotonic mixing, for one set of weights and any N = 1..15, Ke = 0..5: dQ_tot/dQ_i >= 0 for
    every agent (autograd, random weights and inputs). Qatten: Q_tot = c(s) + sum_h w_h(s) sum_i
    lambda_ih(s) Q_i with w_h >= 0 is affine in the Q_i; the per-agent greedy actions maximise Q_tot
    (also for the public code's mt_qattn, which is not affine)."""
    mixer, gen = random_mixer(seed), torch.Generator().manual_seed(seed)
    q, ally, en = 10 * randn(gen, M, N), randn(gen, M, N, 3), randn(gen, M, Ke, 2)
    q.requires_grad_(True)
    (g,) = torch.autograd.grad(mixer(q, ally, en).sum(), q)
    assert (g >= 0).all()
    q2 = randn(gen, M, N)
    mixed = mixer(0.3 * q + 0.7 * q2, ally, en)
    if isinstance(mixer, stairs.QattenMixer):
        close(mixed, 0.3 * mixer(q, ally, en) + 0.7 * mixer(q2, ally, en))
    table = randn(gen, M, N, 4)                                             # Q_i(a) for 4 actions
    best = mixer(table.max(-1).values, ally, en)
    for _ in range(5):                                                      # any other joint action
        a = torch.randint(0, 4, (M, N, 1), generator=gen)
        assert (mixer(table.gather(-1, a)[..., 0], ally, en) <= best + 1e-9).all()


@given(M=st.integers(1, 3), N=st.integers(1, 15), Ke=st.integers(0, 5), seed=seeds)
def test_mixer_is_permutation_invariant(M, N, Ke, seed):
    """Mixing over state entities: permuting the agents (jointly in Q_i and ally features) or the
    enemies / landmarks leaves Q_tot unchanged."""
    mixer, gen = random_mixer(seed), torch.Generator().manual_seed(seed)
    q, ally, en = randn(gen, M, N), randn(gen, M, N, 3), randn(gen, M, Ke, 2)
    pa, pe = torch.randperm(N, generator=gen), torch.randperm(Ke, generator=gen)
    close(mixer(q[:, pa], ally[:, pa], en[:, pe]), mixer(q, ally, en))


@given(M=st.integers(1, 3), N=st.integers(1, 12), Ke=st.integers(0, 4), Pn=st.integers(0, 3), Pe=st.integers(0, 3),
       seed=seeds)
def test_mixer_padding_changes_nothing(M, N, Ke, Pn, Pe, seed):
    """agent_mask / en_mask: padded agents and entities (any junk values) change neither Q_tot nor
    the gradient w.r.t. the real Q_i, and receive zero gradient themselves."""
    mixer, gen = random_mixer(seed), torch.Generator().manual_seed(seed)
    q, ally, en = randn(gen, M, N), randn(gen, M, N, 3), randn(gen, M, Ke, 2)
    qp = torch.cat([q, 50 * randn(gen, M, Pn)], 1).requires_grad_(True)
    allyp, enp = torch.cat([ally, 50 * randn(gen, M, Pn, 3)], 1), torch.cat([en, 50 * randn(gen, M, Pe, 2)], 1)
    am = torch.arange(N + Pn)[None].expand(M, -1) < N
    em = torch.arange(Ke + Pe)[None].expand(M, -1) < Ke
    q.requires_grad_(True)
    real, padded = mixer(q, ally, en), mixer(qp, allyp, enp, agent_mask=am, en_mask=em)
    close(padded, real)
    (g,), (gp,) = torch.autograd.grad(real.sum(), q), torch.autograd.grad(padded.sum(), qp)
    close(gp[:, :N], g)
    assert not gp[:, N:].any()


# ----------------------------------------------------------------------------------------------
# Loss (§4.4)


def loss_oracle(agent, mixer, target, target_mixer, b, keep):
    """§4.4 written per episode and step from agent.forward and single mixer calls.

    TD: y_t = r_t + gamma (1 - term_t) Q_tot_target(s_{t+1}, max over available a' of target Q at t+1)
    (double_q: a' = argmax of the no-dropout online Q); a step has a TD term iff it is real and it
    terminates or the slot t+1 has available actions. Regulariser: BC cross-entropy of softmax(Q_i)
    (over available actions if bc_masked, and without removed entities) averaged over (real step,
    agent); or conservative Q_tot(greedy) - Q_tot(data) averaged over real steps. Public code (e)
    `bc_padded`: the online pass runs over every slot (zeros after the bootstrap slot), every row
    [t < T1, agent] enters the BC sum with action 0 where t is not real, and the sum is divided by
    N x (real steps + 1 for each episode whose bootstrap slot exists and that did not terminate).
    """
    cfg, B, T1, N = agent.cfg, *b.actions.shape
    n_base, Ka = cfg.n_base_actions, b.oa.shape[-2]
    padded = cfg.regulariser == "bc" and option(cfg, "bc_padded")
    td, reg, bc_divisor = [], [], 0

    def mixed(mx, q_i, t, bb):                                 # one mixer call: Q_tot of episode bb, step t
        return mx(q_i[None], b.state_ally[bb, t][None], b.state_en[bb, t][None])[0]

    def bc_rows(q_t, a, av, bb, t):                            # cross-entropy of each agent at one step
        allowed = av.clone() if option(cfg, "bc_masked") else torch.ones_like(av)
        if keep is not None and option(cfg, "dropout_mode") == "remove" and cfg.entity_actions:
            allowed[:, n_base:] &= keep[bb, t, :, 1 + Ka:]
        return list(-q_t.masked_fill(~allowed, -math.inf).log_softmax(1).gather(1, a[:, None])[:, 0])
    for bb in range(B):
        n = int(b.filled[bb].sum())
        x = b.own[bb], b.oa[bb], b.en[bb]
        k = None if keep is None else keep[bb]
        if padded:
            zero_after = lambda v: torch.cat([v[:n + 1], torch.zeros_like(v[n + 1:])])
            q = step_loop(agent, *(zero_after(v) for v in x), T1, k)
        else:
            q = step_loop(agent, *x, n, k)
        q_tgt = step_loop(target, *x, min(n + 1, T1))
        q_on = step_loop(agent, *x, min(n + 1, T1)) if option(cfg, "double_q") else None       # no dropout
        for t in range(n):
            a, av = b.actions[bb, t], b.avail[bb, t]
            q_tot = mixed(mixer, q[t].gather(1, a[:, None])[:, 0], t, bb)
            avn = b.avail[bb, t + 1]
            if b.terminated[bb, t]:
                td.append((q_tot - b.reward[bb, t]) ** 2)
            elif avn.any():
                with torch.no_grad():
                    greedy_src = q_on[t + 1] if option(cfg, "double_q") else q_tgt[t + 1]
                    a_next = greedy_src.masked_fill(~avn, -math.inf).argmax(1)
                    q_next = q_tgt[t + 1].gather(1, a_next[:, None])[:, 0]
                    y = b.reward[bb, t] + cfg.gamma * mixed(target_mixer, q_next, t + 1, bb)
                td.append((q_tot - y) ** 2)
            if cfg.regulariser == "bc" and not padded:
                reg += bc_rows(q[t], a, av, bb, t)
            elif cfg.regulariser != "bc":
                greedy = q[t].masked_fill(~av, -math.inf).argmax(1)
                reg.append(mixed(mixer, q[t].gather(1, greedy[:, None])[:, 0], t, bb) - q_tot)
        if padded:
            for t in range(T1):
                a = b.actions[bb, t] if t < n else torch.zeros(N, dtype=torch.long)
                reg += bc_rows(q[t], a, b.avail[bb, t], bb, t)
            bc_divisor += n + int(n < T1 and not (n > 0 and b.terminated[bb, n - 1]))
    mean = lambda xs: torch.stack(xs).mean() if xs else torch.zeros((), dtype=torch.float64)
    reg_value = torch.stack(reg).sum() / max(N * bc_divisor, 1) if padded else mean(reg)
    return mean(td) + cfg.lam * reg_value


@given(episodes=st.lists(st.tuples(st.integers(1, 6), st.booleans(), st.booleans()), min_size=1, max_size=4),
       N=st.integers(1, 3), Ka=st.integers(0, 2), Ke=st.integers(0, 3), extra=st.integers(0, 1),
       algo=st.sampled_from(stairs.ALGOS), train=st.booleans(), entity_actions=st.booleans(), seed=seeds)
def test_loss_equals_per_step_oracle(episodes, N, Ka, Ke, extra, algo, train, entity_actions, seed):
    """§4.4: the batched stairs_loss equals loss_oracle, for every configuration (TD with max or double-Q
    argmax, BC masked or not, conservative UPDeT-m term), with token dropout reproduced from the same
    generator seed when train=True."""
    agent, mixer, target, target_mixer = nets = networks(algo, seed, entity_actions=entity_actions)
    cfg = agent.cfg
    b = make_batch(cfg, episodes, N, Ka, Ke, seed, extra)
    loss, info = stairs_loss(*nets, b, torch.Generator().manual_seed(seed), train=train)
    keep = None
    if train and cfg.p_drop > 0:
        tied = (b.actions - cfg.n_base_actions).clamp(min=-1) if cfg.entity_actions else torch.full_like(b.actions, -1)
        keep = stairs.token_keep_mask(b.actions.shape, Ka, Ke, cfg.p_drop, tied, torch.Generator().manual_seed(seed))
    close(loss, loss_oracle(*nets, b, keep))
    close(info["loss"], loss.detach())


@given(episodes=episodes_st, N=st.integers(1, 2), Ke=st.integers(1, 2), algo=st.sampled_from(stairs.ALGOS),
       train=st.booleans(), seed=seeds)
def test_padded_steps_contribute_nothing(episodes, N, Ke, algo, train, seed):
    """§4.4 masks: junk beyond the bootstrap slot (observations, states, actions - even out of range -,
    rewards, terminal flags, avail) and junk actions / rewards / terminal flags in the bootstrap slot
    itself change neither the loss nor any gradient."""
    nets = networks(algo, seed)
    b = make_batch(nets[0].cfg, episodes, N, 2, Ke, seed, extra_pad=1)
    gen = torch.Generator().manual_seed(seed + 7)
    T1 = b.own.shape[1]
    lens = b.filled.sum(1)
    t = torch.arange(T1)[None]
    after, slot = t > lens[:, None], t == lens[:, None]                       # [B, T1]
    def junk(x, where):
        w = where.reshape(*where.shape, *[1] * (x.dim() - 2))
        if x.dtype == torch.bool:
            return torch.where(w, torch.rand(x.shape, generator=gen) < 0.5, x)
        if x.dtype == torch.long:
            return torch.where(w, torch.randint(-3, 50, x.shape, generator=gen), x)
        return torch.where(w, 100 * randn(gen, *x.shape), x)
    j = b._replace(own=junk(b.own, after), oa=junk(b.oa, after), en=junk(b.en, after),
                   state_ally=junk(b.state_ally, after), state_en=junk(b.state_en, after), avail=junk(b.avail, after),
                   actions=junk(b.actions, after | slot), reward=junk(b.reward, after | slot),
                   terminated=junk(b.terminated, after | slot))

    def loss_and_grads(batch):
        for net in nets:
            net.zero_grad(set_to_none=True)
        loss, _ = stairs_loss(*nets, batch, torch.Generator().manual_seed(seed), train=train)
        loss.backward()
        return loss.detach(), [p.grad for p in [*nets[0].parameters(), *nets[1].parameters()]]
    (l0, g0), (l1, g1) = loss_and_grads(b), loss_and_grads(j)
    close(l1, l0)
    for a, c in zip(g0, g1):
        assert (a is None) == (c is None)
        if a is not None:
            close(c, a)


@given(algo=st.sampled_from(stairs.ALGOS), seed=seeds)
def test_no_gradient_reaches_the_target_network(algo, seed):
    """§4.4: y_t is a constant. After backward the target agent and target mixer have no .grad,
    and the target (and double-Q argmax) unrolls build no autograd graph; the online networks do get
    gradients."""
    agent, mixer, target, target_mixer = nets = networks(algo, seed)
    b = make_batch(agent.cfg, [(4, False, True), (2, True, False)], 2, 1, 2, seed)
    with recording_unroll() as calls:
        loss, _ = stairs_loss(*nets, b, torch.Generator().manual_seed(0))
    loss.backward()
    assert all(p.grad is None for p in [*target.parameters(), *target_mixer.parameters()])
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in agent.parameters())
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in mixer.parameters())
    graph = [(ag, q.requires_grad) for ag, _, q in calls]
    assert graph == [(agent, True), (target, False)] + ([(agent, False)] if option(agent.cfg, "double_q") else [])


def test_conservative_regulariser_formula():
    """UPDeT-m: regulariser = mean over real steps of Q_tot(s, argmax over available a of
    Q_i) - Q_tot(s, a_data), weight lambda = 5; >= 0 because the mixer is monotone."""
    agent, mixer, target, target_mixer = nets = networks("updet-m", 3)
    b = make_batch(agent.cfg, [(4, True, False), (2, False, True), (3, False, False)], 3, 2, 2, seed=3)
    loss, info = stairs_loss(*nets, b, train=False)
    q = stairs.unroll(agent, b.own, b.oa, b.en, b.filled.sum(1))[:, :-1]
    avail, real = b.avail[:, :-1], b.filled[:, :-1]
    greedy = q.masked_fill(~avail, -math.inf).argmax(-1, keepdim=True)
    data = b.actions[:, :-1, :, None]
    gap = stairs.mix(mixer, q.gather(-1, greedy)[..., 0], b.state_ally[:, :-1], b.state_en[:, :-1]) \
        - stairs.mix(mixer, q.gather(-1, data)[..., 0], b.state_ally[:, :-1], b.state_en[:, :-1])
    close(info["reg"], gap[real].mean().detach())
    assert info["reg"] >= 0 and agent.cfg.lam == 5.0
    close(loss.detach(), info["td"] + 5.0 * info["reg"])


# ----------------------------------------------------------------------------------------------
# Bad batches: check_batch's ValueError naming the field, its shape and the expected one


@functools.cache
def _bad_batches():
    """case -> (field, bad value) for one episode B = 1, T1 = 4, filled [1, 1, 1, 0], N = 2, Ka = 1,
    Ke = 2, A = 4 + 2; each must raise a ValueError naming the field, its shape and the expected one."""
    b = make_batch(make_agent().cfg, [(3, False, True)], 2, 1, 2, seed=0)
    more = lambda x, d=-1: torch.cat([x, x.narrow(d, 0, 1)], d)              # one more row along dim d
    return {
        # the ODIS / PyMARL layout [B, T1, 1]: broadcast to [B, T, T] and a wrong loss before check_batch
        "reward [B, T1, 1]": ("reward", b.reward[..., None]),
        "terminated [B, T1, 1]": ("terminated", b.terminated[..., None]),
        "filled [B, T1, 1]": ("filled", b.filled[..., None]),
        "actions [B, T1, N, 1]": ("actions", b.actions[..., None]),
        "state_ally + 1 feature": ("state_ally", more(b.state_ally)),
        "state_en + 1 feature": ("state_en", more(b.state_en)),
        "state_en other Ke": ("state_en", more(b.state_en, 2)),
        "state_ally other N": ("state_ally", more(b.state_ally, 2)),
        "own + 1 feature": ("own", more(b.own)),
        "own rank": ("own", b.own[0]),
        "oa other N": ("oa", more(b.oa, 2)),
        "oa + 1 feature": ("oa", more(b.oa)),
        "en other T1": ("en", more(b.en, 1)),
        "avail - 1 action": ("avail", b.avail[..., :-1]),
        "avail other B": ("avail", more(b.avail, 0)),
        "reward other T1": ("reward", b.reward[:, :-1]),
        "actions float": ("actions", b.actions.double()),
        "actions int32": ("actions", b.actions.int()),
        "avail uint8": ("avail", b.avail.to(torch.uint8)),
        "terminated float": ("terminated", b.terminated.double()),
        "filled long": ("filled", b.filled.long()),
        "reward long": ("reward", b.reward.long()),
        "state_en bool": ("state_en", b.state_en > 0),
        "reward not a tensor": ("reward", b.reward.numpy()),
    }


@pytest.mark.parametrize("case", list(_bad_batches()))
def test_bad_batch_field_raises_naming_the_field(case):
    """check_batch (run first by stairs_loss) validates every field of Batch: rank, the shared B, T1, N,
    the entity counts, feature sizes against the config and dtypes. The message names the field,
    its shape and the expected shape; the unmodified batch passes."""
    field, value = _bad_batches()[case]
    nets = networks("stairs", 0)
    b = make_batch(nets[0].cfg, [(3, False, True)], 2, 1, 2, seed=0)
    stairs_loss(*nets, b)                                             # the valid batch passes
    with pytest.raises(ValueError, match=rf"^Batch\.{field} must ") as e:
        stairs_loss(*nets, b._replace(**{field: value}))
    msg = str(e.value)
    if " shape " in msg:                                      # the expected shape, then the one given
        assert msg.index("[B") < msg.index(f"got {tuple(value.shape)}")
    else:                                                     # the expected dtype, then the one given
        assert msg.endswith(f"got {value.dtype}" if isinstance(value, torch.Tensor) else "got ndarray")


def test_odis_shaped_reward_raises_instead_of_a_wrong_loss():
    """The ODIS / PyMARL layout reward [B, T1, 1] (B = 1, T1 = 4) would broadcast inside the loss to
    [B, T, T] and give another number without error: it is a ValueError with both shapes."""
    nets = networks("stairs", 0)
    b = make_batch(nets[0].cfg, [(3, False, True)], 2, 1, 2, seed=0)
    assert b.filled.tolist() == [[True, True, True, False]]
    with pytest.raises(ValueError, match=r"Batch\.reward must have shape \[B=1, T1=4\], got \(1, 4, 1\)"):
        stairs_loss(*nets, b._replace(reward=b.reward[..., None]))
    with pytest.raises(ValueError, match=r"Batch\.avail must have shape \[B=1, T1=4, N=2, A=6\] "
                                         r"\(A = n_base_actions \+ Ke = 4 \+ 2\), got \(1, 4, 2, 5\)"):
        stairs.check_batch(b._replace(avail=b.avail[..., :-1]), nets[0].cfg)


# ----------------------------------------------------------------------------------------------
# Every configuration trains (the ablations, UPDeT-m), also in bf16 and with the overlapped target pass


@pytest.mark.parametrize("algo", stairs.ALGOS)
def test_every_configuration_trains(algo):
    """Every named configuration builds an agent and its mixer and runs one loss evaluation +
    backward (paper-size embed dim 64)."""
    torch.manual_seed(0)
    cfg = make_config(algo)
    nets = [build_agent(cfg), build_mixer(cfg), build_agent(cfg), build_mixer(cfg)]
    b = make_batch(cfg, [(3, True, False), (2, False, True)], 3, 2, 3, seed=0)
    b = b._replace(**{k: v.float() for k, v in b._asdict().items() if v.dtype == torch.float64})
    loss, info = stairs_loss(*nets, b, torch.Generator().manual_seed(0))
    loss.backward()
    assert torch.isfinite(loss) and all(torch.isfinite(v) for v in info.values())
    assert cfg.n_his == (1 if algo in ("wo_temporal", "wo_st", "wo_std", "updet-m") else 2)


@pytest.mark.parametrize("algo", ["stairs", "updet-m"])
def test_bf16_autocast_loss_is_close_to_fp32(algo):
    """`precision="bf16"` (the trainer's `--precision bf16`; autocast, AMX on CPU): on a fixed batch and dropout draw
    the loss and its terms stay within 1% of fp32 and every gradient is finite (a fully masked
    attention row stays uniform, not NaN: see `stairs.MASKED`)."""
    infos = losses_at_each_precision(algo)
    for key in ("loss", "td", "reg"):
        close(infos[1][key], infos[0][key], rtol=0.01, atol=1e-3)


def losses_at_each_precision(algo) -> list[dict]:
    """stairs_loss's diagnostics at each of stairs.PRECISIONS on one fixed batch and dropout draw, each
    loss float32 and every gradient finite (asserted)."""
    torch.manual_seed(0)
    cfg = make_config(algo, p_drop=0.5)
    nets = [build_agent(cfg), build_mixer(cfg), build_agent(cfg), build_mixer(cfg)]
    b = make_batch(cfg, [(6, True, False), (4, False, True), (5, True, False)], 3, 2, 3, seed=1)
    b = b._replace(**{k: v.float() for k, v in b._asdict().items() if v.dtype == torch.float64})
    infos = []
    for precision in stairs.PRECISIONS:
        loss, info = stairs_loss(*nets, b, torch.Generator().manual_seed(0), precision=precision)
        assert loss.dtype == torch.float32
        grads = torch.autograd.grad(loss, list(nets[0].parameters()) + list(nets[1].parameters()))
        assert all(torch.isfinite(g).all() for g in grads)
        infos.append(info)
    return infos


def test_overlapped_target_pass_gives_the_same_loss_and_gradients():
    """stairs_loss(overlap=True) runs the target (and double-Q) passes on a second thread while the
    online pass runs: same loss, diagnostics and gradients, bit for bit, and no gradient in them."""
    agent, mixer, target, target_mixer = networks("stairs", 0)
    b = make_batch(agent.cfg, [(5, True, False), (3, False, True), (4, True, False)], 3, 2, 3, seed=2)
    out = []
    for overlap in (False, True):
        loss, info = stairs_loss(agent, mixer, target, target_mixer, b, torch.Generator().manual_seed(0),
                                 overlap=overlap)
        out.append((loss, info, torch.autograd.grad(loss, [*agent.parameters(), *mixer.parameters()])))
    (l0, i0, g0), (l1, i1, g1) = out
    assert torch.equal(l0, l1) and all(torch.equal(i0[k], i1[k]) for k in i0)
    assert all(torch.equal(x, y) for x, y in zip(g0, g1))
    assert not any(p.grad is not None for p in target.parameters())
