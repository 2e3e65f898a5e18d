"""ODIS: offline coordination skill discovery (Zhang et al., "Discovering Generalizable Multi-agent
Coordination Skills from Multi-task Offline Data", ICLR 2023), a baseline of the STAIRS-Former paper.

Two stages, read top to bottom as the method:
  1. coordination skill discovery (the first `pretrain_steps` updates), a beta-VAE over the
     multi-task data: the skill encoder q(z^i_t | s_t, a_t) reads the global state's entities with the
     joint action and gives every agent a categorical skill over `skill_dim` skills; the action
     decoder p(a^i_t | tau^i_t, z^i_t) reconstructs the agent's action from its own observation
     history and the skill; the regulariser is the KL divergence of the skill to the uniform prior.
         L_skill = E_D[ -log p(a^i_t | tau^i_t, z^i_t) ] + beta * KL(z^i_t || U(skill_dim))
  2. the coordination policy over skills, trained offline with the skill encoder and decoder frozen:
     an observation encoder over tau^i_t gives Q_i(tau^i_t, z) for each skill (mixed into Q_tot by
     the multi-task mixer), trained by TD on the skills the frozen encoder labels the data with, a
     conservative term and the consistency term (the frozen skill head must read the data's skill
     from the observation encoder's output alone):
         L_policy = L_TD + alpha * L_cons + lambda * L_dist
     Acting: the greedy skill of Q_i, then the decoder's greedy available action given that skill.

Sources of the facts.
  The paper's text was not reachable from here beyond its abstract. A third-party summary of its
  equations (seu-wzh.github.io, 2024) gives the structure above: a beta-VAE with a uniform
  categorical prior, QMIX-style TD on skills with the greedy target skill, a consistency loss
  KL(q_hat(z | tau) || q(z | s, a)) through the state encoder's last layer, L = L_TD + alpha L_CQL +
  lambda L_c. Without the paper's own text the authors' code is the specification: ODIS as the
  STAIRS-Former repository ships it (`src/learners/multi_task/odis_learner.py`,
  `src/modules/agents/multi_task/odis_agent.py`, `src/controllers/multi_task/mt_odis_controller.py`,
  `src/config/algs/odis.yaml`, `src/config/default.yaml`, `src/config/envs/sc2_offline.yaml`, the
  decomposers, `src/mto.py`), whose agent and learner are those of the original repository
  (LAMDA-RL/ODIS) up to an unused BC option; the original's odis.yaml has depth 1 (`--cfg depth=1`).
  From the code:
  - hyper-parameters: skill_dim 3, entity_embed_dim 64, head 1, depth 2 (post-norm layers, FFN
    4 x D, a Linear(D, D) on the outputs), attn_embed_dim 8 (the skill encoder's attention), beta
    0.001, coef_conservative (alpha) 5, coef_dist (lambda) 5, pretrain_steps 15,000 (counted in
    task batches, as the trainer's updates are), double Q, mixer mt_qattn (mixing_embed_dim 32,
    hypernet_embed 64, entity_embed_dim 64, attn 8), gamma 0.99, Adam lr 5e-4 in both stages (lr,
    critic_lr) with a fresh optimiser per stage, gradient-norm clip 10, a target copy every 80 task
    batches, batch 32 episodes (the trainer's --target-interval, --grad-clip and --batch-size
    defaults are these); the main stage's 30,000 task batches (sc2_offline.yaml's t_max) are a
    trainer option, --steps 10000 on three training tasks;
  - the networks: the skill encoder embeds each ally's state with the features of its action a^i_t
    and (their StarCraft state's `state_last_action`; not in their CN world) of a^i_{t-1}, each
    enemy's state with "attacked at t", and runs one attention layer whose ally outputs give the
    skill logits; the decoder and the observation encoder are transformers over [own, allies,
    enemies, history] whose own token carries the previous action's features (obs_last_action) and
    an agent id (obs_agent_id: here an option, off, see below), and whose enemy tokens carry "I
    attacked it last step"; the decoder concatenates the skill embedding to the own token's output
    for the base-action logits and to enemy j's output for attacking j, one shared linear head whose
    mean over its outputs is the attack logit; the Q head and the skill head are linear maps of the
    own token's output;
  - the losses: the skill fed to the decoder is the soft Gumbel-softmax sample (tau = 1) and the KL
    term is computed on that sample, averaged over the skill entries (so beta weighs KL / Z); the
    decoder's cross-entropy runs over all actions (not masked to the available ones); the policy's
    skill labels are the argmax of the frozen encoder; the consistency term is the cross-entropy of
    the frozen skill head on the observation encoder's output against those labels; the
    conservative term is Q_tot(s, argmax_z Q) - Q_tot(s, z_data) (the summary names it CQL).
  Here as in the rest of the project: the entity tokens of `stairs.Batch` (any numbers of agents and
  entities), `stairs.SpatialLayer` as the transformer layer (its q/k/v projections carry biases,
  which the authors' layer has not: 3 x 64 parameters per layer), every mean over the real
  (step, agent) rows of the batch. `python -m tools.bench params` compares the parameter count with the
  authors' on the SMAC marine sizes.

Options and what is left out:
  - `agent_id` (the code: on; here off): the binary id of agent i in its own token breaks the
    permutation equivariance over agents that every model of this project has (STAIRS's tokens here
    carry none); `--cfg agent_id=true` gives the authors' input;
  - left out, the previous joint action in the mixer's state entities (the authors' mixer reads
    their StarCraft state, which holds it): the mixer here reads the state entities of stairs.Batch,
    as STAIRS's mixer does (on SMAX without the last actions; tools/bench.py params: 7 x 64 fewer);
  - left out, c_step > 1 (a skill held for c steps with c-step returns): the authors' config has 1;
  - left out, the code's normalisations that count the padding of the batch: its KL mean and its
    cross-entropy sums run over every padded slot, and its decoder cross-entropy is normalised per
    time step (the step's sum over rows / the step's real episodes, averaged over steps); here every
    term is a mean over real (step, agent) rows, and the TD term has no transition out of the
    bootstrap slot (stairs.td_mask);
  - left out, gradients of one optimiser step summed over all training tasks (the code's loop
    steps once per round of tasks; the trainer here steps on each task's batch, as for STAIRS);
  - left out, the summary's forms that the code does not have (skills sampled from q in the TD
    term, the consistency term as a KL to q's distribution, a CQL log-sum-exp).

Legend of tensor dimensions (as stairs.py)
    B   episodes in a batch               T1  time steps stored per episode (T real + 1 bootstrap)
    N   agents                            R   rows processed together
    Ka  other-agent tokens (N-1)          Ke  environment-entity tokens (enemies / landmarks)
    K   entity tokens = 1 + Ka + Ke       L   K + 1 history token
    D   embed dim (64)                    Z   skills (skill_dim, 3)
    A   actions = n_base_actions (+ Ke with entity actions)
    d_own, d_oa, d_en / d_sa, d_se        raw token / state-entity feature sizes of stairs.Batch
    d_own', d_en' / d_sa', d_se'          the same with the action features appended
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn as nn
import torch.nn.functional as F

import stairs
from models import stairs_public
from stairs import need


@dataclass(frozen=True)
class ODISConfig(stairs.TaskSizes):
    """ODIS's model and loss after the task-set sizes; defaults from the authors' `odis.yaml` /
    `default.yaml` (module docstring)."""
    # -- networks
    skill_dim: int = 3             # Z
    embed_dim: int = 64            # entity_embed_dim
    n_heads: int = 1               # head
    depth: int = 2                 # transformer layers of the decoder and the observation encoder
    ffn_mult: int = 4
    state_attn_dim: int = 8        # attn_embed_dim: query / key size of the skill encoder's attention
    last_action: bool = True       # obs_last_action: the agent's previous action as token features
    agent_id: bool = False         # obs_agent_id: agent i's id (i + 1 in id_length bits) in its own token (code: True)
    id_length: int = 4             #   (at most 2^id_length - 1 agents)
    state_last_action: bool = True  # the previous joint action in the skill encoder's ally entities (the
                                    #   authors' StarCraft state; baselines.ODISLearner.config: on SMAX only,
                                    #   whose state lacks it)
    c_step: int = 1                # steps a skill is held (only 1 here)
    # -- stage 1: skill discovery
    pretrain_steps: int = 15000
    beta: float = 0.001
    gumbel_tau: float = 1.0
    # -- stage 2: coordination policy
    coef_conservative: float = 5.0  # alpha
    coef_dist: float = 5.0          # lambda (the code's phi)
    double_q: bool = True
    gamma: float = 0.99
    lr: float = 5e-4               # both stages (lr, critic_lr)
    mixer: str = "mt_qattn"        # or STAIRS-Former's "qatten" (stairs.QattenMixer)
    mixer_dim: int = 32
    mixer_heads: int = 4           # qatten only
    mixer_entity_dim: int = 64
    mixer_attn_dim: int = 8
    hypernet_dim: int = 64

    def __post_init__(self):
        need(self.c_step == 1,
             f"c_step must be 1 (skills held for several steps are not implemented), got {self.c_step!r}")
        need(isinstance(self.skill_dim, int) and self.skill_dim >= 2,
             f"skill_dim must be an integer >= 2, got {self.skill_dim!r}")
        need(isinstance(self.depth, int) and self.depth >= 1, f"depth must be an integer >= 1, got {self.depth!r}")
        need(isinstance(self.id_length, int) and self.id_length >= 1,
             f"id_length must be an integer >= 1, got {self.id_length!r}")
        need(isinstance(self.pretrain_steps, int) and self.pretrain_steps >= 0,
             f"pretrain_steps must be an integer >= 0, got {self.pretrain_steps!r}")
        for name in ("beta", "coef_conservative", "coef_dist"):
            need(getattr(self, name) >= 0, f"{name} must be >= 0, got {getattr(self, name)!r}")
        need(self.gumbel_tau > 0, f"gumbel_tau must be > 0, got {self.gumbel_tau!r}")
        stairs_config(self)                                                   # the shared fields' checks

    @property
    def action_dims(self) -> tuple[int, int]:
        """(features of one action on the own / ally entity, on an enemy entity): the base action
        one-hot plus an "attacks" bit, and "attacks this entity" (entity actions); else one-hot, none."""
        return (self.n_base_actions + 1, 1) if self.entity_actions else (self.n_base_actions, 0)

    @property
    def token_sizes(self) -> tuple[int, int]:
        """(d_own', d_en'): the observation tokens with the features of `observation_features`."""
        d_a, d_e = self.action_dims if self.last_action else (0, 0)
        return self.d_own + d_a + (self.id_length if self.agent_id else 0), self.d_en + d_e

    @property
    def state_sizes(self) -> tuple[int, int]:
        """(d_sa', d_se'): the skill encoder's state entities with the features of `state_tokens`."""
        d_a, d_e = self.action_dims
        return self.d_state_ally + d_a * (2 if self.state_last_action else 1), self.d_state_en + d_e


def stairs_config(cfg: ODISConfig) -> stairs_public.PublicConfig:
    """The config of the shared parts: the batch checks, stairs.SpatialLayer (depth layers, no
    dual FFN, one history token), the mixer."""
    return stairs_public.PublicConfig(
        **stairs.TaskSizes.of(cfg),
        embed_dim=cfg.embed_dim, n_heads=cfg.n_heads, ffn_mult=cfg.ffn_mult, nu=(1,) * cfg.depth, dual_ffn=False,
        temporal=False, p_drop=0.0, mixer=cfg.mixer, mixer_heads=cfg.mixer_heads, mixer_dim=cfg.mixer_dim,
        mixer_entity_dim=cfg.mixer_entity_dim, mixer_attn_dim=cfg.mixer_attn_dim, hypernet_dim=cfg.hypernet_dim,
        gamma=cfg.gamma, lr=cfg.lr)


# ----------------------------------------------------------------------------------------------
# Inputs: the tokens of stairs.Batch with action features appended


def action_features(a: torch.Tensor, cfg: ODISConfig, Ke: int):
    """a [...] long -> (own features [..., d_a] = base one-hot + "attacks" bit (or the one-hot alone
    without entity actions), entity features [..., Ke, 1] "attacks entity j", or None)."""
    if not cfg.entity_actions:
        return F.one_hot(a, cfg.n_base_actions).float(), None
    onehot = F.one_hot(a, cfg.n_base_actions + Ke).float()                      # [..., A]
    base, attack = onehot[..., :cfg.n_base_actions], onehot[..., cfg.n_base_actions:]
    return torch.cat([base, attack.sum(-1, keepdim=True)], -1), attack[..., None]


def previous_actions(batch: stairs.Batch):
    """(a_{t-1} [B, T1, N] long, started [B, T1] bool: t > 0, whether there is a previous action)."""
    prev = torch.cat([torch.zeros_like(batch.actions[:, :1]), batch.actions[:, :-1]], 1)    # [B, T1, N]
    return prev, (torch.arange(prev.shape[1], device=prev.device) > 0).expand(prev.shape[:2])


def observation_features(own, en, prev, started, cfg: ODISConfig):
    """The agents' own and entity tokens with ODIS's features, for a batch or one acting step:
    own [..., N, d_own], en [..., N, Ke, d_en], prev [..., N] each agent's previous action, started
    [...] bool (False: no previous action, its features are zeros) -> own [..., N, d_own'] = [own,
    agent id (option), previous-action features], en [..., N, Ke, d_en'] = [en, "I attacked it"]."""
    N, Ke = own.shape[-2], en.shape[-2]
    parts = [own]
    if cfg.agent_id:
        need(N < 2 ** cfg.id_length, f"agent_id: {N} agents need more than id_length={cfg.id_length} bits")
        bits = ((torch.arange(1, N + 1, device=own.device)[:, None] >> torch.arange(cfg.id_length - 1, -1, -1,
                device=own.device)) & 1).to(own.dtype)                          # [N, id_length], most significant first
        parts.append(bits.expand(*own.shape[:-1], -1))
    if cfg.last_action:
        own_a, en_a = action_features(prev, cfg, Ke)                            # [..., N, d_a], [..., N, Ke, 1]
        s = started.to(own.dtype)[..., None, None]                              # [..., 1, 1]
        parts.append(own_a.to(own.dtype) * s)
        en = en if en_a is None else torch.cat([en, en_a.to(en.dtype) * s[..., None]], -1)
    return torch.cat(parts, -1), en


def observation_tokens(batch: stairs.Batch, cfg: ODISConfig):
    """The decoder's and observation encoder's tokens: own [B, T1, N, d_own'], oa [B, T1, N, Ka, d_oa],
    en [B, T1, N, Ke, d_en'] (`observation_features` with a^i_{t-1} of the batch)."""
    own, en = observation_features(batch.own, batch.en, *previous_actions(batch), cfg)
    return own, batch.oa, en


def state_tokens(batch: stairs.Batch, cfg: ODISConfig):
    """The skill encoder's entities: ally [B, T1, N, d_sa'] = [state, features of its action a^i_t, of
    its previous action a^i_{t-1} (state_last_action; zeros at t = 0)], enemy [B, T1, Ke, d_se'] =
    [state, "attacked by some agent at t"] (entity actions only)."""
    Ke, dt = batch.state_en.shape[-2], batch.state_ally.dtype
    own_a, en_a = action_features(batch.actions, cfg, Ke)                        # [B, T1, N, d_a], [B, T1, N, Ke, 1]
    parts = [batch.state_ally, own_a.to(dt)]
    if cfg.state_last_action:
        prev, started = previous_actions(batch)
        parts.append(action_features(prev, cfg, Ke)[0].to(dt) * started.to(dt)[..., None, None])
    enemy = batch.state_en if en_a is None else torch.cat([batch.state_en, (en_a.sum(2) > 0).to(dt)], -1)
    return torch.cat(parts, -1), enemy


# ----------------------------------------------------------------------------------------------
# Networks


class SkillEncoder(nn.Module):
    """q(z^i_t | s_t, a_t): linear embeddings of the state entities (with the joint action's features),
    one attention layer (queries / keys of size state_attn_dim, the embeddings as values), the allies'
    outputs -> skill logits (`skill_head`, Linear(D, Z): also the policy stage's consistency head).
    The code scores query entity j against key entity k and normalises over j; that is this attention
    with the names of W_q and W_k swapped."""

    def __init__(self, cfg: ODISConfig):
        super().__init__()
        D, (d_sa, d_se) = cfg.embed_dim, cfg.state_sizes
        self.W_sa, self.W_se = nn.Linear(d_sa, D), nn.Linear(d_se, D)
        self.W_q, self.W_k = nn.Linear(D, cfg.state_attn_dim), nn.Linear(D, cfg.state_attn_dim)
        self.skill_head = nn.Linear(D, cfg.skill_dim)

    def forward(self, ally: torch.Tensor, enemy: torch.Tensor) -> torch.Tensor:
        """ally [..., N, d_sa'], enemy [..., Ke, d_se'] -> skill logits [..., N, Z]."""
        N = ally.shape[-2]
        x = torch.cat([self.W_sa(ally), self.W_se(enemy)], -2)                  # [..., N + Ke, D]
        q, k = self.W_q(x[..., :N, :]), self.W_k(x)                            # [..., N, d], [..., N + Ke, d]
        w = (q @ k.transpose(-1, -2) / math.sqrt(q.shape[-1])).softmax(-1)     # [..., N, N + Ke]
        return self.skill_head(w @ x)                                           # [..., N, D] -> [..., N, Z]


class EntityTransformer(nn.Module):
    """The transformer over one agent's observation: linear token embeddings of own / other agents /
    entities, one history token, `depth` post-norm layers (stairs.SpatialLayer, one shared FFN), a
    Linear(D, D) on every output; the next history is the output at the history position. Steps
    through whole episodes with stairs.unroll_tokens (`embed`, `step`); subclasses give the head."""

    def __init__(self, cfg: ODISConfig):
        super().__init__()
        self.odis, self.cfg = cfg, stairs_config(cfg)                          # cfg: what unroll_tokens reads
        D, (self.d_own, self.d_en) = cfg.embed_dim, cfg.token_sizes
        self.W_own, self.W_oa, self.W_en = nn.Linear(self.d_own, D), nn.Linear(cfg.d_oa, D), nn.Linear(self.d_en, D)
        self.layers = nn.ModuleList(stairs.SpatialLayer(self.cfg) for _ in range(cfg.depth))
        self.out = nn.Linear(D, D)

    @property
    def dtype(self) -> torch.dtype:
        return self.out.weight.dtype

    def initial_history(self, R: int, device=None):
        return torch.zeros(R, self.odis.embed_dim, device=device, dtype=self.dtype), None

    def check_inputs(self, own, oa, en, *extra):
        for name, x, d in (("own", own, self.d_own), ("oa", oa, self.odis.d_oa), ("en", en, self.d_en)):
            need(x.shape[-1] == d,
                 f"{name} tokens must have {d} features (odis.observation_tokens), got {tuple(x.shape)}")
        need(own.shape[:-1] == oa.shape[:-2] == en.shape[:-2],
             f"leading dims differ: own {tuple(own.shape)}, oa {tuple(oa.shape)}, en {tuple(en.shape)}")

    def embed(self, own, oa, en):
        """own [..., d_own'], oa [..., Ka, d_oa], en [..., Ke, d_en'] -> e [..., K, D]."""
        return torch.cat([self.W_own(own).unsqueeze(-2), self.W_oa(oa), self.W_en(en)], -2)

    def encode(self, e: torch.Tensor, h: torch.Tensor):
        """e [R, K, D], h [R, D] -> (outputs [R, L, D], next history [R, D])."""
        z = torch.cat([e, h[:, None]], 1)                                       # [R, L, D]
        for layer in self.layers:
            z, _ = layer(z, None)
        z = self.out(z)
        return z, z[:, -1]


class ObsEncoder(EntityTransformer):
    """The coordination policy's trunk: tau^i_t -> the own token's output x^i_t [R, D] (read by Q_i's
    head and by the frozen skill head)."""

    def step(self, e, n_head: int, h, h_H, t: int, bias=None, want_attn: bool = False) -> stairs.AgentOut:
        z, h = self.encode(e, h)
        return stairs.AgentOut(z[:, 0], h, None, None)


class ActionDecoder(EntityTransformer):
    """p(a^i_t | tau^i_t, z^i_t): the transformer's own-token output with the skill embedding ->
    base-action logits (Linear(2D, n_base)); the logit of attacking entity j is the mean of the same
    head on entity j's output with the skill embedding. The skill rides along as a last pseudo-token
    of `embed` (its embedding W_z z) so that stairs.unroll_tokens can step it."""

    def __init__(self, cfg: ODISConfig):
        super().__init__(cfg)
        self.W_z = nn.Linear(cfg.skill_dim, cfg.embed_dim)
        self.head = nn.Linear(2 * cfg.embed_dim, cfg.n_base_actions)

    def embed(self, own, oa, en, z):
        """z [..., Z] (a one-hot or a soft skill) -> [..., K + 1, D]: the tokens, then W_z z."""
        return torch.cat([super().embed(own, oa, en), self.W_z(z).unsqueeze(-2)], -2)

    def step(self, e, n_head: int, h, h_H, t: int, bias=None, want_attn: bool = False) -> stairs.AgentOut:
        """e [R, K + 1, D], n_head = Ke -> logits [R, A]."""
        tokens, s = e[:, :-1], e[:, -1]                                         # [R, K, D], [R, D]
        z, h = self.encode(tokens, h)
        logits = self.head(torch.cat([z[:, 0], s], -1))                        # [R, n_base]
        if self.odis.entity_actions and n_head > 0:
            K = tokens.shape[1]
            ent = z[:, K - n_head:K]                                            # [R, Ke, D]
            attack = self.head(torch.cat([ent, s[:, None].expand_as(ent)], -1)).mean(-1)  # [R, Ke]
            logits = torch.cat([logits, attack], -1)                           # [R, A]
        return stairs.AgentOut(logits, h, None, None)

    def n_actions(self, Ke: int) -> int:
        return self.odis.n_base_actions + (Ke if self.odis.entity_actions else 0)


class ODISAgent(nn.Module):
    """Every network of one ODIS agent (the checkpoint's "model"): stage 1's skill encoder and action
    decoder, stage 2's observation encoder and Q head (Linear(D, Z), the code's Qnet)."""
    SKILL_PARTS = ("skill_encoder", "decoder")                                  # trained in stage 1
    POLICY_PARTS = ("obs_encoder", "q_skill")                                   # trained in stage 2 (with the mixer)

    def __init__(self, cfg: ODISConfig):
        super().__init__()
        self.cfg = cfg
        self.skill_encoder, self.decoder = SkillEncoder(cfg), ActionDecoder(cfg)
        self.obs_encoder, self.q_skill = ObsEncoder(cfg), nn.Linear(cfg.embed_dim, cfg.skill_dim)

    def parts(self, names) -> list[nn.Parameter]:
        return [p for name in names for p in getattr(self, name).parameters()]

    def skill_logits(self, batch: stairs.Batch) -> torch.Tensor:
        """q(z | s_t, a_t) logits [B, T1, N, Z]."""
        return self.skill_encoder(*state_tokens(batch, self.cfg))

    def decode(self, batch: stairs.Batch, z: torch.Tensor, n_steps: torch.Tensor,
               precision: str = "fp32") -> torch.Tensor:
        """Action logits [B, T1, N, A] of p(a | tau_t, z_t), z [B, T1, N, Z]; zero for t >= n_steps
        (`precision`: the compute precision of stairs.unroll_tokens)."""
        Ke = batch.en.shape[-2]
        return stairs.unroll_tokens(self.decoder, (*observation_tokens(batch, self.cfg), z), Ke,
                                    self.decoder.n_actions(Ke), n_steps, precision=precision)[0]

    def features(self, batch: stairs.Batch, n_steps: torch.Tensor, precision: str = "fp32") -> torch.Tensor:
        """The observation encoder's x^i_t [B, T1, N, D]; zero for t >= n_steps."""
        return stairs.unroll_tokens(self.obs_encoder, observation_tokens(batch, self.cfg), batch.en.shape[-2],
                                    self.cfg.embed_dim, n_steps, precision=precision)[0]

    def greedy_logits(self, batch: stairs.Batch) -> torch.Tensor:
        """The acting pass over a batch: the decoder's logits [B, T1, N, A] given argmax_z Q_i(tau_t, z)."""
        lens = batch.filled.sum(1)
        z = self.q_skill(self.features(batch, lens)).argmax(-1)                # [B, T1, N]
        return self.decode(batch, F.one_hot(z, self.cfg.skill_dim).to(self.q_skill.weight.dtype), lens)


def build_mixer(cfg: ODISConfig) -> nn.Module:
    """The multi-task mixer (`stairs_public.MTQattnMixer`) or STAIRS-Former's Qatten (`mixer="qatten"`)."""
    return stairs_public.build_mixer(stairs_config(cfg))


# ----------------------------------------------------------------------------------------------
# Stage 1: coordination skill discovery


def gumbel_softmax(logits: torch.Tensor, tau: float, generator: torch.Generator | None = None) -> torch.Tensor:
    """A soft Gumbel-softmax sample softmax((logits + g) / tau), g = -log(-log u), u ~ U(0, 1) drawn
    from `generator` (torch's F.gumbel_softmax draws from the global generator)."""
    u = torch.rand(logits.shape, generator=generator, device=logits.device, dtype=logits.dtype)
    g = -torch.log(-torch.log(u.clamp(min=torch.finfo(u.dtype).tiny)))
    return ((logits + g) / tau).softmax(-1)


def prior_kl(y: torch.Tensor, step_mask: torch.Tensor) -> torch.Tensor:
    """KL of the skill y [B, T, N, Z] to the uniform prior as the code computes it: the entries
    y_k (log y_k - log 1/Z), averaged over the Z entries of every real (step, agent) row (step_mask [B, T])."""
    Z = y.shape[-1]
    kl = torch.xlogy(y, y) + y * math.log(Z)                                   # [B, T, N, Z]
    m = step_mask.to(y.dtype)[..., None, None]
    return (kl * m).sum() / (m.sum() * y.shape[2] * Z).clamp(min=1.0)


def skill_loss(agent: ODISAgent, batch: stairs.Batch, generator: torch.Generator | None = None,
               precision: str = "fp32"):
    """L_skill = mean over real (t, i) of -log p(a^i_t | tau^i_t, z^i_t) + beta * prior_kl, with z^i_t
    the Gumbel-softmax sample of q(. | s_t, a_t). Returns (loss, info)."""
    cfg = agent.cfg
    lens, actions, _ = stairs.loss_inputs(batch, stairs_config(cfg), train=False)
    real = batch.filled[:, :-1]                                                 # [B, T]
    z = gumbel_softmax(agent.skill_logits(batch)[:, :-1], cfg.gumbel_tau, generator)  # [B, T, N, Z]
    logits = agent.decode(batch, torch.cat([z, torch.zeros_like(z[:, :1])], 1), lens, precision)  # [B, T1, N, A]
    nll = stairs.bc_loss(logits[:, :-1], actions[:, :-1], None, real)
    kl = prior_kl(z, real)
    loss = nll + cfg.beta * kl
    m = real.to(z.dtype)[..., None, None]
    usage = (z * m).sum((0, 1, 2)) / (m.sum() * z.shape[2]).clamp(min=1.0)    # [Z] mean skill distribution
    return loss, {"loss": loss.detach(), "dec": nll.detach(), "kl": kl.detach(),
                  **{f"skill{k}": usage[k].detach() for k in range(cfg.skill_dim)}}


# ----------------------------------------------------------------------------------------------
# Stage 2: the coordination policy over skills


def skill_labels(agent: ODISAgent, batch: stairs.Batch) -> torch.Tensor:
    """The data's skills, argmax_z q(z | s_t, a_t) of the frozen encoder: [B, T1, N] long."""
    with torch.no_grad():
        return agent.skill_logits(batch).argmax(-1)


def policy_loss(agent: ODISAgent, mixer, target_agent: ODISAgent, target_mixer, batch: stairs.Batch,
                precision: str = "fp32"):
    """L_policy = L_TD + alpha * L_cons + lambda * L_dist on the skills of `skill_labels`.

    L_TD: stairs.td_term with Q_i(tau_t, z^i_t) and the target Q_i(tau_{t+1}, z*) at z* = argmax of the
    online Q (double Q; else the target's max); L_cons: stairs.conservative_term (Q_tot at the greedy
    skills minus at the data's; every skill is always available); L_dist: the cross-entropy of the
    frozen skill head on x^i_t against z^i_t (stairs.bc_loss). Returns (loss, info)."""
    cfg = agent.cfg
    lens, _, _ = stairs.loss_inputs(batch, stairs_config(cfg), train=False)
    n_next = (lens + 1).clamp(max=batch.filled.shape[1])
    z = skill_labels(agent, batch)                                              # [B, T1, N]
    x = agent.features(batch, n_next, precision)                                # [B, T1, N, D]
    q = agent.q_skill(x)                                                        # [B, T1, N, Z]
    with torch.no_grad():
        q_tgt = target_agent.q_skill(target_agent.features(batch, n_next, precision))[:, 1:]   # [B, T, N, Z]
        if cfg.double_q:
            q_next = q_tgt.gather(-1, q[:, 1:].argmax(-1, keepdim=True)).squeeze(-1)  # [B, T, N]
        else:
            q_next = q_tgt.max(-1).values
    q_t, z_t = q[:, :-1], z[:, :-1]
    td, terms = stairs.td_term(mixer, target_mixer, batch, q_t, z_t, q_next, cfg.gamma)
    every_skill = batch._replace(avail=torch.ones_like(q, dtype=torch.bool))    # [B, T1, N, Z]
    cons = stairs.conservative_term(mixer, q_t, every_skill, terms["q_tot"])
    dist = stairs.bc_loss(agent.skill_encoder.skill_head(x[:, :-1]), z_t, None, batch.filled[:, :-1])
    loss, info = stairs.total_loss(td, cfg.coef_conservative * cons + cfg.coef_dist * dist, 1.0, terms)
    return loss, {**info, "cons": cons.detach(), "dist": dist.detach()}


# ----------------------------------------------------------------------------------------------
# Diagnostics: are the skills distinct, and does the choice of skill change what the agents do?


def label_shares(labels: torch.Tensor, real: torch.Tensor, Z: int) -> torch.Tensor:
    """labels [B, T, N] long, real [B, T] bool -> [Z] the share of the real rows labelled with each
    skill (zeros when there is no real row)."""
    counts = torch.bincount(labels[real].flatten(), minlength=Z)[:Z].float()
    return counts / counts.sum().clamp(min=1.0)


def share_entropy(shares: torch.Tensor) -> torch.Tensor:
    """The entropy of the distribution `shares` [Z] over log(Z) (natural logs, 0 log 0 = 0): in [0, 1]."""
    return -torch.xlogy(shares, shares).sum() / math.log(shares.shape[-1])


def greedy_mismatch(q: torch.Tensor, labels: torch.Tensor, real: torch.Tensor) -> torch.Tensor:
    """q [B, T, N, Z] skill values, labels [B, T, N], real [B, T] -> the share of the real rows whose
    argmax_z q is not the label."""
    m = real[..., None].expand_as(labels)
    return (q.argmax(-1) != labels)[m].float().mean() if m.any() else q.new_zeros(())


def decoder_per_skill(agent: ODISAgent, batch: stairs.Batch) -> torch.Tensor:
    """The decoder's action logits [Z, B, T1, N, A] with every one-hot skill in turn at every step
    (zero for t >= the episode's length), under no_grad."""
    Z, lens = agent.cfg.skill_dim, batch.filled.sum(1)
    dt = agent.decoder.dtype
    with torch.no_grad():
        return torch.stack([agent.decode(batch,
                                         F.one_hot(torch.full(batch.actions.shape, k, device=lens.device), Z).to(dt),
                                         lens) for k in range(Z)])


def skill_sensitivity(logits: torch.Tensor, avail: torch.Tensor, labels: torch.Tensor, real: torch.Tensor):
    """logits [Z, B, T, N, A] of `decoder_per_skill`, avail [B, T, N, A] bool, labels [B, T, N] long,
    real [B, T] bool -> (dec_skill_sens, dec_skill_tv) over the real rows (`skill_diagnostics`)."""
    _, greedy = stairs.masked_max(logits, avail.expand_as(logits))            # [Z, B, T, N]
    changed = (greedy != greedy.gather(0, labels[None]).squeeze(0)).any(0)     # [B, T, N]
    p = logits.masked_fill(~avail.expand_as(logits), torch.finfo(logits.dtype).min).softmax(-1)   # [Z, B, T, N, A]
    p_label = p.gather(0, labels[None, ..., None].expand(1, *p.shape[1:]))     # [1, B, T, N, A]
    tv = 0.5 * (p - p_label).abs().sum(-1).max(0).values                       # [B, T, N]
    m = real[..., None].expand_as(labels)
    if not m.any():
        return logits.new_zeros(()), logits.new_zeros(())
    return changed[m].float().mean(), tv[m].mean()


def skill_diagnostics(agent: ODISAgent, batch: stairs.Batch, policy: bool = True) -> dict[str, torch.Tensor]:
    """The diagnostics of one batch, {name: 0-d tensor}, as metrics.jsonl records and summary.json's
    odis_diagnostics name them; `policy`: with greedy_mismatch (the coordination policy's, whose Q
    head is untrained before the main stage).

    Every one is over the real (step, agent) rows of the batch (filled[:, :-1] x the N agents), and
    computed under torch.no_grad() from deterministic passes (no Gumbel noise, no generator), so it
    changes nothing that training computes:
      label_share{k}   the share of the rows whose label argmax_z q(z | s_t, a_t) (the skill
                       encoder's, as `skill_labels`) is skill k, k = 0 .. Z-1
      label_entropy    the entropy of those Z shares over log(Z) (natural logs): 0 when every row has
                       one skill, 1 when the skills are used equally
      greedy_mismatch  the share of the rows whose greedy skill argmax_z Q_i(tau^i_t, z) is not their
                       label (ties: the lowest skill, as torch.argmax); 0 makes the conservative term 0
      dec_skill_sens   the share of the rows where some skill k != the label, fed to the decoder as a
                       one-hot in place of the label's one-hot (the observations, previous actions and
                       history the same: the decoder's history does not depend on its skill), gives
                       another greedy available action than the label's one-hot gives; equivalently,
                       the rows where the Z one-hot skills do not all give the same greedy available
                       action. 0: the decoder ignores its skill, and no coordination policy changes
                       what the agents do (ODIS is then its decoder's behaviour cloning)
      dec_skill_tv     the mean over the rows of max_k TV(p_k, p_label), the total-variation distance
                       between the decoder's action distributions (softmax over the available
                       actions) given one-hot skill k and given the label: the graded dec_skill_sens,
                       in [0, 1]"""
    Z = agent.cfg.skill_dim
    real = batch.filled[:, :-1]                                                 # [B, T]
    with torch.no_grad():
        labels = skill_labels(agent, batch)[:, :-1]                             # [B, T, N]
        shares = label_shares(labels, real, Z)
        sens, tv = skill_sensitivity(decoder_per_skill(agent, batch)[:, :, :-1], batch.avail[:, :-1], labels, real)
        out = {**{f"label_share{k}": shares[k] for k in range(Z)}, "label_entropy": share_entropy(shares)}
        if policy:
            q = agent.q_skill(agent.features(batch, batch.filled.sum(1)))[:, :-1]   # [B, T, N, Z]
            out["greedy_mismatch"] = greedy_mismatch(q, labels, real)
        return {**out, "dec_skill_sens": sens, "dec_skill_tv": tv}
