"""STAIRS-Former for continuous control: MaMuJoCo HalfCheetah with TD3+BC (appendix "MaMuJoCo").

The appendix says only: joints are tokens of (qpos, qvel), "the first tokens up to the number of
joints assigned to the agent are treated as the agent's own observations and the remaining tokens
correspond to observations of other agents", TD3+BC (Fujimoto & Gu 2021), "the same hyper-parameters
as SMAC". This module is the project's reading of it; the trunk (embeddings, Spatial-Former with its
recursion and dual FFN, T_H-periodic GRU, token dropout, Qatten) is the discrete model's in
`stairs.py`. Dimensions as in the legend of `stairs.py`, with Ko, Kx the own / other joint tokens
of an agent (padded per batch to the largest count).
    tokens   one per joint, (qpos, qvel); an agent's own tokens are its own joints (k_own >= 1, the
             discrete model has one), the others the joints it observes (agent_obsk = 1), then the
             history tokens. W_own embeds own joints, W_oa the others (eq. 2); the trunk is
             `stairs.SpatioTemporal` and token dropout `stairs.token_keep_mask(n_own=Ko)`: dropout
             never drops an own joint (the action heads live there), as the discrete model never
             drops its own token.
    actor    `JointNet`: a_j = tanh(Linear(D, 1)) of own token j's final embedding, one per own joint.
    critic   a second JointNet whose own tokens carry the joint's action, (qpos, qvel, a_j);
             Q_i = Linear(D, 1) of the mean of the own-joint outputs (not of h_L: the actions enter
             through the own tokens, whose outputs are the most direct path from a_j to Q_i; the
             mean keeps Q_i's scale independent of the joint count, and it is the same per-token
             head as the actor's). Its histories are built from the dataset's actions; Q(tau_t, a')
             of another action (the policy's, the smoothed target's) is evaluated on the same history
             (`stairs.unroll_tokens(alt=...)`). Twin critics (TD3), each with its own mixer.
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
    configs  "stairs", the ablations and "updet-bc" (UPDeT + TD3+BC, the appendix's baseline:
             UPDeT-m's architecture, TD3+BC's loss). The public code's options (`stairs_public`)
             have no MaMuJoCo counterpart and are refused.
"""
from __future__ import annotations

import contextlib
import copy
from dataclasses import dataclass, fields
from typing import NamedTuple

import torch
import torch.nn as nn

import stairs
from stairs import AgentOut, StairsConfig, mix, td_mask, td_targets

# the configurations of `make_td3bc_config`: STAIRS, the ablations and UPDeT + TD3+BC
TD3BC_ALGOS = stairs.ALGOS[:-1] + ("updet-bc",)
ALL_ALGOS = tuple(dict.fromkeys(stairs.ALGOS + TD3BC_ALGOS))   # every --algo: STAIRS, ablations, baselines
UPDET_BC = {k: v for k, v in stairs.ABLATIONS["updet-m"].items() if k not in ("regulariser", "lam")}
JOINT_FEATURES = 2                          # a MaMuJoCo joint token: (qpos, qvel)


@dataclass(frozen=True)
class TD3BCConfig(StairsConfig):
    """The continuous model's config: StairsConfig's fields (trunk, mixer, gamma, lr) and TD3+BC's."""
    action_space: str = "continuous"  # what a checkpoint's config record says of its model
    alpha: float = 2.5             # TD3+BC: lambda = alpha / mean |Q_tot|
    policy_noise: float = 0.2      # target policy smoothing: std of the noise on the target action ...
    noise_clip: float = 0.5        # ... clipped to [-noise_clip, noise_clip]
    policy_delay: int = 2          # one actor (and target) update every policy_delay critic updates
    target_update: str = "polyak"  # "polyak" (TD3: target <- polyak * online + (1 - polyak) * target)
    polyak: float = 0.005          #   | "hard" (the SMAC model's copy every target_interval critic updates)
    target_interval: int = 80

    def __post_init__(self):
        stairs.check_config(self, entities=False)                   # joint tokens: no entity actions
        check_td3bc_config(self)


def make_td3bc_config(algo: str = "stairs", **kw) -> TD3BCConfig:
    """The continuous-control model of the MaMuJoCo appendix: joint tokens (qpos, qvel), actor-critic
    TD3+BC, the SMAC hyper-parameters (the appendix: "the same as those used in SMAC"). `algo` is
    STAIRS, an ablation or "updet-bc" (UPDeT + TD3+BC, the appendix's baseline: UPDeT-m's
    architecture with TD3+BC's loss). `kw`: the task-set sizes (d_state_ally, d_state_en) and overrides."""
    if algo not in TD3BC_ALGOS:
        raise ValueError(f"unknown continuous-control algo {algo!r}; valid: {', '.join(TD3BC_ALGOS)}")
    valid = [f.name for f in fields(TD3BCConfig)]
    unknown = [k for k in kw if k not in valid]
    stairs.need(not unknown, f"the continuous model has no option {', '.join(unknown)} (the public code's options "
                "are the discrete model's, stairs_public); valid: " + ", ".join(valid))
    base = dict(d_own=JOINT_FEATURES, d_oa=JOINT_FEATURES, d_en=0, n_base_actions=0, entity_actions=False)
    return TD3BCConfig(**{**base, **(UPDET_BC if algo == "updet-bc" else stairs.ABLATIONS[algo]), **kw})


class JointNet(stairs.SpatioTemporal):
    """A STAIRS network over joint tokens (appendix "MaMuJoCo"): the agent's own joints (k_own >= 1
    tokens, embedded by W_own) and the other joints it observes (W_oa), each (qpos, qvel), plus the
    history tokens; the trunk is the discrete model's (`stairs.SpatioTemporal`). One scalar per own-joint
    token, read from its final embedding by one Linear(D, 1):
      actor  (critic=False): a_j = tanh(Linear(D, 1)(out_j)), the action of joint j, in [-1, 1];
      critic (critic=True):  the own tokens carry the joint's action as a third feature
             (qpos, qvel, a_j); u_j = Linear(D, 1)(out_j) and Q_i = mean of u_j over the agent's
             own joints (`agent_q`), i.e. Linear(D, 1) of the mean of the own-joint outputs."""

    def __init__(self, cfg: StairsConfig, critic: bool = False):
        stairs.check_paper(cfg, "agent", "JointNet")                  # the paper's trunk, no other option
        D = cfg.embed_dim
        super().__init__(cfg, dict(W_own=nn.Linear(cfg.d_own + int(critic), D), W_oa=nn.Linear(cfg.d_oa, D)))
        self.critic = critic
        self.head = nn.Linear(D, 1)

    def embed(self, own, other):
        """eq. (2). own [..., Ko, d_own (+1)], other [..., Kx, d_oa] -> e [..., Ko + Kx, D]."""
        return torch.cat([self.W_own(own), self.W_oa(other)], -2)

    def check_inputs(self, own, other):
        check_joint_tokens(self, own, other)

    def step(self, e: torch.Tensor, n_own: int, h_L, h_H, t: int, bias: torch.Tensor | None = None,
             want_attn: bool = False) -> AgentOut:
        """One time step for R rows (`stairs.SpatioTemporal.encode`); the first n_own tokens of e are the own
        joints. Returns AgentOut whose q [R, n_own] holds the actions (actor) or u_j (critic)."""
        out, h_L, h_H, attns = self.encode(e, h_L, h_H, t, bias, want_attn)
        u = self.head(out[:, :n_own]).squeeze(-1)                              # [R, Ko]
        return AgentOut(u if self.critic else torch.tanh(u), h_L, h_H, attns)

    def forward(self, own, other, h_L, h_H, t: int, keep=None, want_attn: bool = False) -> AgentOut:
        """One step from raw tokens: own [R, Ko, d], other [R, Kx, d_oa] -> AgentOut (q [R, Ko])."""
        self.check_inputs(own, other)
        bias = None if keep is None else self.attention_bias(keep)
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


def joint_unroll(net: JointNet, batch: JointBatch, n_steps: torch.Tensor, keep: torch.Tensor | None = None,
                 actions: torch.Tensor | None = None, alt_actions: torch.Tensor | None = None,
                 precision: str = "fp32"):
    """`stairs.unroll_tokens` of a JointNet over a JointBatch, padded token slots masked out (keep = False,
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
    out, out_alt = stairs.unroll_tokens(net, (own, batch.other), Ko, Ko, n_steps, keep, precision, alt)
    m = batch.own_mask[:, None].to(out.dtype)                                   # [B, 1, N, Ko]
    return out * m, (None if out_alt is None else out_alt * m)


def agent_q(u: torch.Tensor, own_mask: torch.Tensor) -> torch.Tensor:
    """Q_i = mean of the critic's u_j over agent i's real own joints: u [B, T1, N, Ko] -> [B, T1, N]."""
    m = own_mask[:, None].to(u.dtype)                                           # [B, 1, N, Ko]
    return (u * m).sum(-1) / m.sum(-1)


def joint_dropout(batch: JointBatch, cfg: StairsConfig, generator=None) -> torch.Tensor:
    """§4.3 token dropout of the joint tokens: keep [B, T1, N, Ko + Kx]; own joints always kept."""
    B, T1, N, Ko = batch.actions.shape
    return stairs.token_keep_mask((B, T1, N), batch.other.shape[-2], 0, cfg.p_drop, None, generator,
                           batch.own.device, n_own=Ko)


def smoothing_noise(shape, cfg: TD3BCConfig, generator=None, device=None, dtype=None) -> torch.Tensor:
    """TD3's target policy smoothing noise: clip(N(0, policy_noise^2), -noise_clip, noise_clip)."""
    noise = torch.randn(*shape, generator=generator, device=device, dtype=dtype) * cfg.policy_noise
    return noise.clamp(-cfg.noise_clip, cfg.noise_clip)


def build_td3bc(cfg: TD3BCConfig) -> nn.ModuleDict:
    """The TD3+BC networks: actor, twin critics with one mixer each, and a target copy of each
    (`target_actor`, `target_critic`, `target_mixer`; no autograd). cfg was validated when it was made."""
    stairs.need(isinstance(cfg, TD3BCConfig),
                f"the continuous model needs a TD3BCConfig (make_td3bc_config), got {type(cfg).__name__}")
    nets = nn.ModuleDict(dict(actor=JointNet(cfg), critic=nn.ModuleList(JointNet(cfg, critic=True) for _ in range(2)),
                              mixer=nn.ModuleList(stairs.make_mixer(cfg) for _ in range(2))))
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
    """TD3's critic loss with the mixer (§4.4 TD term): sum over the twins k of the mean over TD steps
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


def gradient_norm(params) -> torch.Tensor:
    """The 2-norm of the gradients of `params` taken together (those without a gradient left out)."""
    with torch.no_grad():
        norms = [torch.linalg.vector_norm(p.grad.float()) for p in params if p.grad is not None]
        return torch.linalg.vector_norm(torch.stack(norms)) if norms else torch.tensor(0.0)


def td3bc_update(nets: nn.ModuleDict, opts: dict, batch: JointBatch, update: int,
                 generator: torch.Generator | None = None, precision: str = "fp32") -> dict:
    """Update number `update` (0, 1, ...) of TD3+BC: one critic step; on every policy_delay-th update
    ((update + 1) % policy_delay == 0) one actor step and, with target_update "polyak", the soft
    update of every target network; with "hard" a copy of all of them every target_interval updates.
    Returns the diagnostics of both losses: "loss" and "td" the critic loss, "reg" the BC term (NaN on
    an update without an actor step), "actor_loss", "q_taken", "q_pi", "target", "lambda", and
    "grad_norm", the norm of the critic step's gradient (TD3+BC clips no gradient; read, not changed)."""
    cfg = nets["actor"].cfg
    loss, info = critic_loss(nets, batch, generator, precision=precision)
    nan = torch.full_like(loss.detach(), float("nan"))
    info.update(loss=info["td"], reg=nan, actor_loss=nan, q_pi=nan, **{"lambda": nan})
    opts["critic"].zero_grad(set_to_none=True)
    loss.backward()
    info["grad_norm"] = gradient_norm(p for g in opts["critic"].param_groups for p in g["params"])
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


# ----------------------------------------------------------------------------------------------
# Validation: every check of this module, each a ValueError naming the problem


def check_td3bc_config(c: TD3BCConfig):
    """The config fields of TD3+BC (the trunk's: `stairs.check_config`, run when a config is made)."""
    need = stairs.need
    need(c.action_space == "continuous", f"the TD3+BC model needs action_space='continuous', got {c.action_space!r}")
    need(isinstance(c.policy_delay, int) and c.policy_delay >= 1,
         f"policy_delay must be an integer >= 1, got {c.policy_delay!r}")
    need(c.target_update in ("polyak", "hard"), f"target_update must be 'polyak' or 'hard', got {c.target_update!r}")
    need(0.0 < c.polyak <= 1.0, f"polyak must be in (0, 1], got {c.polyak!r}")
    need(c.policy_noise >= 0 and c.noise_clip >= 0,
         f"policy_noise and noise_clip must be >= 0, got {c.policy_noise!r}, {c.noise_clip!r}")
    need(c.regulariser == "bc", "the continuous model's regulariser is TD3+BC's (regulariser='bc'); "
         "'conservative' is discrete only")


def check_joint_tokens(net: JointNet, own, other):
    """Ranks, token counts and feature sizes of the raw tokens of `JointNet.embed`."""
    for name, x, d in (("own", own, net.W_own.in_features), ("other", other, net.cfg.d_oa)):
        if x.dim() < 3 or x.shape[-1] != d:
            raise ValueError(f"{name} must have shape [..., K, {d}] (joint tokens of {d} features"
                             f"{', the last the action' if name == 'own' and net.critic else ''}), "
                             f"got {tuple(x.shape)}")
    if own.shape[:-2] != other.shape[:-2]:
        raise ValueError(f"leading dims differ: own {tuple(own.shape)}, other {tuple(other.shape)}")
    if own.shape[-2] < 1:
        raise ValueError("own must hold at least one joint token (the action heads live there)")


JOINT_LAYOUT = {
    "own": (("B", "T1", "N", "Ko", "d_own"), "float"), "other": (("B", "T1", "N", "Kx", "d_oa"), "float"),
    "own_mask": (("B", "N", "Ko"), "bool"), "other_mask": (("B", "N", "Kx"), "bool"),
    "state_ally": (("B", "T1", "N", "d_sa"), "float"), "state_en": (("B", "T1", "Ke", "d_se"), "float"),
    "actions": (("B", "T1", "N", "Ko"), "float"), "reward": (("B", "T1"), "float"),
    "terminated": (("B", "T1"), "bool"), "filled": (("B", "T1"), "bool"), "observed": (("B", "T1"), "bool"),
}


def check_joint_batch(batch: JointBatch, cfg: StairsConfig):
    """`stairs.check_fields` over JOINT_LAYOUT (d_own = d_oa = cfg's joint features, d_sa / d_se the mixer's),
    then: every agent owns at least one joint, and actions lie in [-1, 1] on real steps and joints."""
    sizes = {"d_own": cfg.d_own, "d_oa": cfg.d_oa}
    sizes.update({k: d for k, d in (("d_sa", cfg.d_state_ally), ("d_se", cfg.d_state_en)) if d >= 1})
    stairs.check_fields(batch, JOINT_LAYOUT, sizes)
    if not batch.own_mask.any(-1).all():
        raise ValueError("JointBatch.own_mask: every agent must own at least one joint (an all-False row)")
    real = batch.actions[batch.filled[..., None, None] & batch.own_mask[:, None]]
    if real.numel() and float(real.abs().max()) > 1.0:
        raise ValueError(f"actions must be in [-1, 1] on real steps and joints, got range "
                         f"[{float(real.min()):.3g}, {float(real.max()):.3g}]")
