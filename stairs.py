"""STAIRS-Former: the paper's model, mixer and objective, in one importable file.

Reference implementation of "STAIRS-Former: Spatio-Temporal Attention with Interleaved Recursive
Structure Transformer for Offline Multi-task Multi-agent RL" (ICLR 2026), to be read top to bottom
beside the paper's section 4: the configuration (appendix table "Hyper-parameters of STAIRS-Former",
the ablations of the table "Ablation results on Seen and Unseen tasks", UPDeT-m), the Spatial-Former
layer with the dual FFN of eq. (5), token dropout (§4.3), the local Q-network (eq. (2) embeddings,
eq. (3) recursion, eq. (4) history, the Q head f_O), the per-step unroll of whole episodes, the
Qatten mixer and the objective of §4.4 (TD target eq. (6), loss eq. (7)). torch and the standard
library only, no I/O. The authors' public code's variants are in `models/stairs_public.py`, the
continuous-control model (MaMuJoCo, TD3+BC) in `models/stairs_td3bc.py`.

Legend of tensor dimensions (used in every shape comment)
    B   episodes in a batch               T1  time steps stored per episode (T real + 1 bootstrap)
    N   agents                            R   rows processed together (episodes x N)
    Ka  other-agent tokens (usually N-1)  Ke  environment-entity tokens (enemies / landmarks)
    K   entity tokens = 1 + Ka + Ke       L   sequence length = K + number of history tokens (2, or 1)
    D   embed dim (64)                    H   attention heads; Dh = D / H
    A   actions = n_base_actions + Ke (entity actions) or n_base_actions
    M   rows given to the mixer (B x T)   Dm  mixer embed dim
    d_own, d_oa, d_en                     raw feature sizes of the three token types
    d_sa, d_se                            raw feature sizes of ally / enemy state entities (mixer)

Why the BC term is a cross-entropy: eq. (7) writes the regulariser as -lambda/N sum_i Q_i(a_i).
That term is unbounded below for a Q-network (adding a constant to every Q_i(.) lowers the loss
forever, only the TD term pushes back), so it is not well-posed on its own; TD3+BC for discrete
actions is written as the cross-entropy of softmax(Q_i) against the dataset action, which is
bounded and shift-invariant. That is used here, as a mean over real (step, agent) rows.
"""
from __future__ import annotations

import concurrent.futures
import functools
import math
from dataclasses import dataclass, fields
from typing import NamedTuple

import torch
import torch.nn as nn
import torch.nn.functional as F

ABLATIONS = {   # `make_config(algo)`: the paper, the table "Ablation results on Seen and Unseen tasks", UPDeT-m
    "stairs": {},                            # the paper: StairsConfig's defaults
    "wo_temporal": dict(temporal=False),     # no h_H token, no GRU: one history token as in UPDeT
    "wo_spatial": dict(nu=(1,)),             # M = 1 layer, one recursion
    "wo_dropout": dict(p_drop=0.0),
    "wo_st": dict(temporal=False, nu=(1,)),
    "wo_std": dict(temporal=False, nu=(1,), p_drop=0.0),  # all three: UPDeT-like transformer, STAIRS loss
    "wo_dual_ffn": dict(dual_ffn=False),     # one shared FFN for entity and history tokens (eq. 5 off)
    # the UPDeT-m baseline: one layer, one history token read back from the output, shared FFN, no token
    # dropout, and the conservative term 5 * [Q_tot(s, argmax a) - Q_tot(s, a_data)] instead of BC
    "updet-m": dict(temporal=False, nu=(1,), p_drop=0.0, dual_ffn=False, regulariser="conservative", lam=5.0),
}
ALGOS = tuple(ABLATIONS)
MASKED = torch.finfo(torch.bfloat16).min   # attention-bias fill of a masked pair (see attention_bias)


@dataclass(frozen=True)
class TaskSizes:
    """What a task set fixes of a model (feature sizes of tokens and state entities, the action layout;
    identical across the tasks of a set): the first fields of StairsConfig and of every other model's config."""
    d_own: int
    d_oa: int
    d_en: int
    n_base_actions: int            # actions read from the own token (moves, stop, no-op)
    entity_actions: bool = True    # action n_base + j acts on entity token j (UPDeT head)
    d_state_ally: int = 0          # mixer inputs; 0 = no mixer needed (model-only use)
    d_state_en: int = 0

    @staticmethod
    def of(source) -> dict:
        """These fields read from anything that has them (a task, another model's config)."""
        return {f.name: getattr(source, f.name) for f in fields(TaskSizes)}


@dataclass(frozen=True)
class StairsConfig(TaskSizes):
    """Everything that defines the paper's model and its loss (what checkpoints store), after the task
    set's sizes (TaskSizes). Defaults are the paper's; `check_config` validates every field."""
    # -- Spatial-Former (eq. 3, 5)
    embed_dim: int = 64
    n_heads: int = 1
    ffn_mult: int = 4              # FFN hidden = ffn_mult * embed_dim
    nu: tuple[int, ...] = (2, 1)   # recursions per layer; M = len(nu)
    dual_ffn: bool = True          # eq. 5: disjoint FFN_obs / FFN_his
    tau: float = 1.0               # attention temperature (appendix "Attention Sharpening")
    # -- temporal module (eq. 4)
    temporal: bool = True          # False: no h_H token and no GRU (w/o Temporal, UPDeT)
    T_H: int = 3
    # -- token dropout (§4.3)
    p_drop: float = 0.1
    # -- the Qatten mixer (§4.4)
    mixer_heads: int = 4
    mixer_dim: int = 32            # mixing embed dim
    # -- loss (§4.4)
    gamma: float = 0.99
    lam: float = 1.0               # weight of the regulariser (BC; 5 for the conservative term)
    regulariser: str = "bc"        # "bc" (paper) | "conservative" (UPDeT-m)
    lr: float = 5e-4

    def __post_init__(self):
        check_config(self)

    def changes(self, part: str) -> tuple[str, ...]:
        """"field=value" of each field of a config subclass that changes `part` ("agent", "mixer",
        "loss") away from the paper: none here. The paper's StairsAgent, make_mixer and stairs_loss
        refuse a config that names any (check_paper), so an option is never silently ignored."""
        return ()

    @property
    def n_his(self) -> int:
        """Number of history tokens: 2 (h_L, h_H) or 1 (h_L only, w/o Temporal / UPDeT)."""
        return 2 if self.temporal else 1


def make_config(algo: str = "stairs", config_type: type = StairsConfig, **kw) -> StairsConfig:
    """The paper's configuration, an ablation or UPDeT-m, as `config_type` (StairsConfig or a subclass).
    `kw` gives the task-set sizes (d_own, d_oa, d_en, n_base_actions, ...) and any override."""
    if algo not in ALGOS:
        raise ValueError(f"unknown algo {algo!r}; valid: {', '.join(ALGOS)}")
    return config_type(**{**ABLATIONS[algo], **kw})


# ----------------------------------------------------------------------------------------------
# Spatial-Former layer f(.; theta_l): attention + dual FFN (eq. 5)


class FFN(nn.Sequential):
    """Position-wise two-layer FFN, D -> ffn_mult*D -> D (ReLU in place: the hidden layer is the
    largest activation of the model, and the Linear before it does not need its output)."""
    def __init__(self, d: int, mult: int):
        super().__init__(nn.Linear(d, mult * d), nn.ReLU(inplace=True), nn.Linear(mult * d, d))


class SpatialLayer(nn.Module):
    """One transformer layer f(.; theta_l) (post-norm as in UPDeT) with the dual FFN of eq. (5).

    x = LN1(z + Attn(z));  out = LN2(x + [FFN_obs(x_obs), FFN_his(x_his)]).
    """
    def __init__(self, cfg: StairsConfig):
        super().__init__()
        D = cfg.embed_dim
        self.H, self.scale = cfg.n_heads, 1.0 / (cfg.tau * math.sqrt(D // cfg.n_heads))
        self.qkv, self.proj = nn.Linear(D, 3 * D), nn.Linear(D, D)
        self.ln1, self.ln2 = nn.LayerNorm(D), nn.LayerNorm(D)
        self.ffn_obs = FFN(D, cfg.ffn_mult)
        self.ffn_his = FFN(D, cfg.ffn_mult) if cfg.dual_ffn else None
        self.n_his = cfg.n_his

    def forward(self, z: torch.Tensor, bias: torch.Tensor | None, want_attn: bool = False):
        """z [R, L, D]; bias [R, 1, 1, L] additive attention bias (or None). Returns (out [R, L, D],
        attention weights [R, H, L, L] if want_attn else None)."""
        R, L, D = z.shape
        q, k, v = (self.qkv(z).view(R, L, 3, self.H, D // self.H)
                   .transpose(1, 3).unbind(2))  # [R, H, 3, L, Dh] -> 3 x [R, H, L, Dh]
        y, attn = self.attend(q, k, v, None if bias is None else bias.to(q.dtype), want_attn)
        y = y.transpose(1, 2).reshape(R, L, D)                                          # [R, H, L, Dh] -> [R, L, D]
        x = self.ln1(z + self.proj(y))
        if self.ffn_his is None:
            f = self.ffn_obs(x)
        else:  # eq. (5): entity tokens and history tokens through disjoint FFNs
            f = torch.cat([self.ffn_obs(x[:, :-self.n_his]), self.ffn_his(x[:, -self.n_his:])], 1)
        return self.ln2(x + f), attn

    def attend(self, q, k, v, mask, want_attn: bool):
        """softmax(q k^T / (tau sqrt(Dh)) + mask) v, q/k/v [R, H, L, Dh] -> [R, H, L, Dh], by torch's fused
        kernel; `want_attn` computes the same explicitly to return the weights."""
        if not want_attn:
            return F.scaled_dot_product_attention(q, k, v, attn_mask=mask, scale=self.scale), None
        scores = (q @ k.transpose(-1, -2)) * self.scale                                 # [R, H, L, L]
        attn = (scores if mask is None else scores + mask).softmax(-1)                  # [R, H, L, L]
        return attn @ v, attn


# ----------------------------------------------------------------------------------------------
# Token dropout (§4.3)


def token_keep_mask(shape: tuple[int, ...], n_oa: int, n_en: int, p: float,
                    target_entity: torch.Tensor | None = None,
                    generator: torch.Generator | None = None, device=None, n_own: int = 1) -> torch.Tensor:
    """Sample which entity tokens are kept; bool [*shape, K] over [own_1..n_own, oa_1..Ka, en_1..Ke].

    Each oa/en token is dropped independently with probability p, except (1) the own token(s) (one in
    the discrete model; the continuous model's own joints, where its action heads live) and (3) the
    entity token tied to the dataset action (`target_entity` [*shape] long, the index j of the
    acted-on entity or -1). (2) History tokens are not part of this mask: they are never dropped.
    """
    need(0.0 <= p < 1.0, f"p must be in [0, 1), got {p!r}")
    need(target_entity is None or target_entity.shape == tuple(shape),
         f"target_entity must have shape {tuple(shape)}, got "
         f"{None if target_entity is None else tuple(target_entity.shape)}")
    K = n_own + n_oa + n_en
    keep = torch.rand(*shape, K, generator=generator, device=device) >= p     # [*shape, K]
    keep[..., :n_own] = True                                                    # (1) own token(s)
    if target_entity is not None and n_en > 0:
        tied = F.one_hot((target_entity + 1).clamp(0, n_en), n_en + 1)[..., 1:].bool()  # [*shape, Ke]
        keep[..., n_own + n_oa:] |= tied                                        # (3) dataset-action entity
    return keep


def attention_bias(keep: torch.Tensor, n_his: int) -> torch.Tensor:
    """Additive attention bias, keep [R, K] bool -> [R, 1, 1, L]: a dropped token is absent as a key
    (`MASKED`, the bfloat16 minimum: finite in bf16, fp32 and fp64, far beyond any score, so a fully
    masked row stays uniform, not NaN); history tokens are always kept (§4.3 (2))."""
    keep_all = with_history(keep, n_his)                                       # [R, L]
    zero = torch.zeros(keep.shape[0], 1, 1, keep_all.shape[1], device=keep.device)
    return zero.masked_fill(~keep_all[:, None, None, :], MASKED)


def with_history(keep: torch.Tensor, n_his: int) -> torch.Tensor:
    """keep [R, K] over entity tokens -> [R, L] over all tokens: history tokens are never dropped."""
    return torch.cat([keep, keep.new_ones(keep.shape[0], n_his)], 1)


# ----------------------------------------------------------------------------------------------
# The local Q-network: eq. (2) embeddings, eq. (3) recursion, eq. (4) history, f_O


class AgentOut(NamedTuple):
    q: torch.Tensor                # [R, A]
    h_L: torch.Tensor              # [R, D]
    h_H: torch.Tensor | None       # [R, D] (None without the temporal module)
    attn: list | None              # per layer application: [R, H, L, L]


class SpatioTemporal(nn.Module):
    """The trunk every STAIRS network shares: Spatial-Former layers theta_1..theta_M with recursions
    (eq. 3) and dual FFN (eq. 5), and the temporal module g(.; psi) (eq. 4). Subclasses give the token
    embeddings of eq. (2) (`embed`, created first) and the head (`step`): StairsAgent, JointNet."""
    layer_type = SpatialLayer      # the class of theta_l

    def __init__(self, cfg: StairsConfig, embeddings: dict[str, nn.Module]):
        super().__init__()
        self.cfg, D = cfg, cfg.embed_dim
        for name, module in embeddings.items():                           # eq. (2)
            setattr(self, name, module)
        self.layers = nn.ModuleList(self.layer_type(cfg) for _ in cfg.nu)  # theta_1..theta_M
        self.gru = nn.GRUCell(D, D) if cfg.temporal else None             # g(.; psi), eq. (4)

    @property
    def dtype(self) -> torch.dtype:
        return self.layers[0].qkv.weight.dtype

    def initial_history(self, R: int, device=None):
        """h_L, h_H of step -1: zeros [R, D] in the model's dtype (h_H None without the temporal module)."""
        z = torch.zeros(R, self.cfg.embed_dim, device=device, dtype=self.dtype)
        return z, (z if self.cfg.temporal else None)

    def attention_bias(self, keep: torch.Tensor) -> torch.Tensor:
        return attention_bias(keep, self.cfg.n_his)

    def f(self, l: int, j: int, x: torch.Tensor, bias, want_attn: bool):
        """z^l_{j+1} = f(x; theta_l) with x = z^l_j + z^{l-1} (eq. 3, its indices l and j):
        (z^l_{j+1} [R, L, D], attention or None)."""
        return self.layers[l](x, bias, want_attn)

    def spatial(self, e: torch.Tensor, h_L, h_H, bias=None, want_attn: bool = False):
        """The Spatial-Former on z^0 = [e, h_L, h_H] (eq. 3) -> (z_sp [R, L, D], h_L = z_sp at the first
        history position (eq. 4: z_sp[-2], or [-1] with one history token), attention weights or None)."""
        K = e.shape[1]
        his = [h_L, h_H] if self.cfg.temporal else [h_L]
        z = torch.cat([e, torch.stack(his, 1)], 1)                             # z^0: [R, L, D]
        attns = [] if want_attn else None
        for l, nu_l in enumerate(self.cfg.nu):
            z_prev, z_l = z, None                                              # z^{l-1}; z^l_0 = 0
            for j in range(nu_l):                                              # z^l_0 + z^{l-1} = z^{l-1}
                z_l, a = self.f(l, j, z_prev if z_l is None else z_l + z_prev, bias, want_attn)
                if want_attn:
                    attns.append(a)
            z = z_l                                                            # z^l = z^l_{nu_l}
        return z, z[:, K], attns

    def encode(self, e: torch.Tensor, h_L, h_H, t: int, bias: torch.Tensor | None = None,
               want_attn: bool = False):
        """One step for R rows: e [R, K, D] (eq. 2), h_L/h_H [R, D] of step t-1, bias of token dropout or
        padding (None = all kept) -> (out [R, L, D] read by the heads, h_L, h_H of step t, attns)."""
        out, h_L, attns = self.spatial(e, h_L, h_H, bias, want_attn)
        if self.gru is not None and t % self.cfg.T_H == 0:                     # eq. (4): every T_H steps
            h_H = self.gru(h_L, h_H)
        return out, h_L, h_H, attns


class StairsAgent(SpatioTemporal):
    """Local Q-network Q(o^i_{0:t}, .): entity embeddings, Spatial-Former, temporal module, Q head."""

    def __init__(self, cfg: StairsConfig):
        if type(self) is StairsAgent:                                          # a subclass answers for its own
            check_paper(cfg, "agent", "StairsAgent")
        D = cfg.embed_dim
        super().__init__(cfg, dict(W_own=nn.Linear(cfg.d_own, D), W_oa=nn.Linear(cfg.d_oa, D),
                                   W_en=nn.Linear(cfg.d_en, D)))  # eq. (2): one linear map per entity type
        self.build_head(cfg)

    def build_head(self, cfg: StairsConfig):
        """f_O: Q of the base actions from the own token's output, of entity action j from entity token j's."""
        self.q_base = nn.Linear(cfg.embed_dim, cfg.n_base_actions)
        self.q_entity = nn.Linear(cfg.embed_dim, 1) if cfg.entity_actions else None

    def n_actions(self, n_en: int) -> int:
        return self.cfg.n_base_actions + (n_en if self.cfg.entity_actions else 0)

    def embed(self, own, oa, en):
        """eq. (2). own [..., d_own], oa [..., Ka, d_oa], en [..., Ke, d_en] -> e [..., K, D]."""
        return torch.cat([self.W_own(own).unsqueeze(-2), self.W_oa(oa), self.W_en(en)], -2)

    def check_inputs(self, own, oa, en):
        check_tokens(self.cfg, own, oa, en)

    def step(self, e: torch.Tensor, n_en: int, h_L, h_H, t: int, bias: torch.Tensor | None = None,
             want_attn: bool = False) -> AgentOut:
        """One time step for R rows (`encode`); the last n_en of the K tokens of e are environment
        entities. Returns Q [R, A] and the histories of step t."""
        K = e.shape[1]
        out, h_L, h_H, attns = self.encode(e, h_L, h_H, t, bias, want_attn)
        q = self.q_base(out[:, 0])                                             # [R, n_base]
        if self.q_entity is not None and n_en > 0:
            q_en = self.q_entity(out[:, K - n_en:K]).squeeze(-1)               # [R, Ke]
            q = torch.cat([q, q_en], 1)                                        # [R, A]
        return AgentOut(q, h_L, h_H, attns)

    def forward(self, own, oa, en, h_L, h_H, t: int, keep=None, want_attn: bool = False) -> AgentOut:
        """One step from raw tokens: own [R, d_own], oa [R, Ka, d_oa], en [R, Ke, d_en] -> AgentOut."""
        check_rank(own, 2, "[R, d_own] in forward (one step)")
        self.check_inputs(own, oa, en)
        bias = None if keep is None else self.attention_bias(keep)
        return self.step(self.embed(own, oa, en), en.shape[-2], h_L, h_H, t, bias, want_attn)


# ----------------------------------------------------------------------------------------------
# Whole episodes: the recurrence of eq. (4) over t = 0 .. n_steps-1


PRECISIONS = ("fp32", "bf16")


def autocast(precision: str, device: torch.device):
    """The agent's compute precision: "fp32", or "bf16" = torch.autocast to bfloat16 (linear, matmul
    and attention in bfloat16; LayerNorm, softmax reductions and the GRU stay in fp32 as autocast decides)."""
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {', '.join(PRECISIONS)}, got {precision!r}")
    return torch.autocast(device.type, torch.bfloat16, enabled=precision == "bf16")


def unroll_plain(agent: StairsAgent, own, oa, en, n_steps: torch.Tensor, keep: torch.Tensor | None = None):
    """The reading path of `unroll`: every row of the batch steps through every t from zero histories.
    own [B, T1, N, d_own], oa [B, T1, N, Ka, d_oa], en [B, T1, N, Ke, d_en], n_steps [B] long, keep
    [B, T1, N, K] bool (dropout and/or padding; None = all kept) -> Q [B, T1, N, A], 0 for t >= n_steps."""
    check_rank(own, 4, "[B, T1, N, d_own] in unroll")
    check_steps(n_steps, *own.shape[:2])
    B, T1, N = own.shape[:3]
    h_L, h_H = agent.initial_history(B * N, own.device)                        # [B*N, D]
    qs = []
    for t in range(T1):
        rows = lambda x: x[:, t].flatten(0, 1)                                  # [B, N, ...] -> [B*N, ...]
        out = agent(rows(own), rows(oa), rows(en), h_L, h_H, t, None if keep is None else rows(keep))
        qs.append(out.q.view(B, N, -1))                                         # [B*N, A] -> [B, N, A]
        h_L, h_H = out.h_L, out.h_H
    real = torch.arange(T1, device=own.device)[None] < n_steps[:, None]         # [B, T1]
    return torch.stack(qs, 1).masked_fill(~real[..., None, None], 0.0)          # [B, T1, N, A]


def unroll(agent: StairsAgent, own, oa, en, n_steps: torch.Tensor, keep: torch.Tensor | None = None,
           precision: str = "fp32"):
    """Q-values of whole episodes, as `unroll_plain` (a test checks that they agree) but without work
    for padded steps (`unroll_tokens`). Returns Q [B, T1, N, A] in the model's dtype."""
    check_rank(own, 4, "[B, T1, N, d_own] in unroll")
    Ke = en.shape[-2]
    return unroll_tokens(agent, (own, oa, en), Ke, agent.n_actions(Ke), n_steps, keep, precision)[0]


def unroll_tokens(net: SpatioTemporal, tokens: tuple, n_head_tokens: int, n_out: int, n_steps: torch.Tensor,
                  keep: torch.Tensor | None = None, precision: str = "fp32", alt: tuple | None = None):
    """The outputs of `net.step` over whole episodes, for any STAIRS network (`unroll`, `joint_unroll`).

    tokens: the raw token tensors of `net.embed`, each [B, T1, N, ...]; n_head_tokens goes to `net.step`
    (how many tokens its head reads: the entities of the discrete head, the own joints of the continuous
    one), n_out is its output size;
    keep as in `unroll_plain`. `alt`: other tokens of the same shapes, stepped with the histories of
    `tokens` (net(tau_t, x_alt): the critic's value of another action after the dataset's history).
    Returns (out [B, T1, N, n_out], out of alt or None) in the model's dtype (also under "bf16"
    autocast), zero where t >= n_steps[b]. Episodes are sorted by length, so the episodes still
    running at step t are a prefix of the sorted batch: each step processes only those rows."""
    net.check_inputs(*tokens)
    own = tokens[0]
    B, T1, N = own.shape[:3]
    D = net.cfg.embed_dim
    check_steps(n_steps, B, T1)
    order = torch.argsort(n_steps, descending=True, stable=True)                # sorted position -> episode
    lens = n_steps[order]
    tt, bb = (lens[None, :] > torch.arange(T1, device=own.device)[:, None]).nonzero(as_tuple=True)
    src = order[bb] * T1 + tt                                                    # [S] index into B*T1
    n_active = torch.bincount(tt, minlength=T1).tolist()                        # [T1] episodes at step t
    pack = lambda x: x.reshape(B * T1, N, *x.shape[3:])[src]                    # [B, T1, N, ...] -> [S, N, ...]
    variants = [tokens] + ([] if alt is None else [alt])
    outs = [[] for _ in variants]
    with autocast(precision, own.device):
        e = [net.embed(*map(pack, x)) for x in variants]                         # eq. (2): [S, N, K, D] each
        K = e[0].shape[-2]
        e_steps = [x.split(n_active) for x in e]                                  # per step: [n_t, N, K, D]
        bias_steps = None if keep is None else net.attention_bias(                  # [S*N, 1, 1 or L, L] per step
            pack(keep).reshape(-1, K)).split([n * N for n in n_active])
        h_L, h_H = net.initial_history(B * N, own.device)                          # [B*N, D]
        V = len(variants)
        for t, n_t in enumerate(n_active):
            if n_t == 0:
                break
            R = n_t * N
            rep = lambda x: x if x is None or V == 1 else x.repeat(V, *[1] * (x.dim() - 1))  # [R, ...] -> [V*R, ...]
            out = net.step(torch.cat([x[t].reshape(R, K, D) for x in e_steps]), n_head_tokens,  # [V*R, K, D]
                           rep(h_L[:R]), rep(None if h_H is None else h_H[:R]), t,
                           None if bias_steps is None else rep(bias_steps[t]))
            h_L, h_H = out.h_L[:R], None if out.h_H is None else out.h_H[:R]     # histories of `tokens` only
            for acc, q in zip(outs, out.q.split(R)):
                acc.append(q.view(n_t, N, -1))                                   # [R, n_out] -> [n_t, N, n_out]
    result = []
    for acc in outs:
        q = torch.zeros(B * T1, N, n_out, device=own.device, dtype=net.dtype)
        if acc:
            q = q.index_copy(0, src, torch.cat(acc).to(q.dtype))                 # scatter packed rows back
        result.append(q.view(B, T1, N, n_out))                                   # [B*T1, N, n_out] -> [B, T1, N, n_out]
    return result[0], (result[1] if alt is not None else None)


# ----------------------------------------------------------------------------------------------
# The Qatten mixer (§4.4; Yang et al. 2020)


class QattenMixer(nn.Module):
    """Q_tot = c(s) + sum_h w_h(s) sum_i lambda_{i,h}(s) Q_i, with w_h >= 0 and lambda a softmax.

    The state is given as entities (allies [.., N, d_sa], enemies/landmarks [.., Ke, d_se]):
    e_s = mean of the embedded entities (any count, permutation-invariant); lambda_{i,h} is the
    attention of head h between a query from e_s and a key from agent i's own state features.
    dQ_tot/dQ_i = sum_h w_h lambda_{i,h} >= 0, so the mixer is monotone (the max over joint
    actions is the mix of per-agent maxima).
    """
    def __init__(self, cfg: StairsConfig):
        super().__init__()
        check_state_sizes(cfg, "QattenMixer")
        Dm, self.Hm = cfg.mixer_dim, cfg.mixer_heads
        self.W_sa, self.W_se = nn.Linear(cfg.d_state_ally, Dm), nn.Linear(cfg.d_state_en, Dm)
        self.W_q = nn.Linear(Dm, Dm * self.Hm, bias=False)
        self.W_k = nn.Linear(Dm, Dm * self.Hm, bias=False)
        self.w_head = nn.Linear(Dm, self.Hm)                                  # |.| -> w_h >= 0
        self.c = nn.Sequential(nn.Linear(Dm, Dm), nn.ReLU(inplace=True), nn.Linear(Dm, 1))

    def forward(self, q, ally, en, agent_mask=None, en_mask=None):
        """q [M, N] chosen (or max) Q_i, ally [M, N, d_sa], en [M, Ke, d_se] -> Q_tot [M].

        agent_mask [M, N] / en_mask [M, Ke] bool mark real agents / entities (None = all real)."""
        M, N = q.shape
        Ke, Hm = en.shape[1], self.Hm
        u = F.relu(self.W_sa(ally))                                               # [M, N, Dm]
        v = F.relu(self.W_se(en))                                                 # [M, Ke, Dm]
        am = q.new_ones(M, N) if agent_mask is None else agent_mask.to(q.dtype)   # [M, N]
        em = q.new_ones(M, Ke) if en_mask is None else en_mask.to(q.dtype)       # [M, Ke]
        e_s = ((u * am[..., None]).sum(1) + (v * em[..., None]).sum(1)) / (am.sum(1) + em.sum(1))[:, None]  # [M, Dm]
        Dm = e_s.shape[-1]
        qh = self.W_q(e_s).view(M, Hm, 1, Dm)                                     # [M, Hm, 1, Dm]
        kh = self.W_k(u).view(M, N, Hm, Dm).transpose(1, 2)                       # [M, N, Hm, Dm] -> [M, Hm, N, Dm]
        logits = (qh * kh).sum(-1) / math.sqrt(Dm)                                 # [M, Hm, N]
        logits = logits.masked_fill(am[:, None, :] == 0, torch.finfo(q.dtype).min)
        lam = logits.softmax(-1)                                                  # lambda_{i,h}: [M, Hm, N]
        w = self.w_head(e_s).abs()                                                # w_h >= 0: [M, Hm]
        q_heads = (lam * (q * am)[:, None, :]).sum(-1)                            # [M, Hm]
        return self.c(e_s).squeeze(-1) + (w * q_heads).sum(-1)                   # [M]


def make_mixer(cfg: StairsConfig) -> nn.Module:
    """The paper's mixer, Qatten."""
    check_paper(cfg, "mixer", "make_mixer")
    return QattenMixer(cfg)


def mix(mixer, q_agents, state_ally, state_en):
    """Apply the mixer to every step at once: q_agents [B, T, N] -> Q_tot [B, T]."""
    B, T, N = q_agents.shape
    out = mixer(q_agents.reshape(B * T, N), state_ally.reshape(B * T, N, -1),   # [B*T, N], [B*T, N, d_sa]
                state_en.reshape(B * T, *state_en.shape[2:]))                    # [B*T, Ke, d_se]
    return out.view(B, T)                                                        # [B*T] -> [B, T]


# ----------------------------------------------------------------------------------------------
# The objective (§4.4): TD target eq. (6), TD + lambda BC eq. (7)


class Batch(NamedTuple):
    """A batch of whole episodes, time axis T1 = T + 1 (the last slot holds the bootstrap step).
    `check_batch` validates every field against this layout (`BATCH_LAYOUT`) and the config."""
    own: torch.Tensor          # [B, T1, N, d_own]
    oa: torch.Tensor           # [B, T1, N, Ka, d_oa]
    en: torch.Tensor           # [B, T1, N, Ke, d_en]
    state_ally: torch.Tensor   # [B, T1, N, d_sa]
    state_en: torch.Tensor     # [B, T1, Ke, d_se]
    actions: torch.Tensor      # [B, T1, N] long
    avail: torch.Tensor        # [B, T1, N, A] bool
    reward: torch.Tensor       # [B, T1] float
    terminated: torch.Tensor   # [B, T1] bool
    filled: torch.Tensor       # [B, T1] bool (real steps)


def masked_max(q: torch.Tensor, avail: torch.Tensor):
    """Max and argmax of q [.., A] over available actions avail [.., A]; (0, 0) where none is available."""
    qm = q.masked_fill(~avail, torch.finfo(q.dtype).min)
    val, arg = qm.max(-1)
    none = ~avail.any(-1)
    return val.masked_fill(none, 0.0), arg.masked_fill(none, 0)


def td_mask(filled, terminated, avail):
    """bool [B, T]: steps t with a TD term. Needs a real step t and either a true end at t or a
    stored next step with at least one available action (ODIS files store no observation after a
    timeout; such a transition has no bootstrap and is left out rather than bootstrapped from zeros)."""
    has_next = avail[:, 1:].flatten(2).any(-1)                                   # [B, T]
    return filled[:, :-1] & (terminated[:, :-1] | has_next)


def td_targets(reward, terminated, q_tot_next, gamma: float):
    """eq. (6): y_t = r_t + gamma (1 - terminated_t) max_a' Q_tot(tau_{t+1}, s_{t+1}, a'; target). All [B, T]."""
    return reward + gamma * (~terminated).to(reward.dtype) * q_tot_next


def bc_loss(q, actions, action_mask, step_mask, norm_mask=None):
    """Cross-entropy of softmax(Q_i) over allowed actions against the dataset action, summed over the
    (step, agent) rows of step_mask, divided by N x the steps of norm_mask (None: the paper's mean over
    the rows of step_mask). q [B, T, N, A], actions [B, T, N], action_mask [B, T, N, A] or None."""
    logits = q if action_mask is None else q.masked_fill(~action_mask, torch.finfo(q.dtype).min)
    nll = -logits.log_softmax(-1).gather(-1, actions[..., None]).squeeze(-1)    # [B, T, N]
    m = step_mask.to(q.dtype)
    n = m if norm_mask is None else norm_mask.to(q.dtype)
    return (nll * m[..., None]).sum() / (n.sum() * q.shape[2]).clamp(min=1.0)


def loss_inputs(batch: Batch, cfg: StairsConfig, generator=None, train: bool = True):
    """Validate the batch; return (lens [B] real steps, the dataset actions [B, T1, N] (0 where not
    real, as ODIS files store), the token-dropout keep mask [B, T1, N, K] when training, else None)."""
    check_batch(batch, cfg)
    B, T1, N = batch.actions.shape
    actions = batch.actions.masked_fill(~batch.filled[..., None], 0)
    keep = None
    if train and cfg.p_drop > 0:
        tied = actions - cfg.n_base_actions if cfg.entity_actions else torch.full_like(actions, -1)
        keep = token_keep_mask((B, T1, N), batch.oa.shape[-2], batch.en.shape[-2], cfg.p_drop,
                               tied.clamp(min=-1), generator, batch.own.device)
    return batch.filled.sum(1), actions, keep


def kept_actions(keep: torch.Tensor | None, cfg: StairsConfig, n_oa: int):
    """The actions whose token is present, [B, T1, N, A] bool (an entity removed by dropout has no
    action; base actions always stay), or None when nothing is removed."""
    kept_en = None if keep is None else keep[..., 1 + n_oa:]                    # [B, T1, N, Ke]
    if kept_en is None or not cfg.entity_actions or kept_en.shape[-1] == 0:
        return None
    base = torch.ones_like(kept_en[..., :1]).expand(*kept_en.shape[:-1], cfg.n_base_actions)
    return torch.cat([base, kept_en], -1)


@functools.cache
def _second_thread() -> concurrent.futures.ThreadPoolExecutor:
    return concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="stairs-target")


def passes(online, no_grad, overlap: bool):
    """(online(), no_grad() run without autograd). With `overlap` no_grad() runs on a second thread
    while online() runs (they are independent; the result is the same, bit for bit)."""
    no_grad = torch.no_grad()(no_grad)                                            # (no_grad is per thread)
    pending = _second_thread().submit(no_grad) if overlap else None
    out = online()
    return out, (no_grad() if pending is None else pending.result())


def td_term(mixer, target_mixer, batch: Batch, q_t, a_t, q_next, gamma: float):
    """TD loss: mean over the TD steps (`td_mask`) of (Q_tot(tau_t, s_t, a_t) - y_t)^2, y_t of eq. (6), from
    q_t [B, T, N, A], a_t [B, T, N] and the target's Q_i(tau_{t+1}, a'_i) [B, T, N] -> (td, terms)."""
    with torch.no_grad():
        q_tot_next = mix(target_mixer, q_next, batch.state_ally[:, 1:], batch.state_en[:, 1:])
        y = td_targets(batch.reward[:, :-1], batch.terminated[:, :-1], q_tot_next, gamma)
    q_taken = q_t.gather(-1, a_t[..., None]).squeeze(-1)                         # [B, T, N]
    q_tot = mix(mixer, q_taken, batch.state_ally[:, :-1], batch.state_en[:, :-1])  # [B, T]
    m_td = td_mask(batch.filled, batch.terminated, batch.avail).to(q_t.dtype)
    td_err = (q_tot - y) * m_td
    td = (td_err ** 2).sum() / m_td.sum().clamp(min=1.0)
    return td, dict(q_tot=q_tot, y=y, m_td=m_td, td_err=td_err)


def conservative_term(mixer, q_t, batch: Batch, q_tot):
    """UPDeT-m's regulariser: mean over real steps of Q_tot(s, argmax_a Q) - Q_tot(s, a_data)."""
    _, a_greedy = masked_max(q_t, batch.avail[:, :-1])
    q_greedy = q_t.gather(-1, a_greedy[..., None]).squeeze(-1)                   # [B, T, N]
    gap = mix(mixer, q_greedy, batch.state_ally[:, :-1], batch.state_en[:, :-1]) - q_tot
    fm = batch.filled[:, :-1].to(q_t.dtype)
    return (gap * fm).sum() / fm.sum().clamp(min=1.0)


def total_loss(td, reg, lam: float, terms: dict):
    """(td + lam * reg, detached diagnostics)."""
    loss, m_td = td + lam * reg, terms["m_td"]
    n_td = m_td.sum().clamp(min=1.0)
    return loss, {"loss": loss.detach(), "td": td.detach(), "reg": reg.detach(),
                  "td_error_abs": terms["td_err"].detach().abs().sum() / n_td,
                  "q_taken": (terms["q_tot"].detach() * m_td).sum() / n_td,
                  "target": (terms["y"] * m_td).sum() / n_td}


def stairs_loss(agent, mixer, target_agent, target_mixer, batch: Batch,
                generator: torch.Generator | None = None, train: bool = True, precision: str = "fp32",
                overlap: bool = False):
    """The STAIRS-Former objective, eq. (7): TD against the target networks + lambda * BC (or the
    UPDeT-m conservative term). Returns (loss, info) where info holds detached diagnostics.

    Passes: one online unroll with token dropout (with gradient) and one target unroll without
    autograd (`overlap`: on a second thread, see `passes`). `precision` is the agents' compute
    precision (`unroll`); mixers, targets and loss terms are in the model's dtype."""
    cfg = agent.cfg
    check_paper(cfg, "loss", "stairs_loss")
    lens, actions, keep = loss_inputs(batch, cfg, generator, train)
    n_next = (lens + 1).clamp(max=actions.shape[1])
    q, q_tgt = passes(lambda: unroll(agent, batch.own, batch.oa, batch.en, lens, keep, precision),  # [B, T1, N, A]
                      lambda: unroll(target_agent, batch.own, batch.oa, batch.en, n_next, None, precision), overlap)
    with torch.no_grad():
        q_next, _ = masked_max(q_tgt[:, 1:], batch.avail[:, 1:])                 # max_a' Q_i(tau_{t+1}, a'): [B, T, N]
    q_t, a_t = q[:, :-1], actions[:, :-1]                                        # [B, T, N, A], [B, T, N]
    td, terms = td_term(mixer, target_mixer, batch, q_t, a_t, q_next, cfg.gamma)
    if cfg.regulariser == "bc":
        kept = kept_actions(keep, cfg, batch.oa.shape[-2])
        amask = batch.avail[:, :-1] if kept is None else batch.avail[:, :-1] & kept[:, :-1]
        reg = bc_loss(q_t, a_t, amask, batch.filled[:, :-1])
    else:
        reg = conservative_term(mixer, q_t, batch, terms["q_tot"])
    return total_loss(td, reg, cfg.lam, terms)


def count_parameters(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


# ----------------------------------------------------------------------------------------------
# Validation: every check of this module, each a ValueError naming the problem and the valid choices


def need(cond: bool, msg: str):
    if not cond:
        raise ValueError(msg)


def check_config(c: StairsConfig, entities: bool = True):
    """The fields of StairsConfig; `entities=False` (the continuous model) allows d_en = n_base_actions = 0."""
    for name in ("d_own", "d_oa", "d_en", "n_base_actions", "embed_dim", "n_heads", "ffn_mult"):
        least = 0 if name in ("d_en", "n_base_actions") and not entities else 1
        need(isinstance(getattr(c, name), int) and getattr(c, name) >= least,
             f"{name} must be an integer >= {least}, got {getattr(c, name)!r}")
    need(c.embed_dim % c.n_heads == 0, f"embed_dim ({c.embed_dim}) must be divisible by n_heads ({c.n_heads})")
    need(len(c.nu) >= 1 and all(isinstance(v, int) and v >= 1 for v in c.nu),
         f"nu must be a non-empty tuple of integers >= 1 (recursions per layer), got {c.nu!r}")
    need(isinstance(c.T_H, int) and c.T_H >= 1, f"T_H must be an integer >= 1, got {c.T_H!r}")
    need(0.0 <= c.p_drop < 1.0, f"p_drop must be in [0, 1), got {c.p_drop!r}")
    need(c.tau > 0, f"tau (attention temperature) must be > 0, got {c.tau!r}")
    need(0.0 <= c.gamma <= 1.0, f"gamma must be in [0, 1], got {c.gamma!r}")
    need(c.regulariser in ("bc", "conservative"), f"regulariser must be 'bc' or 'conservative', got {c.regulariser!r}")
    for name in ("mixer_heads", "mixer_dim"):
        need(isinstance(getattr(c, name), int) and getattr(c, name) >= 1,
             f"{name} must be an integer >= 1, got {getattr(c, name)!r}")
    need(0.0 <= c.lam < math.inf, f"lam (the regulariser's weight) must be a finite number >= 0, got {c.lam!r}")
    need(0.0 < c.lr < math.inf, f"lr must be a finite number > 0, got {c.lr!r}")


def check_paper(cfg: StairsConfig, part: str, what: str):
    """`what` implements the paper's `part` ("agent", "mixer", "loss") only: a config whose fields
    change that part (`StairsConfig.changes`) is refused, not ignored."""
    other = cfg.changes(part)
    need(not other, f"{what} is the paper's {part}; {', '.join(other)} changes it: build it with "
         f"{type(cfg).__module__}'s own classes")


def check_tokens(c: StairsConfig, own, oa, en):
    """Ranks and feature sizes of the raw tokens of `StairsAgent.embed`, and their shared leading dims."""
    for name, x, rank_extra, d in (("own", own, 0, c.d_own), ("oa", oa, 1, c.d_oa), ("en", en, 1, c.d_en)):
        want = "[..., d_own]" if name == "own" else f"[..., K{'a' if name == 'oa' else 'e'}, d_{name}]"
        need(x.dim() >= 2 + rank_extra and x.shape[-1] == d,
             f"{name} must have shape {want} with d_{name}={d}, got {tuple(x.shape)}")
    need(own.shape[:-1] == oa.shape[:-2] == en.shape[:-2],
         f"leading dims differ: own {tuple(own.shape)}, oa {tuple(oa.shape)}, en {tuple(en.shape)}")


def check_rank(own: torch.Tensor, rank: int, want: str):
    need(own.dim() == rank, f"own must have shape {want}, got {tuple(own.shape)}")


def check_steps(n_steps: torch.Tensor, B: int, T1: int):
    if n_steps.shape != (B,) or int(n_steps.max()) > T1 or int(n_steps.min()) < 0:
        raise ValueError(f"n_steps must be [B={B}] with values in [0, T1={T1}], got {n_steps.tolist()}")


def check_state_sizes(cfg: StairsConfig, mixer: str):
    need(cfg.d_state_ally >= 1 and cfg.d_state_en >= 1,
         f"{mixer} needs d_state_ally >= 1 and d_state_en >= 1 in the config")


# field -> (dims, dtype kind) of a Batch; B, T1, N, Ka, Ke are fixed by the first field that has them
BATCH_LAYOUT = {
    "own": (("B", "T1", "N", "d_own"), "float"), "oa": (("B", "T1", "N", "Ka", "d_oa"), "float"),
    "en": (("B", "T1", "N", "Ke", "d_en"), "float"), "state_ally": (("B", "T1", "N", "d_sa"), "float"),
    "state_en": (("B", "T1", "Ke", "d_se"), "float"), "actions": (("B", "T1", "N"), "long"),
    "avail": (("B", "T1", "N", "A"), "bool"), "reward": (("B", "T1"), "float"),
    "terminated": (("B", "T1"), "bool"), "filled": (("B", "T1"), "bool"),
}


def check_fields(batch: NamedTuple, layout: dict, sizes: dict, notes: dict | None = None) -> dict:
    """Every field a tensor of its layout's rank (field -> (dims, dtype kind)) whose named dims agree
    with `sizes` and with each other (the first field with a dim fixes it), and of its dtype kind; else
    "<Type>.<field> must have ..." with the expected and the given shape or dtype, and notes[dim] for
    each dim the field has. Returns the sizes found."""
    kind_name = type(batch).__name__
    for name, (dims, kind) in layout.items():
        x = getattr(batch, name)
        need(isinstance(x, torch.Tensor), f"{kind_name}.{name} must be a torch.Tensor, got {type(x).__name__}")
        if x.dim() == len(dims):
            for d, n in zip(dims, x.shape):
                sizes.setdefault(d, n)
        if x.dim() != len(dims) or any(sizes[d] != n for d, n in zip(dims, x.shape)):
            want = ", ".join(f"{d}={sizes[d]}" if d in sizes else d for d in dims)
            note = "".join((notes or {}).get(d, "") for d in dims)
            raise ValueError(f"{kind_name}.{name} must have shape [{want}]{note}, got {tuple(x.shape)}")
        ok = {"float": x.is_floating_point(), "long": x.dtype == torch.long, "bool": x.dtype == torch.bool}[kind]
        want = {"float": "a floating-point dtype", "long": "dtype torch.long", "bool": "dtype torch.bool"}[kind]
        need(ok, f"{kind_name}.{name} must have {want}, got {x.dtype}")
    return sizes


def check_batch(batch: Batch, cfg: StairsConfig):
    """`check_fields` over BATCH_LAYOUT (B, T1, N shared; Ka, Ke; d_* from cfg; A = n_base_actions
    [+ Ke]), and every action in [0, A) on real steps. Shapes and dtypes only (it runs at every update)."""
    sizes = {"d_own": cfg.d_own, "d_oa": cfg.d_oa, "d_en": cfg.d_en}
    sizes.update({k: d for k, d in (("d_sa", cfg.d_state_ally), ("d_se", cfg.d_state_en)) if d >= 1})
    # (en is checked before avail)
    Ke = batch.en.shape[-2] if isinstance(batch.en, torch.Tensor) and batch.en.dim() >= 2 else 0
    A = sizes["A"] = cfg.n_base_actions + (Ke if cfg.entity_actions else 0)
    check_fields(batch, BATCH_LAYOUT, sizes,
                 {"A": f" (A = n_base_actions + Ke = {cfg.n_base_actions} + {Ke})" if cfg.entity_actions else ""})
    real = batch.actions[batch.filled]
    if real.numel() and (int(real.min()) < 0 or int(real.max()) >= A):
        raise ValueError(f"actions must be in [0, {A}) on real steps, got range [{int(real.min())}, {int(real.max())}]")
