"""The authors' public code's variants of STAIRS-Former (discrete model), beside the paper's in `stairs.py`.

The released code of the paper differs from the paper's text in a few places. Each difference is a
named config option (a field of `PublicConfig`, grouped in `PUBLIC_CODE` by letter, so that each can
be switched on alone); `build_config(algo, public_code=True)` switches on all of them. The entry points
here accept every configuration and fall back to the paper's code when no option of the public code is
set: `build_agent`, `build_mixer`, `objective` (the trainer builds and trains through them).

    (a) `one_step_grad`: the first recursion of layer 1 runs under no_grad (a one-step gradient in
        the manner of hierarchical reasoning models: no gradient flows through z^1_1 into eq. (3)'s
        first application), and `out_proj`: a Linear(D, D) between the Spatial-Former's output and
        the Q head f_O.                                                                [eq. 3, f_O]
    (b) `T_H = 5` (the shipped high-level period) instead of 3.                       [eq. 4]
    (c) `gru_before_spatial`: the GRU runs before the spatial pass, on h_L_{t-1}, and its output
        is the h_H token of the same step; it also fires at t = 0 (on zeros). The paper updates
        h_H after the spatial pass from h_L_t.                                         [eq. 4]
    (d) `dropout_mode="attn_mask"`: a dropped token is masked as key *and* query (pair (i, j)
        masked unless keep_i * keep_j), so a dropped token's own row attends uniformly over all
        tokens, and its entity action stays in the action set of the BC term. The paper's
        "remove" drops the token as if it were absent: no key, no action.             [§4.3]
    (e) `bc_masked=False`: the BC cross-entropy is not masked to the available actions; and
        `bc_padded=True`: nor to real steps. The public code sums the cross-entropy over every row
        [B, T1, N] of the padded batch - the real steps, the bootstrap slot and the zero padding
        after it, the last two with their stored action 0 - and divides the sum by N times the
        steps of its TD mask (the real steps plus the bootstrap slot of an episode that did not
        terminate). The extra rows pass gradient: they pull Q_i(., 0) up on the bootstrap
        observation and on all-zero inputs (with the episode's histories carried on), which
        changes the network, not only the scale of the term; in batches of short episodes they
        are a large share of the rows. With `bc_padded` the online unroll runs over every slot
        and is fed zeros after the bootstrap slot, as the ODIS files store there (so only the
        number of padded slots matters, not what a Batch holds in them). The paper: the mean
        over real (step, agent) rows.                                                  [§4.4]
    (f) `mixer="mt_qattn"`: ODIS's mixer (`MTQattnMixer`, a QMIX hypernetwork conditioned on
        attention over state-entity embeddings) instead of the paper's Qatten.        [§4.4]
    (g) 30,000 updates in total across the training tasks (10,000 per task): a trainer option.
    `double_q`: the TD target's argmax comes from a no-dropout online pass (double Q); the paper's
        eq. (6) writes a plain max over the target network.                            [§4.4]
The continuous model (`stairs_td3bc`) has none of these options.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn as nn
import torch.nn.functional as F

import stairs
from stairs import masked_max

PUBLIC_CODE = {
    "a": dict(one_step_grad=True, out_proj=True),
    "b": dict(T_H=5),
    "c": dict(gru_before_spatial=True),
    "d": dict(dropout_mode="attn_mask"),
    "e": dict(bc_masked=False, bc_padded=True),
    "f": dict(mixer="mt_qattn"),
    "double_q": dict(double_q=True),
}
# the paper's values of PublicConfig's options, by the part of the model each changes (`changes`)
PAPER_VALUES = dict(one_step_grad=False, out_proj=False, gru_before_spatial=False, dropout_mode="remove",
                    mixer="qatten", bc_masked=True, bc_padded=False, double_q=False)
PARTS = {"agent": ("one_step_grad", "out_proj", "gru_before_spatial", "dropout_mode"), "mixer": ("mixer",),
         "loss": ("dropout_mode", "bc_masked", "bc_padded", "double_q")}
MIXERS = ("qatten", "mt_qattn")


@dataclass(frozen=True)
class PublicConfig(stairs.StairsConfig):
    """StairsConfig with the public code's options (defaults: the paper's, `PAPER_VALUES`)."""
    one_step_grad: bool = False     # (a)
    out_proj: bool = False          # (a)
    gru_before_spatial: bool = False  # (c)
    dropout_mode: str = "remove"    # (d): "remove" (paper) | "attn_mask"
    bc_masked: bool = True          # (e): False = BC softmax over all actions
    bc_padded: bool = False         # (e): BC over every slot of the padded batch
    mixer: str = "qatten"           # (f): "qatten" (paper) | "mt_qattn"
    mixer_entity_dim: int = 64      # (f) mt_qattn: state-entity embedding
    mixer_attn_dim: int = 8         # (f) mt_qattn: attention query / key size
    hypernet_dim: int = 64          # (f) mt_qattn: hidden size of the two-layer hypernetworks
    double_q: bool = False          # TD argmax from a no-dropout online pass

    def __post_init__(self):
        super().__post_init__()
        need = stairs.need
        need(self.dropout_mode in ("remove", "attn_mask"),
             f"dropout_mode must be 'remove' or 'attn_mask', got {self.dropout_mode!r}")
        need(self.mixer in MIXERS, f"mixer must be one of {', '.join(MIXERS)}, got {self.mixer!r}")
        need(not (self.bc_padded and self.bc_masked), "bc_padded=True counts padded rows, which have no available "
             "action: it needs bc_masked=False (the public code masks neither)")
        for name in ("mixer_entity_dim", "mixer_attn_dim", "hypernet_dim"):
            need(isinstance(getattr(self, name), int) and getattr(self, name) >= 1,
                 f"{name} must be an integer >= 1, got {getattr(self, name)!r}")

    def changes(self, part: str) -> tuple[str, ...]:
        """"key=value" of each option of `part` (PARTS) set to a value other than the paper's."""
        return tuple(f"{k}={getattr(self, k)!r}" for k in PARTS[part] if getattr(self, k) != PAPER_VALUES[k])


def build_config(algo: str = "stairs", public_code: bool = False, **kw) -> PublicConfig:
    """`stairs.make_config` as a PublicConfig with, if `public_code`, every option of PUBLIC_CODE
    ((a)-(f), double Q); `kw` (the task-set sizes, single options, overrides) takes precedence."""
    public = {k: v for option in PUBLIC_CODE.values() for k, v in option.items()} if public_code else {}
    return stairs.make_config(algo, PublicConfig, **{**public, **kw})


def uses(cfg: stairs.StairsConfig, part: str) -> bool:
    """Whether cfg sets any option of `part` to a value other than the paper's (never for a plain StairsConfig)."""
    return bool(cfg.changes(part))


# ----------------------------------------------------------------------------------------------
# (d) attention masked as key and query


def attention_bias(keep: torch.Tensor, n_his: int, mode: str = "attn_mask") -> torch.Tensor:
    """The bias of `dropout_mode` for keep [R, K]: "remove" is the paper's (`stairs.attention_bias`,
    [R, 1, 1, L]); "attn_mask" masks pair (i, j) unless keep_i * keep_j -> [R, 1, L, L]."""
    if mode == "remove":
        return stairs.attention_bias(keep, n_his)
    keep_all = stairs.with_history(keep, n_his)                                  # [R, L]
    pair = keep_all[:, :, None] & keep_all[:, None, :]                          # [R, L, L]
    zero = torch.zeros(keep.shape[0], 1, *pair.shape[1:], device=keep.device)
    return zero.masked_fill(~pair[:, None], stairs.MASKED)


class PublicSpatialLayer(stairs.SpatialLayer):
    """The paper's layer, taking a pair bias of (d) too. The public code's masked_fill(-1e9) makes a
    fully masked row (a dropped token's query) uniform over all L tokens, with no gradient to q or
    k; a zero query on an unmasked row is exactly that. Left fully masked, the fused attention
    kernel's backward is wrong there (gradient norms near 1e8 in training on CPU)."""

    def attend(self, q, k, v, mask, want_attn: bool):
        if mask is not None and mask.shape[-2] > 1:
            empty = (mask < 0).all(-1, keepdim=True)                                # [R, 1, L, 1] fully masked rows
            mask, q = mask.masked_fill(empty, 0.0), q.masked_fill(empty, 0.0)
        return super().attend(q, k, v, mask, want_attn)


# ----------------------------------------------------------------------------------------------
# The local Q-network with (a), (c), (d)


class PublicAgent(stairs.StairsAgent):
    """StairsAgent with the public code's architecture options: (a) one-step gradient and out_proj,
    (c) GRU before the spatial pass, (d) attention masked as key and query. The parameters (names,
    order of creation) are the paper agent's, plus `out_proj` before the Q head."""
    layer_type = PublicSpatialLayer

    def build_head(self, cfg: stairs.StairsConfig):
        self.out_proj = nn.Linear(cfg.embed_dim, cfg.embed_dim) if cfg.out_proj else None   # (a)
        super().build_head(cfg)

    def attention_bias(self, keep: torch.Tensor) -> torch.Tensor:
        return attention_bias(keep, self.cfg.n_his, self.cfg.dropout_mode)            # (d)

    def f(self, l: int, j: int, x: torch.Tensor, bias, want_attn: bool):
        if self.cfg.one_step_grad and l == 0 and j == 0 and self.cfg.nu[0] > 1:      # (a)
            with torch.no_grad():
                return super().f(l, j, x, bias, want_attn)
        return super().f(l, j, x, bias, want_attn)

    def encode(self, e: torch.Tensor, h_L, h_H, t: int, bias: torch.Tensor | None = None,
               want_attn: bool = False):
        if self.cfg.gru_before_spatial:                                                # (c)
            if self.gru is not None and t % self.cfg.T_H == 0:
                h_H = self.gru(h_L, h_H)
            out, h_L, attns = self.spatial(e, h_L, h_H, bias, want_attn)
        else:
            out, h_L, h_H, attns = super().encode(e, h_L, h_H, t, bias, want_attn)
        return (out if self.out_proj is None else self.out_proj(out)), h_L, h_H, attns  # (a)


def build_agent(cfg: stairs.StairsConfig) -> stairs.StairsAgent:
    """The local Q-network of cfg: the paper's StairsAgent, or PublicAgent with (a), (c) or (d)."""
    return (PublicAgent if uses(cfg, "agent") else stairs.StairsAgent)(cfg)


# ----------------------------------------------------------------------------------------------
# (f) ODIS's mixer


class MTQattnMixer(nn.Module):
    """(f) ODIS's "mt_qattn": QMIX (Rashid et al. 2018) whose hypernetworks read a state embedding
    pooled by attention over the state entities (Zhang et al. 2023), so one set of weights mixes any
    N agents and Ke enemies / landmarks.

    x = [u_1..u_N, v_1..v_Ke], u_i = W_sa s_i, v_j = W_se s_j   (linear entity embeddings, dim E)
    e_s = mean_k sum_j softmax_j(W_q x_k . W_k x_j / sqrt(d_attn)) x_j   (self-attention, mean-pooled)
    W1_i = |hyper_w1([e_s, u_i])|, b1 = hyper_b1(e_s), h = ELU(sum_i Q_i W1_i + b1)     [mixer_dim]
    Q_tot = |hyper_w2(e_s)| . h + V(e_s)
    dQ_tot/dQ_i = sum_k |w2_k| ELU'(.)_k |W1_ik| >= 0: monotone in every Q_i. The hypernetworks are
    Linear-ReLU-Linear (hidden `hypernet_dim`), V is Linear-ReLU-Linear (hidden `mixer_dim`), b1 one
    Linear; the public code scores query entity j against key entity k and normalises over j, which
    is this attention with the names of W_q and W_k swapped (the same family of functions).
    """
    def __init__(self, cfg: PublicConfig):
        super().__init__()
        stairs.check_state_sizes(cfg, "MTQattnMixer")
        E, Dm, Hd = cfg.mixer_entity_dim, cfg.mixer_dim, cfg.hypernet_dim
        self.W_sa, self.W_se = nn.Linear(cfg.d_state_ally, E), nn.Linear(cfg.d_state_en, E)
        self.W_q, self.W_k = nn.Linear(E, cfg.mixer_attn_dim), nn.Linear(E, cfg.mixer_attn_dim)
        two_layer = lambda d_in, d_hid, d_out: nn.Sequential(nn.Linear(d_in, d_hid), nn.ReLU(inplace=True),
                                                             nn.Linear(d_hid, d_out))
        self.hyper_w1 = two_layer(2 * E, Hd, Dm)                              # |.| -> W1_i >= 0
        self.hyper_w2 = two_layer(E, Hd, Dm)                                  # |.| -> w2 >= 0
        self.hyper_b1 = nn.Linear(E, Dm)
        self.V = two_layer(E, Dm, 1)

    def forward(self, q, ally, en, agent_mask=None, en_mask=None):
        """q [M, N] chosen (or max) Q_i, ally [M, N, d_sa], en [M, Ke, d_se] -> Q_tot [M].

        agent_mask [M, N] / en_mask [M, Ke] bool mark real agents / entities (None = all real)."""
        M, N = q.shape
        u, v = self.W_sa(ally), self.W_se(en)                                     # [M, N, E], [M, Ke, E]
        x = torch.cat([u, v], 1)                                                  # [M, N + Ke, E]
        am = q.new_ones(M, N) if agent_mask is None else agent_mask.to(q.dtype)   # [M, N]
        em = q.new_ones(M, en.shape[1]) if en_mask is None else en_mask.to(q.dtype)  # [M, Ke]
        real = torch.cat([am, em], 1)                                             # [M, N + Ke]
        qk, kk = self.W_q(x), self.W_k(x)                                         # [M, N + Ke, d_attn]
        scores = (qk @ kk.transpose(1, 2)) / math.sqrt(qk.shape[-1])               # [M, query, key]
        scores = scores.masked_fill(real[:, None, :] == 0, torch.finfo(q.dtype).min)
        pooled = scores.softmax(-1) @ x                                           # [M, N + Ke, E]
        e_s = (pooled * real[..., None]).sum(1) / real.sum(1, keepdim=True).clamp(min=1.0)  # [M, E]
        w1 = self.hyper_w1(torch.cat([e_s[:, None].expand(-1, N, -1), u], -1)).abs()    # [M, N, Dm]
        h = F.elu(((q * am)[..., None] * w1).sum(1) + self.hyper_b1(e_s))         # [M, Dm]
        return (self.hyper_w2(e_s).abs() * h).sum(-1) + self.V(e_s).squeeze(-1)   # [M]


def build_mixer(cfg: stairs.StairsConfig) -> nn.Module:
    """The mixer `cfg.mixer` names: the paper's Qatten (`stairs.make_mixer`) or (f) MTQattnMixer."""
    return MTQattnMixer(cfg) if uses(cfg, "mixer") else stairs.make_mixer(cfg)


# ----------------------------------------------------------------------------------------------
# The objective with (d), (e) and double Q


def public_loss(agent, mixer, target_agent, target_mixer, batch: stairs.Batch,
                generator: torch.Generator | None = None, train: bool = True, precision: str = "fp32",
                overlap: bool = False):
    """`stairs.stairs_loss` with the public code's loss options: (d) an entity dropped by "attn_mask"
    keeps its action in the BC term, (e) the BC term unmasked and over every padded slot, double Q.

    Passes: one online unroll with token dropout (with gradient; over every slot with `bc_padded`),
    one target unroll without autograd, and, only for `double_q`, one online unroll without dropout
    and without autograd (the last two on a second thread with `overlap`). Returns (loss, info)."""
    cfg = agent.cfg
    lens, actions, keep = stairs.loss_inputs(batch, cfg, generator, train)
    B, T1, N = actions.shape
    own, oa, en, n_online = batch.own, batch.oa, batch.en, lens
    padded_bc = cfg.regulariser == "bc" and cfg.bc_padded
    if padded_bc:  # (e) BC rows on every slot: unroll them all, zeros after the bootstrap slot as in ODIS files
        after = torch.arange(T1, device=lens.device)[None] > lens[:, None]      # [B, T1]
        own, oa, en = (x.masked_fill(after.view(B, T1, *[1] * (x.dim() - 2)), 0.0) for x in (own, oa, en))
        n_online = torch.full_like(lens, T1)
    n_next = (lens + 1).clamp(max=T1)

    def next_step_passes():                                                      # target and double-Q argmax
        q_tgt = stairs.unroll(target_agent, batch.own, batch.oa, batch.en, n_next, None, precision)  # [B, T1, N, A]
        return q_tgt, (stairs.unroll(agent, batch.own, batch.oa, batch.en, n_next, None, precision)
                       if cfg.double_q else None)
    q, (q_tgt, q_on) = stairs.passes(lambda: stairs.unroll(agent, own, oa, en, n_online, keep, precision),
                                     next_step_passes, overlap)
    with torch.no_grad():
        avail_next = batch.avail[:, 1:]                                          # [B, T, N, A]
        if cfg.double_q:
            _, a_star = masked_max(q_on[:, 1:], avail_next)                      # [B, T, N]
            q_next = q_tgt[:, 1:].gather(-1, a_star[..., None]).squeeze(-1)
            q_next = q_next.masked_fill(~avail_next.any(-1), 0.0)
        else:
            q_next, _ = masked_max(q_tgt[:, 1:], avail_next)                     # [B, T, N]
    q_t, a_t = q[:, :-1], actions[:, :-1]                                        # [B, T, N, A], [B, T, N]
    td, terms = stairs.td_term(mixer, target_mixer, batch, q_t, a_t, q_next, cfg.gamma)
    if cfg.regulariser != "bc":
        return stairs.total_loss(td, stairs.conservative_term(mixer, q_t, batch, terms["q_tot"]), cfg.lam, terms)
    T_bc = T1 if padded_bc else T1 - 1                                           # (e) rows: every slot or t < T
    amask = batch.avail[:, :T_bc] if cfg.bc_masked else None
    kept = stairs.kept_actions(keep, cfg, batch.oa.shape[-2]) if cfg.dropout_mode == "remove" else None  # (d)
    if kept is not None:
        amask = kept[:, :T_bc] if amask is None else amask & kept[:, :T_bc]
    if padded_bc:  # divisor: the public code's TD mask, stored slots without the one after a terminal
        counted = ~after
        counted[:, 1:] &= ~batch.terminated[:, :-1]
        reg = stairs.bc_loss(q, actions, amask, torch.ones_like(counted), counted)
    else:
        reg = stairs.bc_loss(q_t, a_t, amask, batch.filled[:, :-1])
    return stairs.total_loss(td, reg, cfg.lam, terms)


def objective(agent, mixer, target_agent, target_mixer, batch: stairs.Batch,
                generator: torch.Generator | None = None, train: bool = True, precision: str = "fp32",
                overlap: bool = False):
    """The objective of cfg: the paper's (`stairs.stairs_loss`) unless cfg sets a loss option of the
    public code ((d), (e), double Q; then `public_loss`). Returns (loss, info)."""
    loss = public_loss if uses(agent.cfg, "loss") else stairs.stairs_loss
    return loss(agent, mixer, target_agent, target_mixer, batch, generator, train, precision, overlap)
