"""BC-T: behaviour cloning with an entity transformer, the imitation baseline of the STAIRS-Former
authors' repository (`--algo bc-t`). It tells whether a method's TD learning gains anything over
copying the data's behaviour.

The method, top to bottom:
    policy      the basic entity transformer with a history token, `stairs.StairsAgent` in the UPDeT-m
                configuration (`stairs.make_config("updet-m")`: one layer, one head, embed 64, one history
                token read back from the output, one shared FFN, no token dropout) over the tokens of
                `stairs.Batch` (own, other agents, entities, history); its Q head is used as the policy's
                logits: base actions from the own token's output, "act on entity j" from entity token j's.
    loss        `bc_loss`: the cross-entropy of the dataset's action under a softmax over the available
                actions (unavailable ones masked out), averaged over the real (step, agent) rows:
                    L = 1 / |R| * sum_{(b, t, i) in R} [ log sum_{a in avail(b, t, i)} exp l_{b,t,i}(a)
                                                          - l_{b,t,i}(a^data_{b,t,i}) ]
                with R = {(b, t, i): batch.filled[b, t]} (the real transitions of every agent; the
                bootstrap slot and the padding after it are not rows) and l the logits of the unroll
                of whole episodes from zero histories (`stairs.unroll`). A real row whose dataset action
                is not available is refused (ValueError naming it): no softmax over available actions
                gives it a probability.
    training    one Adam step per update on one task's batch (lr 5e-4), the gradient norm clipped to
                --grad-clip (10); no target network, no mixer, no pre-training stage
                (`baselines.BCLearner`).
    acting      greedy over the available actions of the logits, the history token carried from step to
                step (`training.learners.GreedyPolicy`, the same policy as UPDeT-m's and STAIRS's).

Sources of the facts. The STAIRS-Former authors' repository (Jiwonjeon9603/Stairs-Former) ships two BC
configurations, read for facts and written anew here: `src/config/algs/bc-t.yaml` (agent mt_bc, mac
mt_bc_mac, learner bc_learner, no mixer, entity_embed_dim 64, head 1, depth 1), `src/config/default.yaml`
(Adam, lr 0.0005, weight_decay 0, grad_norm_clip 10, batch_size 32 episodes),
`src/modules/agents/multi_task/bc_agent.py` (own, enemy and ally tokens and the previous step's history
token through `src/utils/transformer.py`'s post-norm transformer, FFN 4 x D; the next history is the
history token's output; base-action logits are a linear head on the own token's output, the logit of
attacking enemy j is the mean over the outputs of that same head applied to enemy token j's output),
`src/controllers/multi_task/mt_bc_controller.py` (agent_output_type "q": raw logits, no softmax; in test
mode the epsilon-greedy selector of `src/components/action_selectors.py` is greedy over the available
actions), `src/learners/multi_task/bc_learner.py` (the loss below; a target copy is built and never used)
and `src/mto.py` (each round shuffles the training tasks and makes one step on 32 episodes of each, as the
trainer here does).

Where this differs from the authors' code, and why:
  - the loss's rows and support. The authors' bc_learner.py computes
        F.cross_entropy(logits[B*T1*N, A], actions, reduction="sum") / mask.sum() / N
    with the softmax over ALL actions (the unavailable ones included), the sum over EVERY (episode, slot,
    agent) entry of the padded batch (the real steps, the bootstrap slot and the zero padding after it,
    with their stored action 0, all passing gradient), and mask = the stored slots minus the slot after a
    terminal step (real steps plus the bootstrap slot of an episode that did not terminate). Here: the
    softmax over the available actions and the mean over real (step, agent) rows, as everywhere in this
    project (STAIRS's BC term, `stairs.bc_loss`, is the same cross-entropy). `BCConfig.public_ce=True`
    (`--cfg public_ce=true`) gives the authors' form exactly (`bc_loss(..., public_ce=True)`: the unroll
    runs over every slot, fed zeros after the bootstrap slot as the ODIS files store there; the same rows
    and divisor as `stairs_public`'s option (e) for STAIRS's BC term);
  - the tokens: the authors' own token carries a 4-bit agent id and the previous action's features and
    each enemy token an "I attacked it last step" bit (obs_agent_id, obs_last_action). Here the tokens are
    those every model of this project reads (`stairs.Batch`, the same for STAIRS and UPDeT-m): the agent
    id would break the permutation equivariance over agents; on the real SMAC `smac` builds the
    previous-action features into the tokens already, on SMAX and CN there are none;
  - the attack head: the authors' logit of attacking enemy j is mean_k W_k . o_j + mean_k b_k with (W, b)
    the base-action head, so the entity head is tied to it; here it is UPDeT-m's own Linear(D, 1)
    (`StairsAgent.q_entity`): the same family of functions, untied parameters;
  - the layer: the authors' transformer applies a Linear(D, D) (`toprobs`) to every output token, which
    the heads and the carried history read, and its q / k / v projections have no bias; here the heads
    read `stairs.SpatialLayer`'s output directly, as UPDeT-m's do (its q / k / v carry biases);
  - left out, bc-r (`src/config/algs/bc-r.yaml`, agent mt_bcr, mac mt_bcr_mac): not a recurrent policy
    but the same transformer whose own token carries one more feature, a return. Its controller
    (mt_bcr_controller.py) feeds in training `flip(cumsum(reward, time), time)` at t, which is the sum of
    the first T1 - t rewards of the padded batch, not the reward-to-go, tiled over the agents with
    `repeat(n_agents, 1)` in the order that gives agent i of episode b the value of episode (b N + i) mod B
    for batches of more than one episode; in evaluation it starts at 20.0 and subtracts
    `reward[:, t]` of the step being decided, which the episode runner (`src/runners/multi_task/
    episode_runner.py`) writes only after the action is chosen, so the return it conditions on stays 20.0
    for the whole episode. A return-conditioned policy as intended (the reward-to-go in training, the
    target minus the rewards received when acting) needs the rewards in the acting policy, which
    `envs.Policy.act` does not receive.
  - left out, gradients of one optimiser step summed over the training tasks: the authors' loop, as the
    trainer here, steps once per task batch.

Legend of tensor dimensions (as stairs.py)
    B   episodes in a batch               T1  time steps stored per episode (T real + 1 bootstrap)
    N   agents                            Ka  other-agent tokens (N - 1)
    Ke  environment-entity tokens         A   actions = n_base_actions (+ Ke with entity actions)
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

import stairs
from stairs import need


@dataclass(frozen=True)
class BCConfig(stairs.TaskSizes):
    """BC-T's policy and loss after the task-set sizes; defaults from the authors' `bc-t.yaml` and
    `default.yaml` (module docstring). The policy is `agent_config(cfg)`, UPDeT-m at these sizes."""
    embed_dim: int = 64            # entity_embed_dim
    n_heads: int = 1               # head
    depth: int = 1                 # transformer layers
    ffn_mult: int = 4              # the FFN's hidden size / embed_dim (utils/transformer.py's ff_hidden_mult)
    tau: float = 1.0               # attention temperature (the basic transformer's 1)
    lr: float = 5e-4               # Adam
    public_ce: bool = False        # the authors' cross-entropy: all actions, every slot of the padded batch

    def __post_init__(self):
        need(isinstance(self.depth, int) and self.depth >= 1, f"depth must be an integer >= 1, got {self.depth!r}")
        agent_config(self)                                                      # StairsConfig's checks of the rest


def agent_config(cfg: BCConfig) -> stairs.StairsConfig:
    """The policy's config: the UPDeT-m configuration of `stairs.py` at BC-T's sizes."""
    return stairs.make_config("updet-m", **stairs.TaskSizes.of(cfg), embed_dim=cfg.embed_dim, n_heads=cfg.n_heads,
                              nu=(1,) * cfg.depth, ffn_mult=cfg.ffn_mult, tau=cfg.tau, lr=cfg.lr)


def build_agent(cfg: BCConfig) -> stairs.StairsAgent:
    return stairs.StairsAgent(agent_config(cfg))


def check_data_actions(batch: stairs.Batch):
    """ValueError naming the first real (episode, step, agent) row whose dataset action is not available."""
    ok = (batch.avail.gather(-1, batch.actions.clamp(min=0)[..., None]).squeeze(-1)
          | ~batch.filled[..., None])                                            # [B, T1, N]
    if not bool(ok.all()):
        b, t, i = (int(v) for v in (~ok).nonzero()[0])
        raise ValueError(f"bc_loss: the dataset's action {int(batch.actions[b, t, i])} of agent {i} at step {t} of "
                         f"episode {b} is not among its available actions, so a softmax over the available actions "
                         f"gives it no probability (public_ce=True takes the softmax over all actions)")


def bc_loss(agent: stairs.StairsAgent, batch: stairs.Batch, public_ce: bool = False,
            precision: str = "fp32") -> tuple[torch.Tensor, dict]:
    """BC-T's loss (module docstring): the cross-entropy of the dataset's action under a softmax over the
    available actions, the mean over the real (step, agent) rows. `public_ce`: the authors' form, the
    softmax over all actions summed over every (slot, agent) of the padded batch and divided by N x the
    stored slots without the one after a terminal step. `precision`: the unroll's (stairs.autocast).
    Returns (loss, info) with the detached loss and `accuracy`, the share of real rows whose greedy
    available action is the dataset's."""
    stairs.check_batch(batch, agent.cfg)
    B, T1, N = batch.actions.shape
    lens = batch.filled.sum(1)                                                   # [B] real transitions
    actions = batch.actions.masked_fill(~batch.filled[..., None], 0)             # [B, T1, N]
    if public_ce:  # every slot: the bootstrap one with its observation, zeros after it (as ODIS files store)
        after = torch.arange(T1, device=lens.device)[None] > lens[:, None]       # [B, T1]
        own, oa, en = (x.masked_fill(after.view(B, T1, *[1] * (x.dim() - 2)), 0.0)
                       for x in (batch.own, batch.oa, batch.en))
        logits = stairs.unroll(agent, own, oa, en, torch.full_like(lens, T1), None, precision)   # [B, T1, N, A]
        counted = ~after
        counted[:, 1:] &= ~batch.terminated[:, :-1]                              # the authors' mask
        loss = stairs.bc_loss(logits, actions, None, torch.ones_like(counted), counted)
    else:
        check_data_actions(batch)
        logits = stairs.unroll(agent, batch.own, batch.oa, batch.en, lens, None, precision)      # [B, T1, N, A]
        loss = stairs.bc_loss(logits, actions, batch.avail, batch.filled)
    with torch.no_grad():
        _, greedy = stairs.masked_max(logits.detach(), batch.avail)              # [B, T1, N]
        real = batch.filled[..., None].expand_as(greedy)                         # [B, T1, N]
        accuracy = (greedy == actions)[real].to(logits.dtype).mean() if real.any() else logits.new_tensor(0.0)
    return loss, {"loss": loss.detach(), "accuracy": accuracy}


def policy_logits(agent: stairs.StairsAgent, batch: stairs.Batch) -> torch.Tensor:
    """The policy's logits over whole episodes, [B, T1, N, A] (zeros after the real steps)."""
    return stairs.unroll(agent, batch.own, batch.oa, batch.en, batch.filled.sum(1))

