"""HiSSD: Hierarchical and Separate Skill Discovery (Liu, Shu, Guo, Yang, "Learning Generalizable
Skills from Offline Multi-Task Data for Multi-Agent Cooperation", ICLR 2025), a baseline of the
STAIRS-Former paper, on this project's entity tokens (`stairs.Batch`), for every discrete task set.

To be read top to bottom as the method:

    common skill (planner)      a recurrent transformer over the agent's entity tokens and its planner
                                history token; each output token is vector-quantised (a 64-code
                                codebook, EMA updates, straight-through gradient) and decoded into the
                                common-skill tokens s^c. It is trained by the action loss through the
                                controller and by the next-state prediction of a cooperative predictor
                                over all agents' skill tokens, weighted by exp(10 A) of an advantage A.
    task-specific skill         a transformer (no history) over the same tokens; the own token's output
                                gives z^s (the controller's task skill) and an embedding trained by a
                                contrastive loss: another agent of the same task and step is the
                                positive, agents of the other training tasks (target network) the
                                negatives, bilinear score a^T W b.
    controller                  a recurrent transformer over [entity tokens, s^c tokens, history];
                                its outputs with z^s appended give the action logits (base actions from
                                the own token, "act on entity j" from entity token j), trained by
                                cross-entropy against the dataset action (skill reconstruction).
    value                       a recurrent transformer V(tau_i) mixed by ODIS's mt_qattn mixer
                                (`stairs_public.MTQattnMixer`), trained by the authors' asymmetric
                                (expectile) TD loss; the target value network read on the skill tokens
                                gives the planner's advantage.

Acting: greedy over the available actions of the controller's logits, the planner and controller
histories carried from step to step (the common skill is re-chosen at every step: c_step = 1).

Legend of tensor dimensions (used in every shape comment)
    B   episodes in a batch            T1  time steps stored per episode (T real + 1 bootstrap)
    T   T1 - 1                         N   agents
    R   rows processed together (B x N, or environments x N when acting)
    Ka  other-agent tokens (N - 1)     Ke  environment-entity tokens (enemies / landmarks)
    K   entity tokens 1 + Ka + Ke      D   embed dim (64)
    C   code dim (16)                  n_codes  codebook size (64)
    A   actions = n_base_actions (+ Ke with entity actions)
    Da  attention dim of the next-state predictor (8)
    d_own', d_en'  raw token sizes plus the last-action features: d_own + n_base_actions + 1, d_en + 1
    d_sa', d_se'   predicted state sizes: d_state_ally + n_base_actions + 1, d_state_en + 1
    P   contrastive negatives          M   contrastive anchors

Stages and steps (`baselines.HissdLearner.update`). Without a pre-training stage (the authors' configuration:
`pretrain: False`), every update on one task's batch makes three optimiser steps, in the authors'
order: (1) skill step, action loss + beta * contrastive loss (`skill_losses`); (2) value step, the
expectile TD loss (`value_loss`); (3) planner step, exp-advantage-weighted next-state prediction +
commitment (`planner_loss`, on the planner after step 1). `pretrain_steps > 0` (the authors' switch
`pretrain: True`, pretrain_steps 20,000) adds a pre-training stage of that many updates with the
action loss only, on its own optimiser (lr 3e-4); the main stage starts a fresh one (the authors'
`_reset_optimizer`). Target networks (task skill, value, mixer) are hard copies every
`target_interval` (80) main-stage updates.

Where the facts come from. The paper's method text could not be read here (only its abstract and
introduction were reachable), so the authors' code, the LiuZhihao2022/HiSSD repository without its
later MCTS planners (`src/config/algs/hissd.yaml`, `src/config/default.yaml`,
`src/learners/multi_task/hissd_learner.py`, `src/modules/agents/multi_task/hissd_agent.py`,
`vq_skill.py`, `src/controllers/multi_task/mt_hissd_controller.py`, `src/mto.py`), is the
specification. From hissd.yaml: entity_embed_dim 64, head 1, depth 1, skill_dim 64 (codebook size),
code_dim 16, vq_skill on, c_step 1, beta 0.05, td_weight 10, epsilon 0.9 (expectile), ssl_type
moco, double_neg on, mixer mt_qattn (mixing_embed_dim 32, hypernet_embed 64, attn_embed_dim 8),
target_update_interval 80, AdamW with weight_decay 1e-4, pretrain False (pretrain_steps 20,000
when on). From default.yaml: the main optimiser's lr is critic_lr 1e-4 (the pre-training
optimiser's lr 3e-4), grad_norm_clip 10, gamma 0.99, batch_size 32. From vq_skill.py: EMA decay
0.99, eps 1e-5, commitment coefficient 1e-4, MLPs of hidden size 128 (LayerNorm + tanh on the
output unless the code says otherwise). The transformer is UPDeT's post-norm block (here
`stairs.SpatialLayer`) followed by a Linear(D, D).

Where this differs from the authors' code, and why (each choice is one line of this module):
    - tokens: this project's own / other-agent / entity tokens (`stairs.Batch`) plus the authors'
      last-action features (the base part of the previous action's one-hot and an "acted on an
      entity" bit on the own token, an "acted on me" bit on each entity token); the authors' binary
      agent id on the own token is left out: it breaks the permutation equivariance over agents
      that every network here has.
    - losses are means over real steps (the authors' sums also count the padded steps of a batch).
    - expectile weight: the authors multiply the mean of |epsilon - 1(delta < 0)| by the squared TD
      error summed over steps; that mean is taken here over the TD steps, not over padded slots too.
    - advantage: r_t + gamma (1 - terminated_t) V_skill(t+1) - V(t), with the termination factor
      (`stairs.td_targets`); the authors' advantage has none.
    - contrastive loss: InfoNCE per anchor (score of its positive against the negatives). The
      authors' code labels every row of [anchors; negatives] x [positives; negatives] with column 0
      (the first anchor's positive) and keeps only the last other task's negatives; neither is
      reproduced. Negatives come from the real steps only. A task is recognised by its (N, Ke)
      (distinct across the training tasks of every task set here); with N = 1 there is no positive
      and the term is 0.
    - the codebook's EMA update runs once per training pass with all of its real vectors (the
      authors' runs at every step of every forward pass, evaluation rollouts included).
    - one optimiser step per term and update (the authors' loop steps the planner's gradient together
      with the next task's skill gradient, and in pre-training one step per round of tasks).
    - the transformer layers' q/k/v projections have biases (`stairs.SpatialLayer`; UPDeT's have none).
    - the unrolls skip the steps after each episode's bootstrap slot (no loss reads them; the
      authors' loops compute them).
Left out: c_step > 1 (an unused interface in the code: the shipped value is 1), the agent id (above),
BYOL (ssl_type byol, not the shipped moco), the adaptation mode (online fine-tuning), and the
modules the code builds but never uses (the decoder's cls/skill_enc/q_skill/cross_attn, Qnet,
Encoder, StateEncoder, ObsEncoder, the planner's obs decoder, own/enemy/ally fc heads and dec_*_forward
MLPs): 209,356 of the 679,335 parameters the STAIRS paper counts for HiSSD at SMAC marine sizes, which
the authors' modules add up to exactly; the rest of the difference to the 468,358 here (`tools/bench.py
params`) is the agent id and the state's last actions in their inputs and the q/k/v biases above. The
value feed-forward MLPs that turn skill tokens into the target value's inputs are kept although
no loss trains them (their output is only read by the target network under no_grad), as in the code.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import NamedTuple

import torch
import torch.nn as nn
import torch.nn.functional as F

import stairs
from models import stairs_public


@dataclass(frozen=True)
class HissdConfig(stairs.TaskSizes):
    """HiSSD's networks and losses after the task-set sizes; defaults are the authors' (module
    docstring: where each comes from)."""
    # -- networks
    embed_dim: int = 64            # entity_embed_dim
    n_heads: int = 1               # head
    depth: int = 1                 # transformer layers
    hidden: int = 128              # hidden size of every MLP
    n_codes: int = 64              # skill_dim: codebook size
    code_dim: int = 16
    attn_dim: int = 8              # attn_embed_dim: next-state predictor's attention
    mixer_dim: int = 32            # mt_qattn: mixing_embed_dim
    mixer_entity_dim: int = 64     # mt_qattn: entity_embed_dim
    mixer_attn_dim: int = 8        # mt_qattn: attn_embed_dim
    hypernet_dim: int = 64         # mt_qattn: hypernet_embed
    # -- losses
    beta: float = 0.05             # weight of the contrastive loss
    expectile: float = 0.9         # epsilon of the value loss
    td_weight: float = 10.0        # planner weight exp(td_weight * A) ...
    weight_max: float = 100.0      # ... clamped at this
    commit_coef: float = 1e-4
    vq_decay: float = 0.99
    vq_eps: float = 1e-5
    gamma: float = 0.99
    # -- optimisation
    lr: float = 1e-4               # critic_lr: the main stage's AdamW
    pretrain_lr: float = 3e-4      # lr: the pre-training stage's AdamW
    weight_decay: float = 1e-4
    pretrain_steps: int = 0        # the authors' pretrain: False (20000 when switched on)

    def __post_init__(self):
        for f in fields(self):
            v = getattr(self, f.name)
            if f.type == "int":
                least = 0 if f.name in ("d_state_ally", "d_state_en", "pretrain_steps") else 1
                stairs.need(isinstance(v, int) and v >= least, f"{f.name} must be an integer >= {least}, got {v!r}")
        stairs.need(self.embed_dim % self.n_heads == 0,
                    f"embed_dim ({self.embed_dim}) must be divisible by n_heads ({self.n_heads})")
        stairs.need(0.0 < self.expectile < 1.0, f"expectile must be in (0, 1), got {self.expectile!r}")
        stairs.need(0.0 < self.vq_decay < 1.0, f"vq_decay must be in (0, 1), got {self.vq_decay!r}")
        stairs.need(0.0 <= self.gamma <= 1.0, f"gamma must be in [0, 1], got {self.gamma!r}")
        for name in ("beta", "td_weight", "weight_max", "commit_coef", "vq_eps", "lr", "pretrain_lr", "weight_decay"):
            stairs.need(0 <= getattr(self, name) < math.inf,
                        f"{name} must be a finite number >= 0, got {getattr(self, name)!r}")


def layer_config(cfg: HissdConfig) -> stairs_public.PublicConfig:
    """The config of the shared parts: UPDeT's transformer layer (one FFN, no history split) and
    ODIS's mt_qattn mixer, at HiSSD's sizes."""
    return stairs_public.PublicConfig(
        **stairs.TaskSizes.of(cfg),
        embed_dim=cfg.embed_dim, n_heads=cfg.n_heads, nu=(1,) * cfg.depth, dual_ffn=False, temporal=False,
        p_drop=0.0, mixer="mt_qattn", mixer_dim=cfg.mixer_dim, mixer_entity_dim=cfg.mixer_entity_dim,
        mixer_attn_dim=cfg.mixer_attn_dim, hypernet_dim=cfg.hypernet_dim, gamma=cfg.gamma)


# ----------------------------------------------------------------------------------------------
# building blocks


def mlp(d_in: int, d_out: int, hidden: int, norm: bool) -> nn.Sequential:
    """The authors' MLPNet: Linear-ReLU-Linear, then LayerNorm + tanh if `norm`."""
    layers = [nn.Linear(d_in, hidden), nn.ReLU(inplace=True), nn.Linear(hidden, d_out)]
    return nn.Sequential(*layers, *([nn.LayerNorm(d_out), nn.Tanh()] if norm else []))


class Transformer(nn.Module):
    """UPDeT's transformer: `depth` post-norm layers (stairs.SpatialLayer: attention + FFN) and a final
    Linear(D, D). z [R, L, D] -> [R, L, D]; permutation-equivariant over the L tokens."""

    def __init__(self, cfg: HissdConfig):
        super().__init__()
        lc = layer_config(cfg)
        self.layers = nn.ModuleList(stairs.SpatialLayer(lc) for _ in range(cfg.depth))
        self.out = nn.Linear(cfg.embed_dim, cfg.embed_dim)

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        for layer in self.layers:
            z, _ = layer(z, None)
        return self.out(z)


class TokenEmbed(nn.Module):
    """One linear map per token type: own' [..., d_own'], oa [..., Ka, d_oa], en' [..., Ke, d_en'] ->
    e [..., K, D] (as stairs.StairsAgent.embed, on the tokens with last-action features)."""

    def __init__(self, cfg: HissdConfig):
        super().__init__()
        D = cfg.embed_dim
        self.W_own = nn.Linear(cfg.d_own + cfg.n_base_actions + 1, D)
        self.W_oa, self.W_en = nn.Linear(cfg.d_oa, D), nn.Linear(cfg.d_en + 1, D)

    def forward(self, own, oa, en):
        return torch.cat([self.W_own(own).unsqueeze(-2), self.W_oa(oa), self.W_en(en)], -2)


def last_actions(actions: torch.Tensor) -> torch.Tensor:
    """actions [B, T1, N] -> the previous step's [B, T1, N], -1 (none) at t = 0."""
    return F.pad(actions[:, :-1], (0, 0, 1, 0), value=-1)


def action_features(a: torch.Tensor, n_base: int, n_en: int, entity_actions: bool):
    """The authors' action summary of actions a [...] (long, -1 = none): own part [..., n_base + 1]
    (one-hot of a base action; last bit: acted on an entity) and entity part [..., Ke] (1 on the
    entity acted on); all zero for -1."""
    A = n_base + (n_en if entity_actions else 0)
    onehot = F.one_hot((a + 1).clamp(min=0), A + 1)[..., 1:].float()             # [..., A]; -1 -> zeros
    ent = onehot[..., n_base:] if entity_actions else onehot.new_zeros(*a.shape, n_en)  # [..., Ke]
    return torch.cat([onehot[..., :n_base], ent.sum(-1, keepdim=True)], -1), ent


def with_last_action(own, en, prev, cfg: HissdConfig):
    """The tokens every network reads: own [..., d_own] -> own' [..., d_own'], en [..., Ke, d_en] ->
    en' [..., Ke, d_en'], from the previous actions prev [...] (-1 = none)."""
    own_x, ent = action_features(prev, cfg.n_base_actions, en.shape[-2], cfg.entity_actions)
    return torch.cat([own, own_x.to(own.dtype)], -1), torch.cat([en, ent.to(en.dtype)[..., None]], -1)


class Tokens(NamedTuple):
    own: torch.Tensor              # [B, T1, N, d_own']
    oa: torch.Tensor               # [B, T1, N, Ka, d_oa]
    en: torch.Tensor               # [B, T1, N, Ke, d_en']
    live: list | None = None       # [T1] episodes stored at step t, a prefix of the batch (None: all)


def by_length(batch: stairs.Batch) -> stairs.Batch:
    """The batch's episodes longest first (the losses are means over episodes: the order is immaterial),
    so that the episodes still stored at each step are a prefix (`batch_tokens`)."""
    order = torch.argsort(batch.filled.sum(1), descending=True, stable=True)
    return stairs.Batch(*(x[order] for x in batch))


def batch_tokens(batch: stairs.Batch, cfg: HissdConfig) -> Tokens:
    """The networks' tokens of a batch: its own / oa / en tokens with the previous action's features;
    for a batch sorted by `by_length`, the unrolls skip every step after an episode's bootstrap slot."""
    own, en = with_last_action(batch.own, batch.en, last_actions(batch.actions), cfg)
    lens = batch.filled.sum(1)                                                     # [B]
    live = None
    if bool((lens[:-1] >= lens[1:]).all()):
        live = (lens[None, :] >= torch.arange(own.shape[1], device=lens.device)[:, None]).sum(1).tolist()
    return Tokens(own, batch.oa, en, live)


def n_live(tok: Tokens, t: int) -> int:
    return tok.own.shape[0] if tok.live is None else tok.live[t]


def rows(x: torch.Tensor, t: int, n: int | None = None) -> torch.Tensor:
    """Step t of the first n (all) episodes of a [B, T1, N, ...] tensor as rows: [n*N, ...]."""
    return x[:n, t].flatten(0, 1)


def pad_rows(x: torch.Tensor, R: int) -> torch.Tensor:
    """[r, ...] -> [R, ...], zeros after row r (the steps an unroll skipped)."""
    return torch.cat([x, x.new_zeros(R - x.shape[0], *x.shape[1:])]) if x.shape[0] < R else x


def carry(h_new: torch.Tensor, h: torch.Tensor) -> torch.Tensor:
    """The history of the first rows updated, the others (finished episodes) kept."""
    return torch.cat([h_new, h[h_new.shape[0]:]]) if h_new.shape[0] < h.shape[0] else h_new


# ----------------------------------------------------------------------------------------------
# The common skill: planner with a vector-quantised skill (vq_skill.py's SkillModule)


class Codebook(nn.Module):
    """n_codes codes of size C, moved by exponential moving averages of the vectors assigned to them
    (no gradient reaches them): buffers `weight` [n_codes, C], `cluster_size` [n_codes], `embed_avg`
    [n_codes, C]; initialised uniform in [0, 1) as the authors'."""

    def __init__(self, cfg: HissdConfig):
        super().__init__()
        self.decay, self.eps = cfg.vq_decay, cfg.vq_eps
        w = torch.rand(cfg.n_codes, cfg.code_dim)
        self.register_buffer("weight", w)
        self.register_buffer("cluster_size", torch.zeros(cfg.n_codes))
        self.register_buffer("embed_avg", w.clone())

    def quantise(self, z_e: torch.Tensor):
        """z_e [..., C] -> (nearest code [..., C], its index [...]) by Euclidean distance."""
        flat = z_e.reshape(-1, z_e.shape[-1])                                      # [M, C]
        idx = torch.cdist(flat.detach(), self.weight).argmin(-1)                   # [M]
        return self.weight[idx].view_as(z_e), idx.view(z_e.shape[:-1])

    @torch.no_grad()
    def ema_update(self, z_e: torch.Tensor, idx: torch.Tensor):
        """The authors' EMA step from vectors z_e [M, C] assigned to codes idx [M]: counts n_k (an unused
        code counts 1), cluster_size <- d cluster_size + (1 - d) n; embed_avg <- d embed_avg + (1 - d)
        sum of its vectors; weight = embed_avg / Laplace-smoothed cluster_size."""
        onehot = F.one_hot(idx, self.weight.shape[0]).to(z_e.dtype)                 # [M, n_codes]
        self.cluster_size.mul_(self.decay).add_(onehot.sum(0).clamp(min=1), alpha=1 - self.decay)
        self.embed_avg.mul_(self.decay).add_(onehot.T @ z_e, alpha=1 - self.decay)
        n = self.cluster_size.sum()
        smoothed = (self.cluster_size + self.eps) / (n + self.weight.shape[0] * self.eps) * n
        self.weight.copy_(self.embed_avg / smoothed[:, None])


class PlanStep(NamedTuple):
    skill: torch.Tensor            # [R, K, D] common-skill tokens s^c
    z_e: torch.Tensor              # [R, K, C] encoder output before quantisation
    code: torch.Tensor             # [R, K, C] its nearest code
    idx: torch.Tensor              # [R, K] the code's index
    h: torch.Tensor                # [R, D] planner history of this step


class Planner(nn.Module):
    """The high level: common skills from the entity tokens and the planner history (PlannerModel)."""

    def __init__(self, cfg: HissdConfig):
        super().__init__()
        D, C, Hd = cfg.embed_dim, cfg.code_dim, cfg.hidden
        self.D = D
        self.embed, self.transformer = TokenEmbed(cfg), Transformer(cfg)
        self.skill_encoder, self.skill_decoder = mlp(D, C, Hd, True), mlp(C, D, Hd, True)
        self.codebook = Codebook(cfg)
        # per token type (own, other agents, entities): skill tokens -> controller inputs ...
        self.act_ff = nn.ModuleList(mlp(D, D, Hd, True) for _ in range(3))
        # ... and -> the target value's inputs (no loss trains these: module docstring)
        self.value_ff = nn.ModuleList(mlp(D, D, Hd, True) for _ in range(3))
        self.predictor = NextStatePredictor(cfg)

    def step(self, own, oa, en, h) -> PlanStep:
        """One step for R rows: own' [R, d_own'], oa [R, Ka, d_oa], en' [R, Ke, d_en'], h [R, D]."""
        e = self.embed(own, oa, en)                                                # [R, K, D]
        K = e.shape[1]
        out = self.transformer(torch.cat([e, h[:, None]], 1))                      # [R, K + 1, D]
        z_e = self.skill_encoder(out[:, :K])                                        # [R, K, C]
        code, idx = self.codebook.quantise(z_e)
        skill = self.skill_decoder(z_e + (code - z_e).detach())                    # straight-through: [R, K, D]
        return PlanStep(skill, z_e, code, idx, out[:, K])

    def by_type(self, heads: nn.ModuleList, skill: torch.Tensor, n_oa: int) -> torch.Tensor:
        """skill [..., K, D] -> [..., K, D], token 0 through heads[0], the Ka others through heads[1], the
        Ke entities through heads[2] (the authors' own / ally / enemy feed-forward networks)."""
        own, oa, en = skill[..., :1, :], skill[..., 1:1 + n_oa, :], skill[..., 1 + n_oa:, :]
        return torch.cat([heads[0](own), heads[1](oa), heads[2](en)], -2)


class NextStatePredictor(nn.Module):
    """The cooperative next-state predictor (MergeRec): every agent's view of entity j (its skill
    token for j) is pooled by attention with j's recurrent token; then attention over [the agents'
    own skill tokens, the pooled entities]; MLP heads predict each agent's next state features with
    its current action summary [N, d_sa'] and each entity's next state with an "acted on" bit [Ke, d_se'].

    Attention here (`pool`): out_j = sum_i softmax_i(b_j . a_i / sqrt(Da)) x_i with (a, b) two halves
    of one Linear(D, 2 Da) of the tokens x (no value projection), as the authors'."""

    def __init__(self, cfg: HissdConfig):
        super().__init__()
        D, Da, Hd = cfg.embed_dim, cfg.attn_dim, cfg.hidden
        self.own_ab, self.en_ab, self.pooled_ab = (nn.Linear(D, 2 * Da) for _ in range(3))
        self.h0 = nn.Parameter(torch.zeros(D))                                    # entity token at t = 0
        self.ally_head = mlp(D, cfg.d_state_ally + cfg.n_base_actions + 1, Hd, True)
        self.en_head = mlp(D, cfg.d_state_en + 1, Hd, True)

    @staticmethod
    def pool(x, ab):
        """x [..., L, D], ab [..., L, 2 Da] -> [..., L, D]."""
        a, b = ab.chunk(2, -1)                                                     # [..., L, Da] each
        return (b @ a.transpose(-1, -2) / math.sqrt(a.shape[-1])).softmax(-1) @ x

    def step(self, own_skill, en_skill, h):
        """own_skill [B, N, D], en_skill [B, N, Ke, D], h [B, Ke, D] (None at t = 0) -> (ally_pred
        [B, N, d_sa'], en_pred [B, Ke, d_se'], h [B, Ke, D])."""
        B, N, Ke, D = en_skill.shape
        h = self.h0.expand(B, Ke, D) if h is None else h
        views = torch.cat([h[:, :, None], en_skill.transpose(1, 2)], 2)            # [B, Ke, 1 + N, D]
        pooled = self.pool(views, self.en_ab(views))[:, :, 0]                      # [B, Ke, D]
        x = torch.cat([own_skill, pooled], 1)                                      # [B, N + Ke, D]
        out = self.pool(x, torch.cat([self.own_ab(own_skill), self.pooled_ab(pooled)], 1))  # [B, N + Ke, D]
        return self.ally_head(out[:, :N]), self.en_head(out[:, N:]), out[:, N:]


# ----------------------------------------------------------------------------------------------
# The task-specific skill (Discriminator) and the controller (Decoder)


class TaskSkill(nn.Module):
    """A transformer over the entity tokens (no history): the own token's output o gives the task
    skill z^s = act_proj(o) (LayerNorm + tanh) and the contrastive embedding ssl_proj(o); W is the
    bilinear matrix of the contrastive score (initialised uniform in [0, 1) as the authors')."""

    def __init__(self, cfg: HissdConfig):
        super().__init__()
        D, Hd = cfg.embed_dim, cfg.hidden
        self.embed, self.transformer = TokenEmbed(cfg), Transformer(cfg)
        self.ssl_proj, self.act_proj = mlp(D, D, Hd, False), mlp(D, D, Hd, True)
        self.W = nn.Parameter(torch.rand(D, D))

    def forward(self, own, oa, en):
        """own' [..., d_own'], oa [..., Ka, d_oa], en' [..., Ke, d_en'] -> (embedding, z^s), each [..., D]."""
        lead = own.shape[:-1]
        e = self.embed(own, oa, en)
        o = self.transformer(e.reshape(-1, *e.shape[-2:]))[:, 0].view(*lead, -1)  # [..., K, D] -> [..., D]
        return self.ssl_proj(o), self.act_proj(o)


class Controller(nn.Module):
    """The low level: action logits from [entity tokens, common-skill tokens, history] and the task skill."""

    def __init__(self, cfg: HissdConfig):
        super().__init__()
        D, Hd = cfg.embed_dim, cfg.hidden
        self.embed, self.transformer = TokenEmbed(cfg), Transformer(cfg)
        self.q_base = mlp(2 * D, cfg.n_base_actions, Hd, False)
        self.q_entity = mlp(2 * D, 1, Hd, False) if cfg.entity_actions else None

    def step(self, own, oa, en, skill_in, z_task, h):
        """own' [R, d_own'], oa [R, Ka, d_oa], en' [R, Ke, d_en'], skill_in [R, K, D] (act_ff of s^c),
        z_task [R, D], h [R, D] -> (logits [R, A], h [R, D])."""
        e = self.embed(own, oa, en)                                                # [R, K, D]
        K, Ke = e.shape[1], en.shape[1]
        out = self.transformer(torch.cat([e, skill_in, h[:, None]], 1))            # [R, 2K + 1, D]
        x = torch.cat([out[:, :K], z_task[:, None].expand(-1, K, -1)], -1)         # [R, K, 2D]
        q = self.q_base(x[:, 0])                                                   # [R, n_base]
        if self.q_entity is not None and Ke > 0:
            q = torch.cat([q, self.q_entity(x[:, K - Ke:]).squeeze(-1)], 1)        # [R, A]
        return q, out[:, -1]


class ValueNet(nn.Module):
    """V(tau_i): a recurrent transformer over [entity tokens, history] (or over skill tokens: `step_skill`);
    the value is an MLP (hidden 128, no norm) of the own token's output."""

    def __init__(self, cfg: HissdConfig):
        super().__init__()
        self.D = cfg.embed_dim
        self.embed, self.transformer = TokenEmbed(cfg), Transformer(cfg)
        self.head = mlp(cfg.embed_dim, 1, cfg.hidden, False)

    def step_skill(self, tokens, h):
        """tokens [R, K, D], h [R, D] -> (V [R], h [R, D])."""
        out = self.transformer(torch.cat([tokens, h[:, None]], 1))                 # [R, K + 1, D]
        return self.head(out[:, 0]).squeeze(-1), out[:, -1]

    def step(self, own, oa, en, h):
        return self.step_skill(self.embed(own, oa, en), h)


class HissdAgent(nn.Module):
    """The acting network: planner (common skill), task skill, controller."""

    def __init__(self, cfg: HissdConfig):
        super().__init__()
        self.cfg = cfg
        self.planner, self.task_skill, self.controller = Planner(cfg), TaskSkill(cfg), Controller(cfg)

    def initial_history(self, R: int, device=None):
        """(h_plan, h_dec) of step -1: zeros [R, D]."""
        z = torch.zeros(R, self.cfg.embed_dim, device=device, dtype=self.controller.q_base[0].weight.dtype)
        return z, z

    def step(self, own, oa, en, h_plan, h_dec):
        """One decision step for R rows (tokens with last-action features) -> (logits [R, A], PlanStep,
        h_dec, contrastive embedding [R, D])."""
        plan = self.planner.step(own, oa, en, h_plan)
        emb, z_task = self.task_skill(own, oa, en)
        skill_in = self.planner.by_type(self.planner.act_ff, plan.skill, oa.shape[1])
        q, h_dec = self.controller.step(own, oa, en, skill_in, z_task, h_dec)
        return q, plan, h_dec, emb


# ----------------------------------------------------------------------------------------------
# Whole episodes: every network steps through t = 0 .. T1-1 (for a batch sorted by length only over
# the episodes still stored at t; otherwise every row, the padded steps masked by the losses)


class PolicyUnroll(NamedTuple):
    logits: torch.Tensor           # [B, T1, N, A]
    skill: torch.Tensor            # [B, T1, N, K, D] common-skill tokens
    z_e: torch.Tensor              # [B, T1, N, K, C]
    code: torch.Tensor             # [B, T1, N, K, C]
    idx: torch.Tensor              # [B, T1, N, K]
    emb: torch.Tensor              # [B, T1, N, D] contrastive embedding


def stack_steps(steps: list, B: int, N: int) -> torch.Tensor:
    """T1 tensors [n_t*N, ...] (the first n_t episodes) -> [B, T1, N, ...], zeros for the others."""
    return torch.stack([pad_rows(x, B * N).view(B, N, *x.shape[1:]) for x in steps], 1)


def unroll_policy(agent: HissdAgent, tok: Tokens) -> PolicyUnroll:
    """The acting network over whole episodes, histories carried from zeros (acting's forward pass);
    zeros where `tok.live` skips a step."""
    B, T1, N = tok.own.shape[:3]
    h_plan, h_dec = agent.initial_history(B * N, tok.own.device)
    out = {k: [] for k in ("logits", "skill", "z_e", "code", "idx", "emb")}
    for t in range(T1):
        n, R = n_live(tok, t), n_live(tok, t) * N
        q, plan, h_d, emb = agent.step(rows(tok.own, t, n), rows(tok.oa, t, n), rows(tok.en, t, n),
                                       h_plan[:R], h_dec[:R])
        h_plan, h_dec = carry(plan.h, h_plan), carry(h_d, h_dec)
        for k, v in (("logits", q), ("skill", plan.skill), ("z_e", plan.z_e), ("code", plan.code),
                     ("idx", plan.idx), ("emb", emb)):
            out[k].append(v)
    return PolicyUnroll(**{k: stack_steps(v, B, N) for k, v in out.items()})


def unroll_planner(planner: Planner, tok: Tokens) -> PlanStep:
    """The planner alone over whole episodes -> PlanStep of [B, T1, N, ...] tensors (h: [B, T1, N, D])."""
    B, T1, N = tok.own.shape[:3]
    h = torch.zeros(B * N, planner.D, device=tok.own.device)
    steps = []
    for t in range(T1):
        n = n_live(tok, t)
        s = planner.step(rows(tok.own, t, n), rows(tok.oa, t, n), rows(tok.en, t, n), h[:n * N])
        steps.append(s)
        h = carry(s.h, h)
    return PlanStep(*(stack_steps([getattr(s, f) for s in steps], B, N) for f in PlanStep._fields))


def unroll_value(value: ValueNet, tok: Tokens, skill_tokens: torch.Tensor | None = None):
    """V(tau_i) over whole episodes, from the entity tokens of `tok` or, if given, from skill tokens
    [B, T1, N, K, D] (at the steps `tok.live` keeps) -> [B, T1, N]."""
    B, T1, N = tok.own.shape[:3]
    h = torch.zeros(B * N, value.D, device=tok.own.device)
    vs = []
    for t in range(T1):
        n = n_live(tok, t)
        v, h_new = (value.step(rows(tok.own, t, n), rows(tok.oa, t, n), rows(tok.en, t, n), h[:n * N])
                    if skill_tokens is None else value.step_skill(rows(skill_tokens, t, n), h[:n * N]))
        vs.append(v)
        h = carry(h_new, h)
    return stack_steps(vs, B, N)


def unroll_predictor(predictor: NextStatePredictor, skill: torch.Tensor, tok: Tokens):
    """Next-state predictions from the skill tokens [B, T1, N, K, D] at t = 0 .. T-1 -> (ally [B, T, N, d_sa'],
    entities [B, T, Ke, d_se']), zeros where `tok.live` skips a step."""
    B, n_oa = skill.shape[0], tok.oa.shape[3]
    ally, ent, h = [], [], None
    for t, s in enumerate(skill.unbind(1)[:-1]):                                   # s: [B, N, K, D] (one backward
        n = n_live(tok, t)                                                         # node, not one per step)
        a, e, h_new = predictor.step(s[:n, :, 0], s[:n, :, 1 + n_oa:], None if h is None else h[:n])
        ally.append(pad_rows(a, B)), ent.append(pad_rows(e, B))
        h = h_new if h is None else carry(h_new, h)
    return torch.stack(ally, 1), torch.stack(ent, 1)


def prediction_targets(batch: stairs.Batch, cfg: HissdConfig):
    """What the predictor predicts at step t: the next state with the current joint action's summary:
    ally [B, T, N, d_sa'] = [state_ally_{t+1}, own part of a_t], entities [B, T, Ke, d_se'] =
    [state_en_{t+1}, 1 if some agent acted on the entity at t]."""
    a = batch.actions[:, :-1].masked_fill(~batch.filled[:, :-1, None], -1)       # [B, T, N]
    own_x, ent = action_features(a, cfg.n_base_actions, batch.state_en.shape[2], cfg.entity_actions)
    acted = (ent.sum(2, keepdim=True) > 0).to(own_x.dtype).transpose(2, 3)        # [B, T, 1, Ke] -> [B, T, Ke, 1]
    return (torch.cat([batch.state_ally[:, 1:], own_x], -1), torch.cat([batch.state_en[:, 1:], acted], -1))


# ----------------------------------------------------------------------------------------------
# The loss terms: pure functions of tensors


def masked_mean(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean of x over the entries where mask (same shape, bool or 0/1) is set; 0 if none."""
    m = mask.to(x.dtype)
    return (x * m).sum() / m.sum().clamp(min=1.0)


def action_loss(logits, actions, filled):
    """Skill reconstruction: cross-entropy of softmax(logits) over all actions against the dataset
    action, mean over real (step, agent) rows. logits [B, T1, N, A], actions [B, T1, N], filled [B, T1]."""
    return stairs.bc_loss(logits, actions, None, filled)


def contrastive_loss(anchor, positive, negatives, W):
    """InfoNCE with the bilinear score a^T W b: anchor [M, D], positive [M, D], negatives [P, D] ->
    mean over anchors of -log softmax([a W p, a W n_1 .. a W n_P])_0."""
    aW = anchor @ W                                                                # [M, D]
    logits = torch.cat([(aW * positive).sum(-1, keepdim=True), aW @ negatives.T], 1)  # [M, 1 + P]
    return F.cross_entropy(logits, torch.zeros(len(anchor), dtype=torch.long, device=anchor.device))


def expectile_value_loss(delta, mask, expectile: float):
    """The authors' asymmetric TD loss: mean over the TD steps of |epsilon - 1(delta < 0)|, times the
    mean over them of delta^2. delta [B, T] = V_tot(t) - y_t, mask [B, T]."""
    w = (expectile - (delta < 0).to(delta.dtype)).abs()
    return masked_mean(w, mask) * masked_mean(delta ** 2, mask)


def prediction_loss(ally_pred, ally_target, en_pred, en_target, mask):
    """Next-state prediction: squared error averaged over each step's agents and features plus the
    same over its entities, mean over real steps. ally_* [B, T, N, d_sa'], en_* [B, T, Ke, d_se'], mask [B, T]."""
    err = ((ally_pred - ally_target) ** 2).flatten(2).mean(-1) + ((en_pred - en_target) ** 2).flatten(2).mean(-1)
    return masked_mean(err, mask)


def commitment_loss(z_e, code, mask):
    """VQ commitment: squared distance of the encoder output to its code, averaged over each step's
    agents, tokens and code dims, mean over the steps of mask. z_e, code [B, T1, N, K, C], mask [B, T1]."""
    return masked_mean(((z_e - code.detach()) ** 2).flatten(2).mean(-1), mask)


def advantage_weight(adv, mask, td_weight: float, weight_max: float):
    """The planner's weight min(exp(td_weight * mean A), weight_max) over the TD steps; no gradient."""
    return torch.exp(td_weight * masked_mean(adv.detach(), mask)).clamp(max=weight_max)


# ----------------------------------------------------------------------------------------------
# The three objectives of one update on one task's batch


def value_targets(target_value, target_mixer, batch, tok, skill_tokens=None, gamma=0.99):
    """y_t = r_t + gamma (1 - terminated_t) V_tot(t+1; target) [B, T], from entity tokens or skill tokens."""
    with torch.no_grad():
        v = unroll_value(target_value, tok, skill_tokens)                          # [B, T1, N]
        v_next = stairs.mix(target_mixer, v[:, 1:], batch.state_ally[:, 1:], batch.state_en[:, 1:])
        return stairs.td_targets(batch.reward[:, :-1], batch.terminated[:, :-1], v_next, gamma)


def value_loss(value, mixer, target_value, target_mixer, batch, tok, cfg: HissdConfig):
    """(expectile TD loss of V_tot, TD steps [B, T] bool)."""
    v = unroll_value(value, tok)                                                   # [B, T1, N]
    v_tot = stairs.mix(mixer, v[:, :-1], batch.state_ally[:, :-1], batch.state_en[:, :-1])  # [B, T]
    y = value_targets(target_value, target_mixer, batch, tok, gamma=cfg.gamma)
    m_td = stairs.td_mask(batch.filled, batch.terminated, batch.avail)
    return expectile_value_loss(v_tot - y, m_td, cfg.expectile), m_td


def negatives_of(task_skill: TaskSkill, stored: dict) -> torch.Tensor:
    """Contrastive embeddings [P, D] of one stored agent's real steps of another task (target network)."""
    with torch.no_grad():
        emb, _ = task_skill(stored["own"], stored["oa"], stored["en"])             # [B, T1, D]
        return emb[stored["real"]]


def skill_losses(agent, batch, tok, negatives, gen, cfg: HissdConfig):
    """(action loss, contrastive loss, the policy unroll). negatives [P, D] or None (no other task yet:
    the contrastive loss is 0). Anchor and positive: two distinct agents (from gen) at one step t*,
    uniform over the batch's real steps, in every episode still running at t*; positive detached."""
    u = unroll_policy(agent, tok)
    dec = action_loss(u.logits, batch.actions, batch.filled)
    B, T1, N = batch.actions.shape
    if negatives is None or N < 2 or len(negatives) == 0:
        return dec, dec.new_zeros(()), u
    draw = lambda n: int(torch.randint(n, (1,), generator=gen, device=gen.device))
    t, i = draw(T1 - 1), draw(N)
    j = (i + 1 + draw(N - 1)) % N                                                  # j != i
    live = batch.filled[:, t]                                                      # [B]
    if not live.any():
        return dec, dec.new_zeros(()), u
    anchor, positive = u.emb[live, t, i], u.emb[live, t, j].detach()              # [M, D]
    return dec, contrastive_loss(anchor, positive, negatives, agent.task_skill.W), u


def planner_loss(agent, mixer, value, target_value, target_mixer, batch, tok, cfg: HissdConfig):
    """(weight * (prediction + commitment), diagnostics, the planner unroll). The weight is
    exp(td_weight * mean A) with A_t = r_t + gamma (1 - terminated_t) V_tot(skill tokens of t+1;
    target) - V_tot(tau_t), clamped at weight_max, without gradient."""
    planner = agent.planner
    plan = unroll_planner(planner, tok)                                            # [B, T1, N, ...]
    n_oa = tok.oa.shape[3]
    ally_pred, en_pred = unroll_predictor(planner.predictor, plan.skill, tok)
    ally_tgt, en_tgt = prediction_targets(batch, cfg)
    real = batch.filled[:, :-1]                                                    # [B, T]: s_{t+1} stored
    pred = prediction_loss(ally_pred, ally_tgt, en_pred, en_tgt, real)
    commit = cfg.commit_coef * commitment_loss(plan.z_e, plan.code, batch.filled)
    with torch.no_grad():
        v_tot = stairs.mix(mixer, unroll_value(value, tok)[:, :-1], batch.state_ally[:, :-1], batch.state_en[:, :-1])
        # plan.skill detached (the same values): views of a graph tensor taken under no_grad trip torch's FLOP counter
        skill_tokens = planner.by_type(planner.value_ff, plan.skill.detach(), n_oa)
        y = value_targets(target_value, target_mixer, batch, tok, skill_tokens=skill_tokens, gamma=cfg.gamma)
        m_td = stairs.td_mask(batch.filled, batch.terminated, batch.avail)
        adv = y - v_tot                                                            # [B, T]
        weight = advantage_weight(adv, m_td, cfg.td_weight, cfg.weight_max)
    info = {"pred": pred.detach(), "commit": commit.detach(), "weight": weight, "advantage": masked_mean(adv, m_td)}
    return weight * (pred + commit), info, plan
