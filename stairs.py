"""STAIRS-Former: the model, the mixers and the TD + BC loss, in one importable file.

Reference implementation of "STAIRS-Former: Spatio-Temporal Attention with Interleaved Recursive
Structure Transformer for Offline Multi-task Multi-agent RL" (ICLR 2026). Equations are cited as
in `paper/stairs-former.tex`: eq. (2) entity embeddings, eq. (3) recursive spatial update, eq. (4)
hierarchical temporal update, eq. (5) dual FFN, §3.3 token dropout, §3.4 Qatten + TD3+BC loss.
Only torch and the standard library are imported; there is no I/O in this module.

Legend of tensor dimensions (used in every shape comment)
    B   episodes in a batch               T1  time steps stored per episode (T real + 1 bootstrap)
    N   agents                            R   rows processed together = active episodes x N
    Ka  other-agent tokens (usually N-1)  Ke  environment-entity tokens (enemies / landmarks)
    K   entity tokens = 1 + Ka + Ke       L   sequence length = K + number of history tokens (2, or 1)
    D   embed dim (64)                    H   attention heads; Dh = D / H
    A   actions = n_base_actions + Ke (entity actions) or n_base_actions
    d_own, d_oa, d_en                     raw feature sizes of the three token types
    d_sa, d_se                            raw feature sizes of ally / enemy state entities (mixer)

Configurations (`make_config(algo, public_code=False, **sizes)`)
    "stairs"       the paper (Appendix Table "Hyper-parameters"): D=64, 1 head, M=2, nu=(2,1),
                   T_H=3, p_drop=0.1, tau=1, lambda=1, gamma=0.99, Adam 5e-4.
    Table 4 ablations: "wo_temporal" (no h_H token, no GRU: one history token as in UPDeT),
                   "wo_spatial" (M=1, nu=(1,)), "wo_dropout" (p_drop=0), "wo_st" (both),
                   "wo_std" (all three = UPDeT-like transformer with the STAIRS loss),
                   "wo_dual_ffn" (one shared FFN for entity and history tokens, eq. 5 off).
    "updet-m"      the UPDeT-m baseline: one transformer layer, single history token read back
                   from the output, shared FFN, no token dropout, Qatten mixer, and the public
                   code's conservative loss 5 * [Q_tot(s, argmax a) - Q_tot(s, a_data)] instead of BC.

Where the authors' public code differs from the paper (SPEC-NOTES §2); each is a named option,
all switched on together by `public_code=True`, or one at a time from `PUBLIC_CODE`:
    (a) `one_step_grad`: the first recursion of layer 1 runs under no_grad (HRM-style one-step
        gradient), and `out_proj` adds a Linear(D, D) before the Q head.          [eq. 3, f_O]
    (b) `T_H = 5` (the shipped `high_step`) instead of 3.                            [eq. 4]
    (c) `gru_before_spatial`: the GRU runs before the spatial pass on h_L_{t-1} and its output is
        the h_H token of the same step; it also fires at t = 0 (on zeros).           [eq. 4]
    (d) `dropout_mode="attn_mask"`: a dropped token is masked as key *and* query (keep_i*keep_j,
        large negative fill, so its own row attends uniformly) and its entity action stays in the
        action set; the paper's "remove" drops the token as if it were absent.      [§3.3]
    (e) `bc_masked=False`: the BC cross-entropy is not masked to available actions; and
        `bc_padded=True`: nor to real steps. The public code sums the cross-entropy over every row
        [B, T1, N] of the padded batch - the real steps, the bootstrap slot and the zero padding
        after it, the last two with their stored action 0 - and divides the sum by N times the
        steps of its TD mask (the real steps plus the bootstrap slot of an episode that did not
        terminate). The extra rows pass gradient: they pull Q_i(., 0) up on the bootstrap
        observation and on all-zero inputs (with the episode's histories carried on), which
        changes the network, not only the scale. In batches of 32 episodes of the real 3m medium
        file they are 42% of the rows, and there are on average 1.86 rows per unit of the
        divisor (a mean over real rows has 1). With `bc_padded` the online unroll runs over every
        slot and is fed zeros after the bootstrap slot, as the ODIS files store there (so only
        the number of padded slots matters, not what a Batch holds in them). Default (paper):
        the mean over real (step, agent) rows.                                       [§3.4]
    (f) `mixer="mt_qattn"`: ODIS's mixer (`MTQattnMixer`, a QMIX hypernetwork conditioned on
        attention over state-entity embeddings) instead of the paper's Qatten.       [§3.4]
    (g) 30,000 updates in total across the training tasks (10,000 per task) - a trainer option.
    `double_q`: the public code takes the TD target's argmax from a no-dropout online pass
        (double Q); the paper writes a plain max over the target network.            [§3.4]

Continuous control: MaMuJoCo HalfCheetah with TD3+BC (appendix "MaMuJoCo"; `make_td3bc_config`)
The appendix says only: joints are tokens of (qpos, qvel), "the first tokens up to the number of
joints assigned to the agent are treated as the agent's own observations and the remaining tokens
correspond to observations of other agents", TD3+BC (Fujimoto & Gu 2021), "the same hyper-parameters
as SMAC". The project's reading (Ko, Kx: own / other joint tokens of an agent, padded per batch):
    tokens   one per joint, (qpos, qvel); an agent's own tokens are its own joints (k_own >= 1, the
             discrete model has one), the others the joints it observes (agent_obsk = 1), then the
             history tokens. W_own embeds own joints, W_oa the others (eq. 2); the trunk (Spatial-
             Former, recursion, dual FFN, T_H-periodic GRU) and token dropout are the discrete
             model's code (`SpatioTemporal`, `token_keep_mask(n_own=Ko)`); dropout never drops an
             own joint (the action heads live there), as the discrete model never drops its own token.
    actor    `JointNet`: a_j = tanh(Linear(D, 1)) of own token j's final embedding, one per own joint.
    critic   a second JointNet whose own tokens carry the joint's action, (qpos, qvel, a_j);
             Q_i = Linear(D, 1) of the mean of the own-joint outputs (not of h_L: the actions enter
             through the own tokens, whose outputs are the most direct path from a_j to Q_i; the
             mean keeps Q_i's scale independent of the joint count, and it is the same per-token
             head as the actor's). Its histories are built from the dataset's actions; Q(tau_t, a')
             of another action (the policy's, the smoothed target's) is evaluated on the same history
             (`unroll_tokens(alt=...)`). Twin critics (TD3), each with its own mixer.
    Q_tot    the Qatten mixer of the discrete model over {Q_i} with the state's joint entities
             (monotone, same code): the reading taken is FACMAC-style mixing of per-agent critics,
             as in the discrete model, rather than one centralised critic of the joint action.
    losses   `critic_loss`: sum over the twins of the TD error of Q_tot against
             y = r + gamma (1 - d) min_k Q_tot^k'(s', tau', clip(pi'(tau') + clip(N(0, 0.2^2), +-0.5), +-1));
             `actor_loss`: -lambda mean Q_tot^1(s, pi(tau)) + mean (pi(tau) - a)^2, lambda = alpha /
             mean |Q_tot^1| detached, alpha = 2.5 (TD3+BC; the floor 1e-6 on mean |Q| is ours); the
             critic and mixer receive no gradient from it (`frozen`). `td3bc_update`: the actor and
             the targets every policy_delay = 2 critic updates.
    targets  target actor, critics and mixers. `target_update="polyak"` (TD3, tau = 0.005 at every
             actor update; default) or "hard" (the SMAC model's copy every target_interval updates).
    configs  "stairs", the Table-4 ablations and "updet-bc" (UPDeT + TD3+BC, the appendix's baseline:
             UPDeT-m's architecture, TD3+BC's loss). The public code's options (a)-(f) have no
             MaMuJoCo counterpart there and are not offered.

Why the BC term is a cross-entropy: the paper writes the regulariser as -lambda/N sum_i Q_i(a_i).
That term is unbounded below for a Q-network (adding a constant to every Q_i(.) lowers the loss
forever, only the TD term pushes back), so it is not well-posed on its own; TD3+BC for discrete
actions is usually written, and the public code implements it, as the cross-entropy of
softmax(Q_i) against the dataset action, which is bounded and shift-invariant. That is used here.
"""
from __future__ import annotations

import concurrent.futures
import contextlib
import copy
import functools
import math
from dataclasses import dataclass
from typing import NamedTuple

import torch
import torch.nn as nn
import torch.nn.functional as F

# The public code's departures from the paper (module docstring, SPEC-NOTES §2), one entry each, so
# that each can be switched on alone (`sweep.py --public-option`); `public_code=True` takes them all.
PUBLIC_CODE = {
    "a": dict(one_step_grad=True, out_proj=True),
    "b": dict(T_H=5),
    "c": dict(gru_before_spatial=True),
    "d": dict(dropout_mode="attn_mask"),
    "e": dict(bc_masked=False, bc_padded=True),
    "f": dict(mixer="mt_qattn"),
    "double_q": dict(double_q=True),
}
ALGOS = ("stairs", "wo_temporal", "wo_spatial", "wo_dropout", "wo_st", "wo_std", "wo_dual_ffn", "updet-m")
# the configurations of `make_config` (Table 4 ablations, UPDeT-m) and of `make_td3bc_config` (UPDeT + TD3+BC)
ABLATIONS = {
    "stairs": {},
    "wo_temporal": dict(temporal=False),
    "wo_spatial": dict(nu=(1,)),
    "wo_dropout": dict(p_drop=0.0),
    "wo_st": dict(temporal=False, nu=(1,)),
    "wo_std": dict(temporal=False, nu=(1,), p_drop=0.0),
    "wo_dual_ffn": dict(dual_ffn=False),
    "updet-m": dict(temporal=False, nu=(1,), p_drop=0.0, dual_ffn=False, regulariser="conservative", lam=5.0),
    "updet-bc": dict(temporal=False, nu=(1,), p_drop=0.0, dual_ffn=False),
}
TD3BC_ALGOS = ALGOS[:-1] + ("updet-bc",)
ALL_ALGOS = tuple(dict.fromkeys(ALGOS + TD3BC_ALGOS))   # every --algo: STAIRS, ablations, baselines
ACTION_SPACES = ("discrete", "continuous")
MIXERS = ("qatten", "mt_qattn")
JOINT_FEATURES = 2                          # a MaMuJoCo joint token: (qpos, qvel)
MASKED = torch.finfo(torch.bfloat16).min   # attention-bias fill of a masked pair (see attention_bias)


@dataclass(frozen=True)
class StairsConfig:
    """Everything that defines a model and its loss. Defaults are the paper's (Appendix table)."""
    # -- task-set sizes (feature sizes of tokens and state entities; identical across a task set)
    d_own: int
    d_oa: int
    d_en: int
    n_base_actions: int            # actions read from the own token (moves, stop, no-op)
    entity_actions: bool = True    # action n_base + j acts on entity token j (UPDeT head)
    d_state_ally: int = 0          # mixer inputs; 0 = no mixer needed (model-only use)
    d_state_en: int = 0
    # -- Spatial-Former (eq. 3, 5)
    embed_dim: int = 64
    n_heads: int = 1
    ffn_mult: int = 4              # FFN hidden = ffn_mult * embed_dim
    nu: tuple[int, ...] = (2, 1)   # recursions per layer; M = len(nu)
    dual_ffn: bool = True          # eq. 5: disjoint FFN_obs / FFN_his
    tau: float = 1.0               # attention temperature (Appendix "Attention Sharpening")
    # -- temporal module (eq. 4)
    temporal: bool = True          # False: no h_H token and no GRU (w/o Temporal, UPDeT)
    T_H: int = 3
    # -- token dropout (§3.3)
    p_drop: float = 0.1
    dropout_mode: str = "remove"   # "remove" (paper) | "attn_mask" (public code, d)
    # -- mixer (§3.4): "qatten" (paper) | "mt_qattn" (public code, f)
    mixer: str = "qatten"
    mixer_heads: int = 4           # Qatten heads
    mixer_dim: int = 32            # mixing embed dim of both mixers (Qatten; QMIX hidden layer)
    mixer_entity_dim: int = 64     # mt_qattn: state-entity embedding
    mixer_attn_dim: int = 8        # mt_qattn: attention query / key size
    hypernet_dim: int = 64         # mt_qattn: hidden size of the two-layer hypernetworks
    # -- loss (§3.4)
    gamma: float = 0.99
    lam: float = 1.0               # weight of the regulariser (BC; 5 for the conservative term)
    regulariser: str = "bc"        # "bc" (paper) | "conservative" (UPDeT-m)
    bc_masked: bool = True         # (e) mask unavailable actions out of the BC softmax
    bc_padded: bool = False        # (e) BC over every slot of the padded batch, as the public code
    double_q: bool = False         # argmax from a no-dropout online pass
    lr: float = 5e-4
    # -- public-code architecture options (a), (c)
    one_step_grad: bool = False
    out_proj: bool = False
    gru_before_spatial: bool = False
    # -- continuous control (MaMuJoCo appendix + TD3+BC; `make_td3bc_config`, module docstring)
    action_space: str = "discrete"  # "discrete" (Q-network: SMAC, CN) | "continuous" (actor-critic: MaMuJoCo)
    alpha: float = 2.5             # TD3+BC: lambda = alpha / mean |Q_tot|
    policy_noise: float = 0.2      # target policy smoothing: std of the noise on the target action ...
    noise_clip: float = 0.5        # ... clipped to [-noise_clip, noise_clip]
    policy_delay: int = 2          # one actor (and target) update every policy_delay critic updates
    target_update: str = "polyak"  # "polyak" (TD3: target <- polyak * online + (1 - polyak) * target)
    polyak: float = 0.005          #   | "hard" (the SMAC model's copy every target_interval critic updates)
    target_interval: int = 80

    def __post_init__(self):
        def need(cond, msg):
            if not cond:
                raise ValueError(msg)
        need(self.action_space in ACTION_SPACES,
             f"action_space must be one of {', '.join(ACTION_SPACES)}, got {self.action_space!r}")
        low = 0 if self.action_space == "continuous" else 1                  # no entities / base actions there
        for name in ("d_own", "d_oa", "d_en", "n_base_actions", "embed_dim", "n_heads", "ffn_mult"):
            least = low if name in ("d_en", "n_base_actions") else 1
            need(isinstance(getattr(self, name), int) and getattr(self, name) >= least,
                 f"{name} must be an integer >= {least}, got {getattr(self, name)!r}")
        need(isinstance(self.policy_delay, int) and self.policy_delay >= 1,
             f"policy_delay must be an integer >= 1, got {self.policy_delay!r}")
        need(self.target_update in ("polyak", "hard"),
             f"target_update must be 'polyak' or 'hard', got {self.target_update!r}")
        need(0.0 < self.polyak <= 1.0, f"polyak must be in (0, 1], got {self.polyak!r}")
        need(self.policy_noise >= 0 and self.noise_clip >= 0,
             f"policy_noise and noise_clip must be >= 0, got {self.policy_noise!r}, {self.noise_clip!r}")
        need(self.action_space == "discrete" or self.regulariser == "bc",
             "the continuous model's regulariser is TD3+BC's (regulariser='bc'); 'conservative' is discrete only")
        need(self.embed_dim % self.n_heads == 0,
             f"embed_dim ({self.embed_dim}) must be divisible by n_heads ({self.n_heads})")
        need(len(self.nu) >= 1 and all(isinstance(v, int) and v >= 1 for v in self.nu),
             f"nu must be a non-empty tuple of integers >= 1 (recursions per layer), got {self.nu!r}")
        need(isinstance(self.T_H, int) and self.T_H >= 1, f"T_H must be an integer >= 1, got {self.T_H!r}")
        need(0.0 <= self.p_drop < 1.0, f"p_drop must be in [0, 1), got {self.p_drop!r}")
        need(self.tau > 0, f"tau (attention temperature) must be > 0, got {self.tau!r}")
        need(0.0 <= self.gamma <= 1.0, f"gamma must be in [0, 1], got {self.gamma!r}")
        need(self.dropout_mode in ("remove", "attn_mask"),
             f"dropout_mode must be 'remove' or 'attn_mask', got {self.dropout_mode!r}")
        need(self.regulariser in ("bc", "conservative"),
             f"regulariser must be 'bc' or 'conservative', got {self.regulariser!r}")
        need(self.mixer in MIXERS, f"mixer must be one of {', '.join(MIXERS)}, got {self.mixer!r}")
        need(not (self.bc_padded and self.bc_masked),
             "bc_padded=True counts padded rows, which have no available action: it needs bc_masked=False "
             "(the public code masks neither)")

    @property
    def n_his(self) -> int:
        """Number of history tokens: 2 (h_L, h_H) or 1 (h_L only, w/o Temporal / UPDeT)."""
        return 2 if self.temporal else 1


def make_config(algo: str = "stairs", public_code: bool = False, **kw) -> StairsConfig:
    """The paper's configuration, a Table-4 ablation or UPDeT-m; `public_code` applies SPEC-NOTES §2 (a)-(f).

    `kw` gives the task-set sizes (d_own, d_oa, d_en, n_base_actions, ...) and any override.
    """
    if algo not in ALGOS:
        raise ValueError(f"unknown algo {algo!r}; valid: {', '.join(ALGOS)}")
    ablate = ABLATIONS[algo]
    public = {k: v for option in PUBLIC_CODE.values() for k, v in option.items()} if public_code else {}
    return StairsConfig(**{**public, **ablate, **kw})


def make_td3bc_config(algo: str = "stairs", **kw) -> StairsConfig:
    """The continuous-control model of the MaMuJoCo appendix: joint tokens (qpos, qvel), actor-critic
    TD3+BC, the SMAC hyper-parameters (the appendix: "the same as those used in SMAC"). `algo` is
    STAIRS, a Table-4 ablation or "updet-bc" (UPDeT + TD3+BC, the appendix's baseline: UPDeT-m's
    architecture with TD3+BC's loss). `kw`: the task-set sizes (d_state_ally, d_state_en) and overrides."""
    if algo not in TD3BC_ALGOS:
        raise ValueError(f"unknown continuous-control algo {algo!r}; valid: {', '.join(TD3BC_ALGOS)}")
    base = dict(action_space="continuous", d_own=JOINT_FEATURES, d_oa=JOINT_FEATURES, d_en=0,
                n_base_actions=0, entity_actions=False)
    return StairsConfig(**{**base, **ABLATIONS[algo], **kw})


# ----------------------------------------------------------------------------------------------
# Spatial-Former layer f(.; theta_l): attention + dual FFN (eq. 3, 5)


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
        """z [R, L, D]; bias [R, 1, L, L] or [R, 1, 1, L] additive attention bias (or None).

        softmax(q k^T / (tau sqrt(Dh)) + bias) v is torch's fused scaled_dot_product_attention (about
        2x faster than bmm + softmax + bmm on these tiny sequences, forward + backward); `want_attn`
        computes the same thing explicitly to return the weights (attention pictures; a test checks
        that both paths agree)."""
        R, L, D = z.shape
        H = self.H
        q, k, v = self.qkv(z).view(R, L, 3, H, D // H).transpose(1, 3).unbind(2)      # [R, H, 3, L, Dh] -> 3 x [R, H, L, Dh]
        mask = None if bias is None else bias.to(q.dtype)
        if mask is not None and mask.shape[-2] > 1:
            # A pair bias ("attn_mask", public code (d)) masks every key of a dropped token's row. The
            # public code's masked_fill(-1e9) makes such a row uniform over all L tokens, with no gradient
            # to q or k; a zero query on an unmasked row is exactly that. Left fully masked, the fused
            # kernel's backward is wrong there (torch 2.13 CPU: gradient norms near 1e8 in training).
            empty = (mask < 0).all(-1, keepdim=True)                                    # [R, 1, L, 1] fully masked rows
            mask, q = mask.masked_fill(empty, 0.0), q.masked_fill(empty, 0.0)
        attn = None
        if want_attn:
            scores = (q @ k.transpose(-1, -2)) * self.scale                             # [R, H, L, L]
            attn = (scores if mask is None else scores + mask).softmax(-1)              # [R, H, L, L]
            y = attn @ v                                                                # [R, H, L, Dh]
        else:
            y = F.scaled_dot_product_attention(q, k, v, attn_mask=mask, scale=self.scale)  # [R, H, L, Dh]
        y = y.transpose(1, 2).reshape(R, L, D)                                          # [R, H, L, Dh] -> [R, L, D]
        x = self.ln1(z + self.proj(y))
        if self.ffn_his is None:
            f = self.ffn_obs(x)
        else:  # eq. (5): entity tokens and history tokens through disjoint FFNs
            f = torch.cat([self.ffn_obs(x[:, :-self.n_his]), self.ffn_his(x[:, -self.n_his:])], 1)
        return self.ln2(x + f), attn


# ----------------------------------------------------------------------------------------------
# Token dropout (§3.3) as a pure function


def token_keep_mask(shape: tuple[int, ...], n_oa: int, n_en: int, p: float,
                    target_entity: torch.Tensor | None = None,
                    generator: torch.Generator | None = None, device=None, n_own: int = 1) -> torch.Tensor:
    """Sample which entity tokens are kept; bool [*shape, K] over [own_1..n_own, oa_1..Ka, en_1..Ke].

    Each oa/en token is dropped independently with probability p, except (1) the own token(s) (one in
    the discrete model; JointNet's own joints, where its action heads live) and (3) the entity token
    tied to the dataset action (`target_entity` [*shape] long, the index j of the acted-on entity or
    -1). (2) History tokens are not part of this mask: they are never dropped.
    """
    if not 0.0 <= p < 1.0:
        raise ValueError(f"p must be in [0, 1), got {p!r}")
    K = n_own + n_oa + n_en
    keep = torch.rand(*shape, K, generator=generator, device=device) >= p     # [*shape, K]
    keep[..., :n_own] = True                                                    # (1) own token(s)
    if target_entity is not None and n_en > 0:
        if target_entity.shape != tuple(shape):
            raise ValueError(f"target_entity must have shape {tuple(shape)}, got {tuple(target_entity.shape)}")
        tied = F.one_hot((target_entity + 1).clamp(0, n_en), n_en + 1)[..., 1:].bool()  # [*shape, Ke]
        keep[..., n_own + n_oa:] |= tied                                        # (3) dataset-action entity
    return keep


def attention_bias(keep: torch.Tensor, n_his: int, mode: str = "remove") -> torch.Tensor:
    """Additive attention bias from a keep mask over entity tokens, keep [R, K] bool.

    "remove" (paper): a dropped token is absent as a key -> bias [R, 1, 1, L], min-float where dropped.
    "attn_mask" (public code, d): pair (i, j) masked unless keep_i * keep_j -> bias [R, 1, L, L], so a
    dropped token's own row attends uniformly. History tokens are always kept (§3.3 (2)).
    The fill is `MASKED`, the bfloat16 minimum: finite in bf16, fp32 and fp64 alike and far beyond
    any score, so a fully masked row stays uniform (not NaN) under bf16 autocast too.
    """
    R = keep.shape[0]
    keep_all = torch.cat([keep, keep.new_ones(R, n_his)], 1)                   # [R, L]
    if mode == "remove":
        zero = torch.zeros(R, 1, 1, keep_all.shape[1], device=keep.device)
        return zero.masked_fill(~keep_all[:, None, None, :], MASKED)
    pair = keep_all[:, :, None] & keep_all[:, None, :]                          # [R, L, L]
    zero = torch.zeros(R, 1, *pair.shape[1:], device=keep.device)
    return zero.masked_fill(~pair[:, None], MASKED)


# ----------------------------------------------------------------------------------------------
# The local Q-network


class AgentOut(NamedTuple):
    q: torch.Tensor                # [R, A]
    h_L: torch.Tensor              # [R, D]
    h_H: torch.Tensor | None       # [R, D] (None without the temporal module)
    attn: list | None              # per layer application: [R, H, L, L]


class SpatioTemporal(nn.Module):
    """The trunk every STAIRS network shares: the Spatial-Former layers theta_1..theta_M with their
    recursions (eq. 3) and dual FFN (eq. 5), the temporal module g(.; psi) (eq. 4) and the public
    code's out_proj (a). Subclasses give the token embeddings of eq. (2) (`embed`, created first so
    that weights are drawn in the same order as before this split) and the output head (`step`):
    StairsAgent (discrete Q-values, SMAC / CN) and JointNet (one output per own joint, MaMuJoCo)."""

    def __init__(self, cfg: StairsConfig, embeddings: dict[str, nn.Module]):
        super().__init__()
        self.cfg, D = cfg, cfg.embed_dim
        for name, module in embeddings.items():                           # eq. (2)
            setattr(self, name, module)
        self.layers = nn.ModuleList(SpatialLayer(cfg) for _ in cfg.nu)   # theta_1..theta_M
        self.gru = nn.GRUCell(D, D) if cfg.temporal else None             # g(.; psi), eq. (4)
        self.out_proj = nn.Linear(D, D) if cfg.out_proj else None         # public code (a)

    @property
    def dtype(self) -> torch.dtype:
        return self.layers[0].qkv.weight.dtype

    def initial_history(self, R: int, device=None):
        D = self.cfg.embed_dim
        z = torch.zeros(R, D, device=device, dtype=self.dtype)                # the model's dtype
        return z, (z if self.cfg.temporal else None)

    def encode(self, e: torch.Tensor, h_L, h_H, t: int, bias: torch.Tensor | None = None,
               want_attn: bool = False):
        """One time step for R rows. e [R, K, D] embedded tokens (eq. 2), h_L/h_H [R, D] the histories
        of step t-1, bias the attention bias of `attention_bias` (token dropout or padding; None = all
        kept). Returns (out [R, L, D] the outputs read by the heads, h_L, h_H of step t, attns)."""
        c = self.cfg
        K = e.shape[1]
        if c.temporal and c.gru_before_spatial and t % c.T_H == 0:           # public code (c)
            h_H = self.gru(h_L, h_H)
        his = [h_L, h_H] if c.temporal else [h_L]
        z = torch.cat([e, torch.stack(his, 1)], 1)                             # z^0 = [e, h_L, h_H]: [R, L, D]
        attns = [] if want_attn else None
        for l, (layer, nu_l) in enumerate(zip(self.layers, c.nu)):
            z_prev = z
            for j in range(nu_l):                                              # eq. (3)
                x = z_prev if j == 0 else z_l + z_prev                         # z^l_0 = 0: z^l_0 + z^{l-1} = z^{l-1}
                if c.one_step_grad and l == 0 and j == 0 and nu_l > 1:         # public code (a)
                    with torch.no_grad():
                        z_l, a = layer(x, bias, want_attn)
                else:
                    z_l, a = layer(x, bias, want_attn)
                if want_attn:
                    attns.append(a)
            z = z_l                                                            # z^l = z^l_{nu_l}
        z_sp = z                                                               # [R, L, D]
        out = z_sp if self.out_proj is None else self.out_proj(z_sp)
        h_L = z_sp[:, K]                                                       # eq. (4): z_sp[-2] (or [-1])
        if c.temporal and not c.gru_before_spatial and t % c.T_H == 0:        # eq. (4)
            h_H = self.gru(h_L, h_H)
        return out, h_L, h_H, attns


class StairsAgent(SpatioTemporal):
    """Local Q-network Q(o^i_{0:t}, .): entity embeddings, Spatial-Former, temporal module, Q head."""

    def __init__(self, cfg: StairsConfig):
        D = cfg.embed_dim
        super().__init__(cfg, dict(W_own=nn.Linear(cfg.d_own, D), W_oa=nn.Linear(cfg.d_oa, D),
                                   W_en=nn.Linear(cfg.d_en, D)))  # eq. (2): one linear map per entity type
        self.q_base = nn.Linear(D, cfg.n_base_actions)                    # f_O on the own token
        self.q_entity = nn.Linear(D, 1) if cfg.entity_actions else None   # f_O on entity token j

    def n_actions(self, n_en: int) -> int:
        return self.cfg.n_base_actions + (n_en if self.cfg.entity_actions else 0)

    def embed(self, own, oa, en):
        """eq. (2). own [..., d_own], oa [..., Ka, d_oa], en [..., Ke, d_en] -> e [..., K, D]."""
        return torch.cat([self.W_own(own).unsqueeze(-2), self.W_oa(oa), self.W_en(en)], -2)

    def check_inputs(self, own, oa, en):
        """Raise a ValueError naming the argument when ranks or feature sizes are wrong."""
        c = self.cfg
        for name, x, rank_extra, d in (("own", own, 0, c.d_own), ("oa", oa, 1, c.d_oa), ("en", en, 1, c.d_en)):
            if x.dim() < 2 + rank_extra or x.shape[-1] != d:
                want = "[..., d_own]" if name == "own" else f"[..., K{'a' if name == 'oa' else 'e'}, d_{name}]"
                raise ValueError(f"{name} must have shape {want} with d_{name}={d}, got {tuple(x.shape)}")
        if own.shape[:-1] != oa.shape[:-2] or own.shape[:-1] != en.shape[:-2]:
            raise ValueError(f"leading dims differ: own {tuple(own.shape)}, oa {tuple(oa.shape)}, en {tuple(en.shape)}")

    def step(self, e: torch.Tensor, n_en: int, h_L, h_H, t: int, bias: torch.Tensor | None = None,
             want_attn: bool = False) -> AgentOut:
        """One time step for R rows (`SpatioTemporal.encode`); the last n_en of the K tokens of e are
        environment entities. Returns Q [R, A] and the histories of step t."""
        K = e.shape[1]
        out, h_L, h_H, attns = self.encode(e, h_L, h_H, t, bias, want_attn)
        q = self.q_base(out[:, 0])                                             # [R, n_base]
        if self.q_entity is not None and n_en > 0:
            q_en = self.q_entity(out[:, K - n_en:K]).squeeze(-1)               # [R, Ke]
            q = torch.cat([q, q_en], 1)                                        # [R, A]
        return AgentOut(q, h_L, h_H, attns)

    def forward(self, own, oa, en, h_L, h_H, t: int, keep=None, want_attn: bool = False) -> AgentOut:
        """One step from raw tokens: own [R, d_own], oa [R, Ka, d_oa], en [R, Ke, d_en] -> AgentOut."""
        if own.dim() != 2:
            raise ValueError(f"own must have shape [R, d_own] in forward (one step), got {tuple(own.shape)}")
        self.check_inputs(own, oa, en)
        bias = None if keep is None else attention_bias(keep, self.cfg.n_his, self.cfg.dropout_mode)
        return self.step(self.embed(own, oa, en), en.shape[-2], h_L, h_H, t, bias, want_attn)


PRECISIONS = ("fp32", "bf16")


def autocast(precision: str, device: torch.device):
    """The agent's compute precision: "fp32", or "bf16" = torch.autocast to bfloat16 (linear, matmul
    and attention in bf16: AMX tiles on recent x86 CPUs, tensor cores on CUDA; LayerNorm, softmax
    reductions and the GRU stay in fp32 as autocast decides)."""
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {', '.join(PRECISIONS)}, got {precision!r}")
    return torch.autocast(device.type, torch.bfloat16, enabled=precision == "bf16")


def unroll(agent: StairsAgent, own, oa, en, n_steps: torch.Tensor, keep: torch.Tensor | None = None,
           precision: str = "fp32"):
    """Q-values of whole episodes: the recurrence of eq. (4) over t = 0 .. n_steps[b]-1.

    own [B, T1, N, d_own], oa [B, T1, N, Ka, d_oa], en [B, T1, N, Ke, d_en], n_steps [B] long,
    keep [B, T1, N, K] bool (token dropout and/or padding of tokens; None = all kept).
    Returns Q [B, T1, N, A] in the model's dtype, zero where t >= n_steps[b] (`unroll_tokens`).
    """
    if own.dim() != 4:
        raise ValueError(f"own must have shape [B, T1, N, d_own] in unroll, got {tuple(own.shape)}")
    Ke = en.shape[-2]
    return unroll_tokens(agent, (own, oa, en), Ke, agent.n_actions(Ke), n_steps, keep, precision)[0]


def unroll_tokens(net: SpatioTemporal, tokens: tuple, n_head: int, n_out: int, n_steps: torch.Tensor,
                  keep: torch.Tensor | None = None, precision: str = "fp32", alt: tuple | None = None):
    """The outputs of `net.step` over whole episodes, any kind of STAIRS network (`unroll`, `joint_unroll`).

    tokens: the raw token tensors `net.embed` takes, each [B, T1, N, ...]; n_head is passed to
    `net.step` (the entity count of the discrete head, the own-joint count of JointNet) and n_out is
    the size of its output. keep [B, T1, N, K] bool as in `unroll`. `alt`: other token tensors of the
    same shapes, stepped alongside with the same histories, whose outputs are returned but whose
    histories are dropped: net(tau_t, x_alt) where tau_{t-1} was built from `tokens` (the critic's
    value of another action after the dataset's history). Returns (out [B, T1, N, n_out], out of alt
    or None) in the model's dtype, zero where t >= n_steps[b]. precision "bf16" runs the network under
    bf16 autocast (its matmuls in bfloat16; see `autocast`), outputs still come back in the model's
    dtype, so the mixer, TD targets and losses stay in full precision.

    No work is done for padded steps: episodes are sorted by length, so the episodes still running
    at step t are a prefix of the sorted batch and each step processes only those rows.
    """
    net.check_inputs(*tokens)
    own = tokens[0]
    B, T1, N = own.shape[:3]
    D = net.cfg.embed_dim
    if n_steps.shape != (B,) or int(n_steps.max()) > T1 or int(n_steps.min()) < 0:
        raise ValueError(f"n_steps must be [B={B}] with values in [0, T1={T1}], got {n_steps.tolist()}")
    order = torch.argsort(n_steps, descending=True, stable=True)                # sorted position -> episode
    lens = n_steps[order]
    # packed layout: t-major, then sorted episode; the episodes running at step t are a prefix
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
        bias_steps = None if keep is None else attention_bias(                      # [S*N, 1, 1 or L, L] per step
            pack(keep).reshape(-1, K), net.cfg.n_his, net.cfg.dropout_mode
        ).split([n * N for n in n_active])
        h_L, h_H = net.initial_history(B * N, own.device)                          # [B*N, D]
        V = len(variants)
        for t, n_t in enumerate(n_active):
            if n_t == 0:
                break
            R = n_t * N
            rep = lambda x: x if x is None or V == 1 else x.repeat(V, *[1] * (x.dim() - 1))  # [R, ...] -> [V*R, ...]
            out = net.step(torch.cat([x[t].reshape(R, K, D) for x in e_steps]), n_head,  # [V*R, K, D]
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
# Mixers (§3.4): Qatten (Yang et al. 2020, the paper) and mt_qattn (ODIS, the public code)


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
        if cfg.d_state_ally < 1 or cfg.d_state_en < 1:
            raise ValueError("QattenMixer needs d_state_ally >= 1 and d_state_en >= 1 in the config")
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


class MTQattnMixer(nn.Module):
    """Public code (f), ODIS's "mt_qattn": QMIX (Rashid et al. 2018) whose hypernetworks read a state
    embedding pooled by attention over the state entities (Zhang et al. 2023), so one set of weights
    mixes any N agents and Ke enemies / landmarks.

    x = [u_1..u_N, v_1..v_Ke], u_i = W_sa s_i, v_j = W_se s_j   (linear entity embeddings, dim E)
    e_s = mean_k sum_j softmax_j(W_q x_k . W_k x_j / sqrt(d_attn)) x_j   (self-attention, mean-pooled)
    W1_i = |hyper_w1([e_s, u_i])|, b1 = hyper_b1(e_s), h = ELU(sum_i Q_i W1_i + b1)     [mixer_dim]
    Q_tot = |hyper_w2(e_s)| . h + V(e_s)
    dQ_tot/dQ_i = sum_k |w2_k| ELU'(.)_k |W1_ik| >= 0: monotone in every Q_i. The hypernetworks are
    Linear-ReLU-Linear (hidden `hypernet_dim`), V is Linear-ReLU-Linear (hidden `mixer_dim`), b1 one
    Linear; the public code scores query entity j against key entity k and normalises over j, which
    is this attention with the names of W_q and W_k swapped (the same family of functions).
    """
    def __init__(self, cfg: StairsConfig):
        super().__init__()
        if cfg.d_state_ally < 1 or cfg.d_state_en < 1:
            raise ValueError("MTQattnMixer needs d_state_ally >= 1 and d_state_en >= 1 in the config")
        E, Dm, Hd = cfg.mixer_entity_dim, cfg.mixer_dim, cfg.hypernet_dim
        self.W_sa, self.W_se = nn.Linear(cfg.d_state_ally, E), nn.Linear(cfg.d_state_en, E)
        self.W_q, self.W_k = nn.Linear(E, cfg.mixer_attn_dim), nn.Linear(E, cfg.mixer_attn_dim)
        two_layer = lambda d_in, d_hid, d_out: nn.Sequential(nn.Linear(d_in, d_hid), nn.ReLU(inplace=True), nn.Linear(d_hid, d_out))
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


def make_mixer(cfg: StairsConfig) -> nn.Module:
    """The mixer `cfg.mixer` names: QattenMixer (paper) or MTQattnMixer (public code, f)."""
    return {"qatten": QattenMixer, "mt_qattn": MTQattnMixer}[cfg.mixer](cfg)


# ----------------------------------------------------------------------------------------------
# Loss (§3.4) as pure functions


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
    neg = torch.finfo(q.dtype).min
    qm = q.masked_fill(~avail, neg)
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
    """y_t = r_t + gamma * (1 - terminated_t) * max_a' Q_tot(tau_{t+1}, s_{t+1}, a'; target). All [B, T]."""
    return reward + gamma * (~terminated).to(reward.dtype) * q_tot_next


def bc_loss(q, actions, action_mask, step_mask, norm_mask=None):
    """Cross-entropy of softmax(Q_i) over allowed actions against the dataset action (§3.4), summed
    over the (step, agent) rows of step_mask and divided by N times the number of steps in norm_mask.
    norm_mask=None (the paper) is step_mask itself, i.e. the mean over the masked rows. The public
    code (e, `bc_padded`) sums over every row of the padded batch - step_mask all True, so the rows of
    the bootstrap slot and of the padding, with their stored action 0, pass gradient too - and
    divides by N times its TD mask (real steps + the bootstrap slot of an episode not terminated).
    q [B, T, N, A], actions [B, T, N], action_mask [B, T, N, A] bool or None, step_mask and norm_mask
    [B, T] bool."""
    logits = q if action_mask is None else q.masked_fill(~action_mask, torch.finfo(q.dtype).min)
    nll = -logits.log_softmax(-1).gather(-1, actions[..., None]).squeeze(-1)    # [B, T, N]
    m = step_mask.to(q.dtype)
    n = m if norm_mask is None else norm_mask.to(q.dtype)
    return (nll * m[..., None]).sum() / (n.sum() * q.shape[2]).clamp(min=1.0)


def mix(mixer, q_agents, state_ally, state_en):
    """Apply the mixer to every step at once: q_agents [B, T, N] -> Q_tot [B, T]."""
    B, T, N = q_agents.shape
    out = mixer(q_agents.reshape(B * T, N), state_ally.reshape(B * T, N, -1),   # [B*T, N], [B*T, N, d_sa]
                state_en.reshape(B * T, *state_en.shape[2:]))                    # [B*T, Ke, d_se]
    return out.view(B, T)                                                        # [B*T] -> [B, T]


# field -> (dims, dtype kind) of a Batch; B, T1, N, Ka, Ke are fixed by the first field that has them
BATCH_LAYOUT = {
    "own": (("B", "T1", "N", "d_own"), "float"), "oa": (("B", "T1", "N", "Ka", "d_oa"), "float"),
    "en": (("B", "T1", "N", "Ke", "d_en"), "float"), "state_ally": (("B", "T1", "N", "d_sa"), "float"),
    "state_en": (("B", "T1", "Ke", "d_se"), "float"), "actions": (("B", "T1", "N"), "long"),
    "avail": (("B", "T1", "N", "A"), "bool"), "reward": (("B", "T1"), "float"),
    "terminated": (("B", "T1"), "bool"), "filled": (("B", "T1"), "bool"),
}


def check_fields(batch: NamedTuple, layout: dict, sizes: dict, derive=None, note=None) -> dict:
    """The shape and dtype checks of `check_batch` for any batch type and its layout (field -> (dims,
    dtype kind)): every field a tensor of the layout's rank whose named dims agree with `sizes` and
    with each other (the first field that has a dim fixes it) and of its dtype kind; else a ValueError
    "<Type>.<field> must have ..." naming the expected and the given shape or dtype. derive(sizes)
    runs before each field (sizes that follow from others); note(dims, sizes) adds to a shape error.
    Returns the sizes found."""
    kind_name = type(batch).__name__
    for name, (dims, kind) in layout.items():
        x = getattr(batch, name)
        if not isinstance(x, torch.Tensor):
            raise ValueError(f"{kind_name}.{name} must be a torch.Tensor, got {type(x).__name__}")
        if derive is not None:
            derive(sizes)
        if x.dim() == len(dims):
            for d, n in zip(dims, x.shape):
                sizes.setdefault(d, n)
        if x.dim() != len(dims) or any(sizes[d] != n for d, n in zip(dims, x.shape)):
            want = ", ".join(f"{d}={sizes[d]}" if d in sizes else d for d in dims)
            raise ValueError(f"{kind_name}.{name} must have shape [{want}]{note(dims, sizes) if note else ''}, "
                             f"got {tuple(x.shape)}")
        ok = {"float": x.is_floating_point(), "long": x.dtype == torch.long, "bool": x.dtype == torch.bool}[kind]
        if not ok:
            want = {"float": "a floating-point dtype", "long": "dtype torch.long", "bool": "dtype torch.bool"}[kind]
            raise ValueError(f"{kind_name}.{name} must have {want}, got {x.dtype}")
    return sizes


def check_batch(batch: Batch, cfg: StairsConfig):
    """Raise a ValueError naming the field, its shape and the expected shape when a field of `batch`
    has the wrong rank, leading dims (B, T1, N shared by all), entity counts (Ka, Ke), feature size
    (d_own, d_oa, d_en, d_sa = cfg.d_state_ally, d_se = cfg.d_state_en, A = n_base_actions [+ Ke])
    or dtype (floats floating, actions long, avail / terminated / filled bool), and when an action
    is out of [0, A) on a real step. Shapes and dtypes only (it runs at every update)."""
    sizes = {"d_own": cfg.d_own, "d_oa": cfg.d_oa, "d_en": cfg.d_en}
    sizes.update({k: d for k, d in (("d_sa", cfg.d_state_ally), ("d_se", cfg.d_state_en)) if d >= 1})

    def derive(sizes):                                                        # A follows from Ke
        if "Ke" in sizes:
            sizes.setdefault("A", cfg.n_base_actions + (sizes["Ke"] if cfg.entity_actions else 0))

    def note(dims, sizes):
        return (f" (A = n_base_actions + Ke = {cfg.n_base_actions} + {sizes.get('Ke', 'Ke')})"
                if "A" in dims and cfg.entity_actions else "")
    check_fields(batch, BATCH_LAYOUT, sizes, derive, note)
    A = sizes["A"]
    real = batch.actions[batch.filled]
    if real.numel() and (int(real.min()) < 0 or int(real.max()) >= A):
        raise ValueError(f"actions must be in [0, {A}) on real steps, got range "
                         f"[{int(real.min())}, {int(real.max())}]")


@functools.cache
def _second_thread() -> concurrent.futures.ThreadPoolExecutor:
    """The one worker thread of `stairs_loss(overlap=True)`."""
    return concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="stairs-target")


def stairs_loss(agent, mixer, target_agent, target_mixer, batch: Batch,
                generator: torch.Generator | None = None, train: bool = True, precision: str = "fp32",
                overlap: bool = False):
    """The STAIRS-Former objective (§3.4): TD with target networks + lambda * BC (or the UPDeT-m
    conservative term). Returns (loss, info) where info holds detached diagnostics. `precision` is
    the agents' compute precision (`unroll`); mixers, targets and loss terms are in the model's dtype.

    Passes: one online unroll with token dropout (with gradient; over every slot with `bc_padded`),
    one target unroll without autograd, and, only for `double_q`, one online unroll without dropout
    and without autograd. `overlap` runs the passes without autograd on a second thread while the
    online pass runs (they are independent; the result is the same, bit for bit).
    """
    cfg = agent.cfg
    check_batch(batch, cfg)
    B, T1, N = batch.actions.shape
    Ka, Ke = batch.oa.shape[-2], batch.en.shape[-2]
    lens = batch.filled.sum(1)                                                   # [B]
    actions = batch.actions.masked_fill(~batch.filled[..., None], 0)            # not real: 0, as ODIS files store
    keep = None
    if train and cfg.p_drop > 0:
        tied = actions - cfg.n_base_actions if cfg.entity_actions else torch.full_like(actions, -1)
        keep = token_keep_mask((B, T1, N), Ka, Ke, cfg.p_drop, tied.clamp(min=-1), generator, batch.own.device)
    own, oa, en, n_online = batch.own, batch.oa, batch.en, lens
    padded_bc = cfg.regulariser == "bc" and cfg.bc_padded
    if padded_bc:  # (e) BC rows on every slot: unroll them all, zeros after the bootstrap slot as in ODIS files
        after = torch.arange(T1, device=lens.device)[None] > lens[:, None]      # [B, T1]
        own, oa, en = (x.masked_fill(after.view(B, T1, *[1] * (x.dim() - 2)), 0.0) for x in (own, oa, en))
        n_online = torch.full_like(lens, T1)
    n_next = (lens + 1).clamp(max=T1)

    @torch.no_grad()                                                             # (no_grad is per thread)
    def next_step_passes():                                                      # target and double-Q argmax
        q_tgt = unroll(target_agent, batch.own, batch.oa, batch.en, n_next, None, precision)  # [B, T1, N, A]
        return q_tgt, (unroll(agent, batch.own, batch.oa, batch.en, n_next, None, precision) if cfg.double_q else None)
    pending = _second_thread().submit(next_step_passes) if overlap else None
    q = unroll(agent, own, oa, en, n_online, keep, precision)                    # [B, T1, N, A]
    q_tgt, q_on = next_step_passes() if pending is None else pending.result()
    with torch.no_grad():
        avail_next = batch.avail[:, 1:]                                          # [B, T, N, A]
        if cfg.double_q:
            _, a_star = masked_max(q_on[:, 1:], avail_next)                      # [B, T, N]
            q_next = q_tgt[:, 1:].gather(-1, a_star[..., None]).squeeze(-1)
            q_next = q_next.masked_fill(~avail_next.any(-1), 0.0)
        else:
            q_next, _ = masked_max(q_tgt[:, 1:], avail_next)                     # [B, T, N]
        q_tot_next = mix(target_mixer, q_next, batch.state_ally[:, 1:], batch.state_en[:, 1:])
        y = td_targets(batch.reward[:, :-1], batch.terminated[:, :-1], q_tot_next, cfg.gamma)
    q_t, a_t = q[:, :-1], actions[:, :-1]                                        # [B, T, N, A], [B, T, N]
    q_taken = q_t.gather(-1, a_t[..., None]).squeeze(-1)                         # [B, T, N]
    q_tot = mix(mixer, q_taken, batch.state_ally[:, :-1], batch.state_en[:, :-1])  # [B, T]
    m_td = td_mask(batch.filled, batch.terminated, batch.avail).to(q.dtype)
    td_err = (q_tot - y) * m_td
    td = (td_err ** 2).sum() / m_td.sum().clamp(min=1.0)
    filled = batch.filled[:, :-1]
    if cfg.regulariser == "bc":
        T_bc = T1 if padded_bc else T1 - 1                                       # (e) rows: every slot or t < T
        amask = batch.avail[:, :T_bc] if cfg.bc_masked else None
        if keep is not None and cfg.dropout_mode == "remove" and cfg.entity_actions and Ke > 0:
            kept_en = keep[:, :T_bc, :, 1 + Ka:]                                 # a removed entity has no action
            base = torch.ones_like(kept_en[..., :1]).expand(*kept_en.shape[:-1], cfg.n_base_actions)
            kept = torch.cat([base, kept_en], -1)                                # [B, T_bc, N, A]
            amask = kept if amask is None else amask & kept
        if padded_bc:  # divisor: the public code's TD mask, stored slots without the one after a terminal
            counted = ~after
            counted[:, 1:] &= ~batch.terminated[:, :-1]
            reg = bc_loss(q, actions, amask, torch.ones_like(counted), counted)
        else:
            reg = bc_loss(q_t, a_t, amask, filled)
    else:  # UPDeT-m: Q_tot(s, argmax_a Q) - Q_tot(s, a_data)
        _, a_greedy = masked_max(q_t, batch.avail[:, :-1])
        q_greedy = q_t.gather(-1, a_greedy[..., None]).squeeze(-1)
        gap = mix(mixer, q_greedy, batch.state_ally[:, :-1], batch.state_en[:, :-1]) - q_tot
        fm = filled.to(q.dtype)
        reg = (gap * fm).sum() / fm.sum().clamp(min=1.0)
    loss = td + cfg.lam * reg
    n_td = m_td.sum().clamp(min=1.0)
    info = {"loss": loss.detach(), "td": td.detach(), "reg": reg.detach(),
            "td_error_abs": td_err.detach().abs().sum() / n_td,
            "q_taken": (q_tot.detach() * m_td).sum() / n_td,
            "target": (y * m_td).sum() / n_td}
    return loss, info


# ----------------------------------------------------------------------------------------------
# Continuous control: MaMuJoCo (appendix "MaMuJoCo") with TD3+BC (Fujimoto & Gu 2021)


class JointNet(SpatioTemporal):
    """A STAIRS network over joint tokens (appendix "MaMuJoCo"): the agent's own joints (k_own >= 1
    tokens, embedded by W_own) and the other joints it observes (W_oa), each (qpos, qvel), plus the
    history tokens; the trunk is the discrete model's (`SpatioTemporal`). One scalar per own-joint
    token, read from its final embedding by one Linear(D, 1):
      actor  (critic=False): a_j = tanh(Linear(D, 1)(out_j)), the action of joint j, in [-1, 1];
      critic (critic=True):  the own tokens carry the joint's action as a third feature
             (qpos, qvel, a_j); u_j = Linear(D, 1)(out_j) and Q_i = mean of u_j over the agent's
             own joints (`agent_q`), i.e. Linear(D, 1) of the mean of the own-joint outputs."""

    def __init__(self, cfg: StairsConfig, critic: bool = False):
        D = cfg.embed_dim
        super().__init__(cfg, dict(W_own=nn.Linear(cfg.d_own + int(critic), D), W_oa=nn.Linear(cfg.d_oa, D)))
        self.critic = critic
        self.head = nn.Linear(D, 1)

    def embed(self, own, other):
        """eq. (2). own [..., Ko, d_own (+1)], other [..., Kx, d_oa] -> e [..., Ko + Kx, D]."""
        return torch.cat([self.W_own(own), self.W_oa(other)], -2)

    def check_inputs(self, own, other):
        """Raise a ValueError naming the argument when ranks, token counts or feature sizes are wrong."""
        for name, x, d in (("own", own, self.W_own.in_features), ("other", other, self.cfg.d_oa)):
            if x.dim() < 3 or x.shape[-1] != d:
                raise ValueError(f"{name} must have shape [..., K, {d}] (joint tokens of {d} features"
                                 f"{', the last the action' if name == 'own' and self.critic else ''}), "
                                 f"got {tuple(x.shape)}")
        if own.shape[:-2] != other.shape[:-2]:
            raise ValueError(f"leading dims differ: own {tuple(own.shape)}, other {tuple(other.shape)}")
        if own.shape[-2] < 1:
            raise ValueError("own must hold at least one joint token (the action heads live there)")

    def step(self, e: torch.Tensor, n_own: int, h_L, h_H, t: int, bias: torch.Tensor | None = None,
             want_attn: bool = False) -> AgentOut:
        """One time step for R rows (`SpatioTemporal.encode`); the first n_own tokens of e are the own
        joints. Returns AgentOut whose q [R, n_own] holds the actions (actor) or u_j (critic)."""
        out, h_L, h_H, attns = self.encode(e, h_L, h_H, t, bias, want_attn)
        u = self.head(out[:, :n_own]).squeeze(-1)                              # [R, Ko]
        return AgentOut(u if self.critic else torch.tanh(u), h_L, h_H, attns)

    def forward(self, own, other, h_L, h_H, t: int, keep=None, want_attn: bool = False) -> AgentOut:
        """One step from raw tokens: own [R, Ko, d], other [R, Kx, d_oa] -> AgentOut (q [R, Ko])."""
        self.check_inputs(own, other)
        bias = None if keep is None else attention_bias(keep, self.cfg.n_his, self.cfg.dropout_mode)
        return self.step(self.embed(own, other), own.shape[-2], h_L, h_H, t, bias, want_attn)


class JointBatch(NamedTuple):
    """A batch of whole MaMuJoCo episodes (time axis T1 = T + 1 as in `Batch`). Agents own different
    numbers of joints and observe different numbers of others: the token axes are padded to the
    largest count (Ko, Kx) and the masks mark the real slots. `check_joint_batch` validates it."""
    own: torch.Tensor          # [B, T1, N, Ko, d_own] own joints (qpos, qvel)
    other: torch.Tensor        # [B, T1, N, Kx, d_oa] other observed joints
    own_mask: torch.Tensor     # [B, N, Ko] bool, real own-joint slots (>= 1 per agent)
    other_mask: torch.Tensor   # [B, N, Kx] bool
    state_ally: torch.Tensor   # [B, T1, N, d_sa]
    state_en: torch.Tensor     # [B, T1, Ke, d_se]
    actions: torch.Tensor      # [B, T1, N, Ko] float in [-1, 1], action of own joint j
    reward: torch.Tensor       # [B, T1] float
    terminated: torch.Tensor   # [B, T1] bool
    filled: torch.Tensor       # [B, T1] bool (real steps)
    observed: torch.Tensor     # [B, T1] bool (slots holding an observation: real steps + the bootstrap slot)


JOINT_LAYOUT = {
    "own": (("B", "T1", "N", "Ko", "d_own"), "float"), "other": (("B", "T1", "N", "Kx", "d_oa"), "float"),
    "own_mask": (("B", "N", "Ko"), "bool"), "other_mask": (("B", "N", "Kx"), "bool"),
    "state_ally": (("B", "T1", "N", "d_sa"), "float"), "state_en": (("B", "T1", "Ke", "d_se"), "float"),
    "actions": (("B", "T1", "N", "Ko"), "float"), "reward": (("B", "T1"), "float"),
    "terminated": (("B", "T1"), "bool"), "filled": (("B", "T1"), "bool"), "observed": (("B", "T1"), "bool"),
}


def check_joint_batch(batch: JointBatch, cfg: StairsConfig):
    """`check_fields` over JOINT_LAYOUT (d_own = d_oa = cfg's joint features, d_sa / d_se the mixer's),
    then: every agent owns at least one joint, and actions lie in [-1, 1] on real steps and joints."""
    sizes = {"d_own": cfg.d_own, "d_oa": cfg.d_oa}
    sizes.update({k: d for k, d in (("d_sa", cfg.d_state_ally), ("d_se", cfg.d_state_en)) if d >= 1})
    check_fields(batch, JOINT_LAYOUT, sizes)
    if not batch.own_mask.any(-1).all():
        raise ValueError("JointBatch.own_mask: every agent must own at least one joint (an all-False row)")
    real = batch.actions[batch.filled[..., None, None] & batch.own_mask[:, None]]
    if real.numel() and float(real.abs().max()) > 1.0:
        raise ValueError(f"actions must be in [-1, 1] on real steps and joints, got range "
                         f"[{float(real.min()):.3g}, {float(real.max()):.3g}]")


def joint_unroll(net: JointNet, batch: JointBatch, n_steps: torch.Tensor, keep: torch.Tensor | None = None,
                 actions: torch.Tensor | None = None, alt_actions: torch.Tensor | None = None,
                 precision: str = "fp32"):
    """`unroll_tokens` of a JointNet over a JointBatch, padded token slots masked out (keep = False,
    on top of the dropout mask `keep` [B, T1, N, Ko + Kx]). The critic takes `actions` [B, T1, N, Ko]
    as the own tokens' third feature, and `alt_actions` (the policy's) for Q(tau_t, a') with the
    histories of the dataset's actions. Returns (out, out of alt_actions or None), each
    [B, T1, N, Ko], zero on padded own slots and after n_steps."""
    T1 = batch.own.shape[1]
    with_action = lambda a: torch.cat([batch.own, a[..., None].to(batch.own.dtype)], -1)  # [B, T1, N, Ko, d_own + 1]
    own = batch.own if actions is None else with_action(actions)
    alt = None if alt_actions is None else (with_action(alt_actions), batch.other)
    pad = torch.cat([batch.own_mask, batch.other_mask], -1)[:, None].expand(-1, T1, -1, -1)  # [B, T1, N, K]
    keep = pad if keep is None else keep & pad
    Ko = own.shape[-2]
    out, out_alt = unroll_tokens(net, (own, batch.other), Ko, Ko, n_steps, keep, precision, alt)
    m = batch.own_mask[:, None].to(out.dtype)                                   # [B, 1, N, Ko]
    return out * m, (None if out_alt is None else out_alt * m)


def agent_q(u: torch.Tensor, own_mask: torch.Tensor) -> torch.Tensor:
    """Q_i = mean of the critic's u_j over agent i's real own joints: u [B, T1, N, Ko] -> [B, T1, N]."""
    m = own_mask[:, None].to(u.dtype)                                           # [B, 1, N, Ko]
    return (u * m).sum(-1) / m.sum(-1)


def joint_dropout(batch: JointBatch, cfg: StairsConfig, generator=None) -> torch.Tensor:
    """§3.3 token dropout of the joint tokens: keep [B, T1, N, Ko + Kx]; own joints always kept."""
    B, T1, N, Ko = batch.actions.shape
    return token_keep_mask((B, T1, N), batch.other.shape[-2], 0, cfg.p_drop, None, generator,
                           batch.own.device, n_own=Ko)


def smoothing_noise(shape, cfg: StairsConfig, generator=None, device=None, dtype=None) -> torch.Tensor:
    """TD3's target policy smoothing noise: clip(N(0, policy_noise^2), -noise_clip, noise_clip)."""
    noise = torch.randn(*shape, generator=generator, device=device, dtype=dtype) * cfg.policy_noise
    return noise.clamp(-cfg.noise_clip, cfg.noise_clip)


def build_td3bc(cfg: StairsConfig) -> nn.ModuleDict:
    """The TD3+BC networks: actor, twin critics with one mixer each, and a target copy of each
    (`target_actor`, `target_critic`, `target_mixer`; no autograd)."""
    nets = nn.ModuleDict(dict(actor=JointNet(cfg), critic=nn.ModuleList(JointNet(cfg, critic=True) for _ in range(2)),
                              mixer=nn.ModuleList(make_mixer(cfg) for _ in range(2))))
    for name in ("actor", "critic", "mixer"):
        nets[f"target_{name}"] = copy.deepcopy(nets[name]).requires_grad_(False)
    return nets


def td3bc_optimisers(nets: nn.ModuleDict) -> dict:
    """Adam (the SMAC learning rate) for the actor, and for the twin critics with their mixers."""
    lr = nets["actor"].cfg.lr
    return {"actor": torch.optim.Adam(nets["actor"].parameters(), lr),
            "critic": torch.optim.Adam([*nets["critic"].parameters(), *nets["mixer"].parameters()], lr)}


@contextlib.contextmanager
def frozen(*modules: nn.Module):
    """No gradient reaches these modules' parameters inside the block (they still pass it on to
    their inputs): the critic inside the actor loss."""
    params = [p for m in modules for p in m.parameters() if p.requires_grad]
    for p in params:
        p.requires_grad_(False)
    try:
        yield
    finally:
        for p in params:
            p.requires_grad_(True)


def _real_actions(batch: JointBatch) -> torch.Tensor:
    """The dataset actions with padded joints and non-real steps set to 0: [B, T1, N, Ko]."""
    return batch.actions * (batch.filled[..., None, None] & batch.own_mask[:, None])


def critic_loss(nets: nn.ModuleDict, batch: JointBatch, generator: torch.Generator | None = None,
                train: bool = True, precision: str = "fp32"):
    """TD3's critic loss with the mixer (§3.4 TD term): sum over the twins k of the mean over TD steps
    of (Q_tot^k(s_t, tau_t, a_t) - y_t)^2, with
      y_t = r_t + gamma (1 - d_t) min_k Q_tot^k'(s_{t+1}, tau_{t+1}, a~_{t+1}),
      a~ = clip(pi'(tau_{t+1}) + clip(eps, -c, c), -1, 1), eps ~ N(0, policy_noise^2) (target smoothing),
    the target critics scoring a~ after the dataset's history (`joint_unroll` alt_actions). Token
    dropout (one draw for both twins) on the online critics when `train`. Returns (loss, info)."""
    cfg = nets["actor"].cfg
    check_joint_batch(batch, cfg)
    B, T1, N, Ko = batch.actions.shape
    lens = batch.filled.sum(1)                                                   # [B]
    n_next = (lens + 1).clamp(max=T1)
    actions = _real_actions(batch)
    with torch.no_grad():
        a_next, _ = joint_unroll(nets["target_actor"], batch, n_next, precision=precision)   # [B, T1, N, Ko]
        noise = smoothing_noise(a_next.shape, cfg, generator, a_next.device, a_next.dtype)
        a_smooth = (a_next + noise).clamp(-1.0, 1.0) * batch.own_mask[:, None]
        q_next = []
        for critic, mixer in zip(nets["target_critic"], nets["target_mixer"]):
            _, u = joint_unroll(critic, batch, n_next, actions=actions, alt_actions=a_smooth, precision=precision)
            q_next.append(mix(mixer, agent_q(u, batch.own_mask)[:, 1:], batch.state_ally[:, 1:], batch.state_en[:, 1:]))
        y = td_targets(batch.reward[:, :-1], batch.terminated[:, :-1], torch.minimum(*q_next), cfg.gamma)  # [B, T]
    keep = joint_dropout(batch, cfg, generator) if train and cfg.p_drop > 0 else None
    m_td = td_mask(batch.filled, batch.terminated, batch.observed[..., None]).to(y.dtype)   # [B, T]
    n_td = m_td.sum().clamp(min=1.0)
    tds, q_tots = [], []
    for critic, mixer in zip(nets["critic"], nets["mixer"]):
        u, _ = joint_unroll(critic, batch, lens, keep, actions=actions, precision=precision)
        q_tot = mix(mixer, agent_q(u, batch.own_mask)[:, :-1], batch.state_ally[:, :-1], batch.state_en[:, :-1])
        tds.append((((q_tot - y) * m_td) ** 2).sum() / n_td)
        q_tots.append(q_tot.detach())
    loss = sum(tds)
    info = {"td": loss.detach(), "q_taken": (q_tots[0] * m_td).sum() / n_td,
            "target": (y * m_td).sum() / n_td}
    return loss, info


def actor_loss(nets: nn.ModuleDict, batch: JointBatch, generator: torch.Generator | None = None,
               train: bool = True, precision: str = "fp32"):
    """TD3+BC's actor loss with the mixer: -lambda mean_t Q_tot^1(s_t, tau_t, pi(tau_t)) +
    mean (pi(tau_t) - a_t)^2, lambda = alpha / mean_t |Q_tot^1| (detached; floored at 1e-6), means over
    real steps t (and, for the BC term, real agents' own joints). Q_tot^1 is the first twin's critic
    and mixer scoring the policy's actions after the dataset's history; they receive no gradient
    (`frozen`). Token dropout on the actor when `train`. Returns (loss, info)."""
    cfg = nets["actor"].cfg
    check_joint_batch(batch, cfg)
    lens = batch.filled.sum(1)
    keep = joint_dropout(batch, cfg, generator) if train and cfg.p_drop > 0 else None
    pi, _ = joint_unroll(nets["actor"], batch, lens, keep, precision=precision)  # [B, T1, N, Ko]
    with frozen(nets["critic"][0], nets["mixer"][0]):
        _, u = joint_unroll(nets["critic"][0], batch, lens, actions=_real_actions(batch), alt_actions=pi,
                            precision=precision)
        q_tot = mix(nets["mixer"][0], agent_q(u, batch.own_mask)[:, :-1],
                    batch.state_ally[:, :-1], batch.state_en[:, :-1])           # [B, T]
    fm = batch.filled[:, :-1].to(q_tot.dtype)
    n = fm.sum().clamp(min=1.0)
    q_mean = (q_tot * fm).sum() / n
    lam = cfg.alpha / ((q_tot.abs() * fm).sum() / n).detach().clamp(min=1e-6)
    jm = (batch.filled[:, :-1, None, None] & batch.own_mask[:, None]).to(pi.dtype)  # [B, T, N, Ko]
    bc = (((pi[:, :-1] - batch.actions[:, :-1]) ** 2) * jm).sum() / jm.sum().clamp(min=1.0)
    loss = -lam * q_mean + bc
    return loss, {"actor_loss": loss.detach(), "reg": bc.detach(), "q_pi": q_mean.detach(), "lambda": lam}


def polyak_update(target: nn.Module, online: nn.Module, tau: float):
    """target <- tau * online + (1 - tau) * target, parameter by parameter (TD3's soft update)."""
    with torch.no_grad():
        for p_t, p in zip(target.parameters(), online.parameters()):
            p_t.lerp_(p, tau)


def td3bc_update(nets: nn.ModuleDict, opts: dict, batch: JointBatch, update: int,
                 generator: torch.Generator | None = None, precision: str = "fp32") -> dict:
    """Update number `update` (0, 1, ...) of TD3+BC: one critic step; on every policy_delay-th update
    ((update + 1) % policy_delay == 0) one actor step and, with target_update "polyak", the soft
    update of every target network; with "hard" a copy of all of them every target_interval updates.
    Returns the diagnostics of both losses: "loss" and "td" the critic loss, "reg" the BC term (NaN on
    an update without an actor step), "actor_loss", "q_taken", "q_pi", "target", "lambda"."""
    cfg = nets["actor"].cfg
    loss, info = critic_loss(nets, batch, generator, precision=precision)
    nan = torch.full_like(loss.detach(), float("nan"))
    info.update(loss=info["td"], reg=nan, actor_loss=nan, q_pi=nan, **{"lambda": nan})
    opts["critic"].zero_grad(set_to_none=True)
    loss.backward()
    opts["critic"].step()
    if (update + 1) % cfg.policy_delay == 0:
        loss, info_actor = actor_loss(nets, batch, generator, precision=precision)
        opts["actor"].zero_grad(set_to_none=True)
        loss.backward()
        opts["actor"].step()
        info.update(info_actor)
        if cfg.target_update == "polyak":
            for name in ("actor", "critic", "mixer"):
                polyak_update(nets[f"target_{name}"], nets[name], cfg.polyak)
    if cfg.target_update == "hard" and (update + 1) % cfg.target_interval == 0:
        for name in ("actor", "critic", "mixer"):
            nets[f"target_{name}"].load_state_dict(nets[name].state_dict())
    return info


def count_parameters(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())
