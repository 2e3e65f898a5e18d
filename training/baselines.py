"""The trainer side of the paper's two baselines, ODIS (models/odis.py) and HiSSD (models/hissd.py), and of behaviour
cloning (BC-T, models/bc.py): their learners in training/learners.py's interface (the config from a run's arguments, the
networks and optimisers, the stages and optimiser steps of `update`, the checkpoint entries) and their
acting policies (envs.Policy). models/odis.py, models/hissd.py and models/bc.py hold the methods themselves (networks
and losses) and do no training.
`args` below is a run's train.Args (only read); bad input raises checkpoint.RunError.
"""
from __future__ import annotations

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

import envs
import stairs
from models import bc, hissd, odis, stairs_public
from training import learners
from worlds.files import RunError

# ----------------------------------------------------------------------------------------------
# ODIS: the skill discovery stage, then the coordination policy over skills


class SkillPolicy:
    """The trained ODIS agent as an envs.Policy: at every step the greedy skill of Q_i(tau^i_t, .),
    then the decoder's greedy available action given that skill; both histories and the previous
    actions (the token features) carried."""

    def __init__(self, agent: odis.ODISAgent, task: envs.Task, device):
        self.agent, self.task, self.device = agent, task, device

    def reset(self, n_envs: int):
        R = n_envs * self.task.n_agents
        self.h_obs, _ = self.agent.obs_encoder.initial_history(R, self.device)
        self.h_dec, _ = self.agent.decoder.initial_history(R, self.device)
        self.prev = None                                                        # [R] actions of step t-1

    @torch.no_grad()
    def act(self, obs, state, avail, t, active):
        E, N = obs.shape[:2]
        cfg, Ke = self.agent.cfg, self.task.n_entities
        own, oa, en = self.task.split_obs(torch.as_tensor(obs, device=self.device))   # [E, N, ...] each
        prev = torch.zeros(E, N, dtype=torch.long, device=self.device) if self.prev is None else self.prev.view(E, N)
        own, en = odis.observation_features(own, en, prev,
                                            torch.full((E,), self.prev is not None, device=self.device), cfg)
        own, oa, en = own.flatten(0, 1), oa.flatten(0, 1), en.flatten(0, 1)    # [E, N, ...] -> [R, ...]
        out = self.agent.obs_encoder.step(self.agent.obs_encoder.embed(own, oa, en), Ke, self.h_obs, None, t)
        self.h_obs = out.h_L
        z = F.one_hot(self.agent.q_skill(out.q).argmax(-1), cfg.skill_dim).to(out.q.dtype)   # [R, Z]
        dec = self.agent.decoder.step(self.agent.decoder.embed(own, oa, en, z), Ke, self.h_dec, None, t)
        self.h_dec = dec.h_L
        mask = torch.as_tensor(avail, device=self.device).reshape(E * N, -1).bool()
        _, a = stairs.masked_max(dec.q, mask)                                   # [R]
        self.prev = a
        return a.view(E, N).cpu().numpy()                                       # [R] -> [E, N]


class ODISLearner(learners.Learner):
    """ODIS in the trainer: updates 0 .. pretrain_updates-1 are stage 1 (odis.skill_loss, Adam on the skill
    encoder and the decoder), later ones stage 2 (odis.policy_loss, a second Adam on the observation
    encoder, Q head and mixer; the stage-1 networks frozen; hard target copies every
    `target_interval` updates counted from the stage's start). Each step is clipped to `grad_clip`.
    Every DIAGNOSE_EVERY-th update and the pre-training stage's last add odis.skill_diagnostics of the
    networks before the step to the info (greedy_mismatch in the main stage only), and `summary` gives
    them of the final networks, for summary.json."""
    weights = {"model": "agent", "mixer": "mixer", "target_model": "target_agent", "target_mixer": "target_mixer"}
    DIAGNOSE_EVERY = 20     # train.LOG_EVERY: the updates whose records are logged carry odis.skill_diagnostics

    @staticmethod
    def config(args, task: envs.Task) -> odis.ODISConfig:
        if args.public_code:
            raise RunError("--public-code selects STAIRS-Former's public-code variants; ODIS has none "
                           "(models/odis.py docstring)")
        if args.obs_norm:
            raise RunError("--obs-norm: TD3+BC's normalisation is for the continuous task sets, not --algo odis")
        if args.overlap:
            raise RunError("--overlap: the second-thread target pass is STAIRS's (stairs.passes), not --algo odis's")
        # the authors' StarCraft state holds the previous joint action: SMAX's lacks it (added here), the real
        # SMAC's has it (smac folds it into the state entities); their CN world's state has none
        world = {"state_last_action": task.env == "smax"}
        return odis.ODISConfig(**stairs.TaskSizes.of(task),
                               **{**world, **learners.parse_overrides(args.cfg, odis.ODISConfig)})

    def __init__(self, cfg: odis.ODISConfig, training: learners.TrainingConfig, device):
        self.cfg, self.training = cfg, training
        agent, mixer = odis.ODISAgent(cfg).to(device), odis.build_mixer(cfg).to(device)
        self.nets = nn.ModuleDict({"agent": agent, "mixer": mixer, "target_agent": learners.target_copy(agent),
                                   "target_mixer": learners.target_copy(mixer)})
        self.policy, self.pretrain_updates = agent, cfg.pretrain_steps
        self.params = {"pretrain": agent.parts(odis.ODISAgent.SKILL_PARTS),
                       "train": agent.parts(odis.ODISAgent.POLICY_PARTS) + list(mixer.parameters())}
        self.opt = {stage: torch.optim.Adam(ps, lr=cfg.lr) for stage, ps in self.params.items()}

    def update(self, batch: stairs.Batch, gen: torch.Generator, update: int) -> tuple[dict, torch.Tensor]:
        nets = self.nets
        stage = "pretrain" if update < self.pretrain_updates else "train"
        diag = {}
        if (update + 1) % self.DIAGNOSE_EVERY == 0 or update + 1 == self.pretrain_updates:
            diag = odis.skill_diagnostics(nets["agent"], batch, policy=stage == "train")   # before the step, no RNG
        if stage == "pretrain":
            loss, info = odis.skill_loss(nets["agent"], batch, gen, self.training.precision)
        else:
            for p in self.params["pretrain"]:                                   # stage 1's networks are frozen
                p.requires_grad_(False)
                p.grad = None
            loss, info = odis.policy_loss(nets["agent"], nets["mixer"], nets["target_agent"], nets["target_mixer"],
                                          batch, self.training.precision)
        gnorm = learners.clipped_step(self.opt[stage], loss, self.params[stage], self.training.grad_clip)
        if stage == "train" and (update - self.pretrain_updates + 1) % self.training.target_interval == 0:
            nets["target_agent"].load_state_dict(nets["agent"].state_dict())
            nets["target_mixer"].load_state_dict(nets["mixer"].state_dict())
        return {**info, **diag}, gnorm

    def summary(self, stores: dict) -> dict:
        """summary.json's odis_diagnostics: odis.skill_diagnostics of the final networks on the first
        `batch_size` episodes of each training task's store (no sampling), {task: {name: value}}, the
        label shares as one list."""
        out = {}
        for name, store in stores.items():
            d = {k: float(v) for k, v in odis.skill_diagnostics(
                self.nets["agent"], store.batch(np.arange(min(self.training.batch_size, len(store))))).items()}
            shares = [d.pop(f"label_share{k}") for k in range(self.cfg.skill_dim)]
            out[name] = {"label_share": shares, **d}
        return {"odis_diagnostics": out}

    @staticmethod
    def acting(net: odis.ODISAgent, task: envs.Task, device, norm: dict | None = None) -> SkillPolicy:
        return SkillPolicy(net, task, device)

    def unroll(self, batch: stairs.Batch):
        return self.policy.greedy_logits(batch)

    def state_dict(self) -> dict:
        return ({key: self.nets[name].state_dict() for key, name in self.weights.items()}
                | {"optimizer": {stage: o.state_dict() for stage, o in self.opt.items()}})

    def load_state_dict(self, ckpt: dict):
        for key, name in self.weights.items():
            self.nets[name].load_state_dict(ckpt[key])
        for stage, o in self.opt.items():
            o.load_state_dict(ckpt["optimizer"][stage])


# ----------------------------------------------------------------------------------------------
# HiSSD: three optimiser steps per update (skill, value, planner)


def task_key(batch: stairs.Batch) -> str:
    """The task of a batch as its agent and entity counts, "N,Ke" (the contrastive negatives' key)."""
    return f"{batch.actions.shape[2]},{batch.en.shape[3]}"


class HissdLearner(learners.Learner):
    """HiSSD in the trainer: `update` on one task's batch (models/hissd.py's docstring: stages and steps; it returns
    the skill step's gradient norm, the value and planner steps' are in its diagnostics), greedy acting
    (`HissdPolicy`), checkpoint entries of plain tensors (the contrastive negatives: one stored agent's
    tokens of each task's last batch)."""
    @staticmethod
    def config(args, task: envs.Task) -> hissd.HissdConfig:
        if args.public_code:
            raise RunError("--public-code: the STAIRS authors' public-code variants are for --algo stairs and its "
                           "ablations, not hissd (whose defaults are its authors' already)")
        if args.obs_norm:
            raise RunError("--obs-norm: TD3+BC's normalisation is for the continuous task sets, not hissd")
        if args.overlap:
            raise RunError("--overlap: the second-thread target pass is STAIRS's (stairs.passes), not --algo hissd's")
        if args.precision != "fp32":
            raise RunError(f"--precision {args.precision}: --algo hissd runs in fp32 only (its unrolls take no "
                           f"compute precision); valid: fp32")
        if task.continuous:
            raise RunError(f"--algo hissd: HiSSD is a discrete-action method (StarCraft, CN); {task.name} "
                           f"({task.env}) has continuous actions")
        return hissd.HissdConfig(**stairs.TaskSizes.of(task), **learners.parse_overrides(args.cfg, hissd.HissdConfig))

    def __init__(self, cfg: hissd.HissdConfig, training: learners.TrainingConfig, device):
        self.cfg, self.training = cfg, training
        agent, value = hissd.HissdAgent(cfg).to(device), hissd.ValueNet(cfg).to(device)
        mixer = stairs_public.MTQattnMixer(hissd.layer_config(cfg)).to(device)
        targets = {"target_task_skill": learners.target_copy(agent.task_skill),
                   "target_value": learners.target_copy(value), "target_mixer": learners.target_copy(mixer)}
        self.nets = {"agent": agent, "value": value, "mixer": mixer, **targets}
        self.policy, self.pretrain_updates = agent, cfg.pretrain_steps
        self.params = [*agent.parameters(), *value.parameters(), *mixer.parameters()]
        self.opt = torch.optim.AdamW(self.params, lr=cfg.lr, weight_decay=cfg.weight_decay)
        self.pre_opt = torch.optim.AdamW(self.params, lr=cfg.pretrain_lr, weight_decay=cfg.weight_decay)
        self.stored: dict[str, dict] = {}                                         # task key -> stored agent tokens

    def step(self, opt, loss) -> torch.Tensor:
        return learners.clipped_step(opt, loss, self.params, self.training.grad_clip)

    def negatives(self, key: str) -> torch.Tensor | None:
        """The target task skill's embeddings of the stored agents of every other task, [P, D] (None if none)."""
        others = [hissd.negatives_of(self.nets["target_task_skill"], s) for k, s in self.stored.items() if k != key]
        return torch.cat(others) if others else None

    def store(self, key: str, tok: hissd.Tokens, batch: stairs.Batch, gen: torch.Generator):
        """Keep one random agent's tokens of this batch as the task's future negatives."""
        k = int(torch.randint(batch.actions.shape[2], (1,), generator=gen, device=gen.device))
        self.stored[key] = {"own": tok.own[:, :, k].detach(), "oa": tok.oa[:, :, k].detach(),
                            "en": tok.en[:, :, k].detach(), "real": batch.filled.clone()}

    def update(self, batch: stairs.Batch, gen: torch.Generator, update: int):
        cfg, nets = self.cfg, self.nets
        stairs.check_batch(batch, hissd.layer_config(cfg))
        batch = hissd.by_length(batch)
        agent, tok, key = nets["agent"], hissd.batch_tokens(batch, cfg), task_key(batch)
        codebook = agent.planner.codebook
        pretrain = update < self.pretrain_updates
        # (1) skill step: action loss (+ beta * contrastive loss in the main stage)
        dec, ssl, u = hissd.skill_losses(agent, batch, tok, None if pretrain else self.negatives(key), gen, cfg)
        gnorm = self.step(self.pre_opt if pretrain else self.opt, dec + cfg.beta * ssl)
        real = batch.filled[:, :, None, None].expand_as(u.idx)                     # [B, T1, N, K]
        codebook.ema_update(u.z_e.detach()[real], u.idx[real])
        info = {"loss": (dec + cfg.beta * ssl).detach(), "dec": dec.detach(), "ssl": ssl.detach(),
                "codes_used": torch.tensor(float(u.idx[real].unique().numel()))}
        if pretrain:
            return info, gnorm
        self.store(key, tok, batch, gen)
        # (2) value step
        v_loss, _ = hissd.value_loss(nets["value"], nets["mixer"], nets["target_value"], nets["target_mixer"],
                                     batch, tok, cfg)
        gnorm_v = self.step(self.opt, v_loss)
        # (3) planner step
        p_loss, p_info, plan = hissd.planner_loss(agent, nets["mixer"], nets["value"], nets["target_value"],
                                            nets["target_mixer"], batch, tok, cfg)
        gnorm_p = self.step(self.opt, p_loss)
        codebook.ema_update(plan.z_e.detach()[real], plan.idx[real])
        if (update - self.pretrain_updates + 1) % self.training.target_interval == 0:
            nets["target_task_skill"].load_state_dict(agent.task_skill.state_dict())
            nets["target_value"].load_state_dict(nets["value"].state_dict())
            nets["target_mixer"].load_state_dict(nets["mixer"].state_dict())
        info.update(loss=info["loss"] + v_loss.detach() + p_loss.detach(), td=v_loss.detach(),
                    planner=p_loss.detach(), grad_norm_value=gnorm_v, grad_norm_planner=gnorm_p, **p_info)
        return info, gnorm

    @staticmethod
    def acting(net: hissd.HissdAgent, task: envs.Task, device, norm: dict | None = None) -> "HissdPolicy":
        return HissdPolicy(net, task, device)

    def unroll(self, batch: stairs.Batch) -> torch.Tensor:
        """The acting network's logits over a batch, [B, T1, N, A]."""
        return hissd.unroll_policy(self.policy, hissd.batch_tokens(batch, self.cfg)).logits

    def state_dict(self) -> dict:
        return {"model": self.policy.state_dict(), "mixer": self.nets["mixer"].state_dict(),
                "nets": {k: v.state_dict() for k, v in self.nets.items()},
                "optimizer": {"main": self.opt.state_dict(), "pretrain": self.pre_opt.state_dict()},
                "stored": self.stored}

    def load_state_dict(self, ckpt: dict):
        for k, v in self.nets.items():
            v.load_state_dict(ckpt["nets"][k])
        self.opt.load_state_dict(ckpt["optimizer"]["main"])
        self.pre_opt.load_state_dict(ckpt["optimizer"]["pretrain"])
        self.stored = dict(ckpt["stored"])


class HissdPolicy:
    """The trained agent as an envs.Policy: greedy over available actions of the controller's
    logits; planner and controller histories and the previous actions carried."""

    def __init__(self, agent: hissd.HissdAgent, task: envs.Task, device):
        self.agent, self.task, self.device = agent, task, device

    def reset(self, n_envs: int):
        R = n_envs * self.task.n_agents
        self.h_plan, self.h_dec = self.agent.initial_history(R, self.device)
        self.prev = torch.full((R,), -1, dtype=torch.long, device=self.device)

    @torch.no_grad()
    def act(self, obs, state, avail, t, active):
        E, N = obs.shape[:2]
        # [E, N, obs] -> [E*N, obs]
        x = torch.as_tensor(obs, device=self.device, dtype=torch.float32).reshape(E * N, -1)
        own, oa, en = self.task.split_obs(x)
        own, en = hissd.with_last_action(own, en, self.prev, self.agent.cfg)
        q, plan, self.h_dec, _ = self.agent.step(own, oa, en, self.h_plan, self.h_dec)
        self.h_plan = plan.h
        mask = torch.as_tensor(np.asarray(avail), device=self.device).reshape(E * N, -1).bool()
        _, a = stairs.masked_max(q, mask)
        self.prev = a
        return a.view(E, N).cpu().numpy()                                           # [E*N] -> [E, N]


# ----------------------------------------------------------------------------------------------
# BC-T: behaviour cloning with the entity transformer (models/bc.py), one Adam step per update


class BCLearner(learners.Learner):
    """BC-T in the trainer: the policy (UPDeT-m's StairsAgent, bc.agent_config) trained by bc.bc_loss, one
    Adam step clipped to `grad_clip` per update; no mixer (`nets["mixer"]` is an empty module, 0
    parameters, so that config.json's count and the checkpoint's "mixer" entry exist), no target network,
    no pre-training stage; acts greedily over available actions (learners.GreedyPolicy)."""
    weights = {"model": "agent", "mixer": "mixer"}

    @staticmethod
    def config(args, task: envs.Task) -> bc.BCConfig:
        algo = f"--algo {args.algo}"
        refused = {"--public-code": (args.public_code, f"selects STAIRS-Former's public-code variants, which {algo} "
                                                        "does not have; its authors' loss is --cfg public_ce=true "
                                                        "(models/bc.py docstring)"),
                   "--obs-norm": (args.obs_norm, f"TD3+BC's normalisation is for the continuous task sets, not {algo}"),
                   "--overlap": (args.overlap, f"the second-thread target pass is STAIRS's (stairs.passes); {algo} has "
                                               f"no target network")}
        for flag, (given, why) in refused.items():
            if given:
                raise RunError(f"{flag}: {why}")
        return bc.BCConfig(**stairs.TaskSizes.of(task), **learners.parse_overrides(args.cfg, bc.BCConfig))

    def __init__(self, cfg: bc.BCConfig, training: learners.TrainingConfig, device):
        self.cfg, self.training = cfg, training
        agent = bc.build_agent(cfg).to(device)
        self.nets = nn.ModuleDict({"agent": agent, "mixer": nn.Module()})
        self.policy, self.params = agent, list(agent.parameters())
        self.opt = torch.optim.Adam(self.params, lr=cfg.lr)

    def update(self, batch: stairs.Batch, gen: torch.Generator, update: int) -> tuple[dict, torch.Tensor]:
        loss, info = bc.bc_loss(self.policy, batch, self.cfg.public_ce, self.training.precision)
        return info, learners.clipped_step(self.opt, loss, self.params, self.training.grad_clip)

    @staticmethod
    def acting(net: stairs.StairsAgent, task: envs.Task, device, norm: dict | None = None) -> learners.GreedyPolicy:
        return learners.GreedyPolicy(net, task, device)

    def unroll(self, batch: stairs.Batch) -> torch.Tensor:
        return bc.policy_logits(self.policy, batch)

    def state_dict(self) -> dict:
        return learners.weights_state(self)

    def load_state_dict(self, ckpt: dict):
        learners.load_weights_state(self, ckpt)
