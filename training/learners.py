"""The learners: one interface for the discrete and the continuous model and the baselines, so that
train.py's loop, evaluation and checkpoints never ask which. `learner_type` picks the learner of a
task and --algo (`QLearner`: the Q-network and mixer on the loss of §4.4; `TD3BCLearner`: the TD3+BC
actor-critic of models/stairs_td3bc.py; a baseline's learner in training/baselines.py, BASELINES), `model_config`
builds its config from --algo and --cfg, `GreedyPolicy` / `ActorPolicy` act with
the trained network in an environment, `dormant_ratio` measures §5.6's dormant-neuron ratio.
`args` below is a run's train.Args (only read: train.py imports this module, not the reverse); bad
input raises checkpoint.RunError.
"""
from __future__ import annotations

import copy
import math
from dataclasses import dataclass, fields
from typing import NamedTuple

import numpy as np
import torch

import envs
import stairs
from models import stairs_public, stairs_td3bc
from worlds import datasets
from worlds.files import RunError

# ----------------------------------------------------------------------------------------------
# configuration


def parse_overrides(items: list[str], config_type: type) -> dict:
    """KEY=VALUE strings -> typed overrides of `config_type`'s fields (a model's config dataclass);
    unknown keys name the valid ones."""
    fixed = {f.name for f in fields(stairs.TaskSizes)}                         # the task set's, not the user's
    valid = {f.name: f for f in fields(config_type) if f.name not in fixed}
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if sep and key in fixed:
            raise RunError(f"--cfg {item!r}: {key} is fixed by the task set's observations and actions, not a "
                           f"setting; valid keys: {', '.join(valid)}")
        if not sep or key not in valid:
            raise RunError(f"--cfg {item!r}: expected KEY=VALUE with KEY one of {', '.join(valid)}")
        default = valid[key].default
        try:
            if isinstance(default, bool):
                if value.lower() not in ("true", "false", "1", "0"):
                    raise ValueError
                out[key] = value.lower() in ("true", "1")
            elif isinstance(default, tuple):
                out[key] = tuple(int(v) for v in value.split(","))
            else:
                out[key] = type(default)(value) if default is not None else value
        except ValueError:
            raise RunError(f"--cfg {item!r}: cannot read {value!r} as {type(default).__name__}")
        if isinstance(out[key], float) and not math.isfinite(out[key]):
            raise RunError(f"--cfg {item!r}: {key} must be a finite number")
    return out


WIN_RATE, RETURN = ("win_rate", "win rate %", 100.0), ("return", "return", 1.0)   # (results key, label, display scale)
DORMANT_EPISODES = 64        # episodes of the dormant-neuron ratio (`dormant_ratio`): the first ones of a store
REFERENCE_SEED = 10_000      # simulator seeds REFERENCE_SEED + k: the behaviour policy's rollouts on unseen task k


def evaluation_seed(seed: int, k: int) -> int:
    """The simulator seed of a run's evaluation on its k-th task (and of the attention statistics, which
    replay the same greedy episodes): distinct per seed and task for up to 1000 tasks."""
    return seed * 1000 + k


# ----------------------------------------------------------------------------------------------
# acting in an environment


class AttnStep(NamedTuple):
    """One step of GreedyPolicy's full recording (record_steps=True), for every env and agent."""
    obs: np.ndarray                # [E, N, obs_dim] what the agents saw
    attn: list                     # per Spatial-Former layer application: [E*N, H, L, L] (cpu)
    actions: np.ndarray            # [E, N] the greedy actions taken
    active: np.ndarray             # [E] bool: the env's episode is still running at this step


class GreedyPolicy:
    """The trained agent as an envs.Policy: greedy over available actions, histories carried.
    `record_steps`: `steps` gets an AttnStep per step (every layer application, env, agent and head;
    what attention.attention_stats reads), emptied by `reset`."""

    def __init__(self, agent: stairs.StairsAgent, task: envs.Task, device, record_steps: bool = False):
        self.agent, self.task, self.device = agent, task, device
        self.record_steps, self.steps = record_steps, []

    def reset(self, n_envs: int):
        self.h_L, self.h_H = self.agent.initial_history(n_envs * self.task.n_agents, self.device)
        self.steps = []

    @torch.no_grad()
    def act(self, obs, state, avail, t, active):
        E, N = obs.shape[:2]
        x = torch.as_tensor(obs, device=self.device).reshape(E * N, -1)          # [E, N, obs] -> [E*N, obs]
        own, oa, en = self.task.split_obs(x)                                      # envs' token layout
        out = self.agent(own, oa, en, self.h_L, self.h_H, t, want_attn=self.record_steps)
        self.h_L, self.h_H = out.h_L, out.h_H
        mask = torch.as_tensor(avail, device=self.device).reshape(E * N, -1).bool()
        _, a = stairs.masked_max(out.q, mask)
        actions = a.view(E, N).cpu().numpy()                                       # [E*N] -> [E, N]
        if self.record_steps:
            self.steps.append(AttnStep(np.array(obs), [w.cpu() for w in out.attn], actions, np.array(active, bool)))
        return actions


class ActorPolicy:
    """A JointNet actor as an envs.Policy of a continuous task: one action per own joint (padded slots
    0, padded tokens masked), histories carried; the online counterpart of stairs_td3bc.joint_unroll."""

    def __init__(self, actor: stairs_td3bc.JointNet, task: envs.Task, device, norm: dict | None = None):
        self.actor, self.task, self.device, self.norm = actor, task, device, norm
        pad = np.concatenate([task.own_mask, task.other_mask], -1)                # [N, Ko + Kx]
        self.keep, self.own_mask = (torch.as_tensor(m, device=device) for m in (pad, task.own_mask))

    def reset(self, n_envs: int):
        self.h_L, self.h_H = self.actor.initial_history(n_envs * self.task.n_agents, self.device)

    @torch.no_grad()
    def act(self, obs, state, avail, t, active):
        E, N = obs.shape[:2]
        x = torch.as_tensor(obs, device=self.device)                              # [E, N, obs_dim]
        own, other = self.task.split_obs(x if self.norm is None
                                         else datasets.normalise_obs(x, self.norm))  # [E, N, Ko | Kx, 2]
        out = self.actor(own.flatten(0, 1), other.flatten(0, 1), self.h_L, self.h_H, t,   # [E*N, K, 2]
                         self.keep.repeat(E, 1))
        self.h_L, self.h_H = out.h_L, out.h_H
        return (out.q.view(E, N, -1) * self.own_mask).cpu().numpy()                # [E*N, Ko] -> [E, N, Ko]


# ----------------------------------------------------------------------------------------------
# the learners: one interface for the discrete and the continuous model and the baselines


def target_copy(net: torch.nn.Module) -> torch.nn.Module:
    """A target network: a copy of `net` whose parameters take no gradient (moved by hard copies)."""
    return copy.deepcopy(net).requires_grad_(False)


def clipped_step(opt: torch.optim.Optimizer, loss: torch.Tensor, params, grad_clip: float) -> torch.Tensor:
    """One optimiser step on `loss`, the gradient of `params` clipped to norm `grad_clip`; returns that
    norm before clipping."""
    opt.zero_grad(set_to_none=True)
    loss.backward()
    gnorm = torch.nn.utils.clip_grad_norm_(params, grad_clip)
    opt.step()
    return gnorm


def weights_state(learner) -> dict:
    """A learner's checkpoint entries: each network of `learner.weights` ({entry: name in learner.nets})
    and the one optimiser ("optimizer")."""
    return ({key: learner.nets[name].state_dict() for key, name in learner.weights.items()}
            | {"optimizer": learner.opt.state_dict()})


def load_weights_state(learner, ckpt: dict):
    """weights_state's entries back into `learner`."""
    for key, name in learner.weights.items():
        learner.nets[name].load_state_dict(ckpt[key])
    learner.opt.load_state_dict(ckpt["optimizer"])


@dataclass(frozen=True)
class TrainingConfig:
    """What a learner's update takes of the run besides its model's config (train.py makes it from its
    arguments, after checking them)."""
    precision: str = "fp32"        # the agents' compute precision (stairs.unroll): fp32 or bf16
    overlap: bool = False          # the target pass on a second thread (stairs.passes); bit-identical
    grad_clip: float = 10.0        # gradient-norm clip of each optimiser step
    target_interval: int = 80      # updates between hard copies into the target networks
    batch_size: int = 32           # episodes per update (ODIS's summary diagnoses one such batch)

    @staticmethod
    def of(args) -> "TrainingConfig":
        """These fields read from train.py's arguments."""
        return TrainingConfig(**{f.name: getattr(args, f.name) for f in fields(TrainingConfig)})


class Learner:
    """What the training loop, evaluation and checkpoints (train.py) use of a learner, and nothing else;
    every --algo's learner (`algorithms.learner_type` picks it from the task and --algo) is one. A
    learner has, besides the defaults here:

      config(args, task)   (static) its model's config from the command line's arguments (a StairsConfig
                           subclass or a baseline's own dataclass; RunError on a flag it cannot take);
      __init__(cfg, training, device)   its networks and optimisers (training: a TrainingConfig);
      cfg                  that config, saved with each checkpoint;
      policy               the network that acts in evaluation; nets, every network by name ("mixer" too);
      update(batch, gen, u)  one update, number u (0-based, counting the pre-training stage: the learner
                           knows its stage from it) -> (detached diagnostics with "loss", gradient norm);
      acting(net, task, device, norm)   (static) the policy as an envs.Policy;
      unroll(batch)        the acting network's outputs over whole episodes (the dormant-neuron ratio);
      state_dict() / load_state_dict(ckpt)   its checkpoint entries ("model" is always the acting
                           network's weights: what --eval-only reads).
    """
    metric = WIN_RATE                        # what evaluation reports (key, label, display scale)
    draws_attention = False                  # attention.json / .png show this model's token layout
    pretrain_updates = 0                     # updates of a pre-training stage before the main one
    window_period = 1                        # --window starts at a multiple of this (no periodic history)

    def parameter_counts(self) -> dict[str, int]:
        """config.json's parameter counts: the acting network's and the mixer's."""
        return {"agent": stairs.count_parameters(self.policy), "mixer": stairs.count_parameters(self.nets["mixer"])}

    def summary(self, stores: dict) -> dict:
        """The learner's own diagnostics of its final networks, for summary.json (none by default)."""
        return {}


class QLearner(Learner):
    """The discrete model (StarCraft, CN): the Q-network StairsAgent and the mixer trained on the
    loss of §4.4 (TD + regulariser), one Adam step clipped to `grad_clip` per update, a hard copy of
    both into their target networks every `target_interval` updates; acts greedily (GreedyPolicy)."""
    draws_attention = True
    weights = {"model": "agent", "mixer": "mixer", "target_model": "target_agent", "target_mixer": "target_mixer"}

    @staticmethod
    def config(args, task: envs.Task) -> stairs_public.PublicConfig:
        if args.obs_norm:
            raise RunError(f"--obs-norm: TD3+BC's normalisation is for the continuous task sets "
                           f"({', '.join(n for n, ts in envs.TASK_SETS.items() if ts.env == 'mamujoco')}), "
                           f"not {args.task_set}")
        return stairs_public.build_config(args.algo, args.public_code, **stairs.TaskSizes.of(task),
                                         **parse_overrides(args.cfg, stairs_public.PublicConfig))

    def __init__(self, cfg: stairs_public.PublicConfig, training: TrainingConfig, device):
        self.cfg, self.training = cfg, training
        agent, mixer = stairs_public.build_agent(cfg).to(device), stairs_public.build_mixer(cfg).to(device)
        self.nets = {"agent": agent, "mixer": mixer,
                     "target_agent": target_copy(agent), "target_mixer": target_copy(mixer)}
        self.policy, self.params = agent, [*agent.parameters(), *mixer.parameters()]
        self.opt = torch.optim.Adam(self.params, lr=cfg.lr)

    @property
    def window_period(self) -> int:
        return self.cfg.T_H                  # h_H's update steps (eq. 4): a window starts on one

    def update(self, batch: stairs.Batch, gen: torch.Generator, update: int) -> tuple[dict, torch.Tensor]:
        """The loss (§4.4), one clipped Adam step, and the hard target copy every `target_interval`
        updates: with `datasets.EpisodeStore.batch` the whole per-update work of the training loop (what
        tools/bench.py times)."""
        nets = self.nets
        loss, info = stairs_public.objective(nets["agent"], nets["mixer"], nets["target_agent"], nets["target_mixer"],
                                        batch, gen, precision=self.training.precision, overlap=self.training.overlap)
        gnorm = clipped_step(self.opt, loss, self.params, self.training.grad_clip)
        if (update + 1) % self.training.target_interval == 0:
            nets["target_agent"].load_state_dict(nets["agent"].state_dict())
            nets["target_mixer"].load_state_dict(nets["mixer"].state_dict())
        return info, gnorm

    @staticmethod
    def acting(net: stairs.StairsAgent, task: envs.Task, device, norm: dict | None = None) -> "GreedyPolicy":
        return GreedyPolicy(net, task, device)

    def unroll(self, batch: stairs.Batch):
        return stairs.unroll(self.policy, batch.own, batch.oa, batch.en, batch.filled.sum(1))

    def state_dict(self) -> dict:
        return weights_state(self)

    def load_state_dict(self, ckpt: dict):
        load_weights_state(self, ckpt)


class TD3BCLearner(Learner):
    """The continuous model (MaMuJoCo): the TD3+BC actor-critic of stairs_td3bc.make_td3bc_config (actor,
    twin critics with a mixer each, their targets; stairs_td3bc.build_td3bc), one stairs_td3bc.td3bc_update per
    update (critics every update, actor and targets on its own schedule, no gradient clipping: the
    critic step's gradient norm is reported); acts with the deterministic actor (ActorPolicy). Its
    checkpoint keeps every network under "nets", the actor also as "model", the mixers as "mixer"."""
    metric = RETURN

    @staticmethod
    def config(args, task: envs.Task) -> stairs_td3bc.TD3BCConfig:
        if args.public_code:
            raise RunError("--public-code: the authors' public code has no MaMuJoCo model "
                           "(models/stairs_td3bc.py docstring)")
        return stairs_td3bc.make_td3bc_config(args.algo, d_state_ally=task.d_state_ally, d_state_en=task.d_state_en,
                                        **parse_overrides(args.cfg, stairs_td3bc.TD3BCConfig))

    def __init__(self, cfg: stairs_td3bc.TD3BCConfig, training: TrainingConfig, device):
        self.cfg, self.training = cfg, training
        self.nets = stairs_td3bc.build_td3bc(cfg).to(device)
        self.policy, self.opt = self.nets["actor"], stairs_td3bc.td3bc_optimisers(self.nets)

    @property
    def window_period(self) -> int:
        return self.cfg.T_H

    def update(self, batch: stairs_td3bc.JointBatch, gen: torch.Generator, update: int) -> tuple[dict, float]:
        info = stairs_td3bc.td3bc_update(self.nets, self.opt, batch, update, gen, precision=self.training.precision)
        return info, info.pop("grad_norm")                   # the critic step's gradient norm (none is clipped)

    @staticmethod
    def acting(net: stairs_td3bc.JointNet, task: envs.Task, device, norm: dict | None = None) -> "ActorPolicy":
        return ActorPolicy(net, task, device, norm)

    def unroll(self, batch: stairs_td3bc.JointBatch):
        return stairs_td3bc.joint_unroll(self.policy, batch, batch.filled.sum(1))

    def state_dict(self) -> dict:
        return {"model": self.policy.state_dict(), "mixer": self.nets["mixer"].state_dict(),
                "nets": self.nets.state_dict(), "optimizer": {k: o.state_dict() for k, o in self.opt.items()}}

    def load_state_dict(self, ckpt: dict):
        self.nets.load_state_dict(ckpt["nets"])
        for k, o in self.opt.items():
            o.load_state_dict(ckpt["optimizer"][k])


def dormant_ratio(learner: QLearner | TD3BCLearner, store: datasets.EpisodeStore, ep, tau: float = 0.05) -> float:
    """Fraction of dormant FFN neurons of the acting network (Sokar et al. 2023):
    s_i = E|h_i| / mean_j E|h_j| <= tau."""
    acts = []
    hooks = [m.register_forward_hook(lambda mod, i, o: acts.append((mod, o.detach().abs().flatten(0, -2).mean(0))))
             for m in learner.policy.modules() if isinstance(m, torch.nn.ReLU)]
    with torch.no_grad():
        learner.unroll(store.batch(ep))
    for h in hooks:
        h.remove()
    per_mod = {}
    for mod, a in acts:
        per_mod.setdefault(mod, []).append(a)
    dormant = total = 0
    for a_list in per_mod.values():
        s = torch.stack(a_list).mean(0)
        s = s / s.mean().clamp(min=1e-12)
        dormant += int((s <= tau).sum())
        total += s.numel()
    return dormant / max(total, 1)
