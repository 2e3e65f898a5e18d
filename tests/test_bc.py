"""The specification of BC-T (models/bc.py, baselines.BCLearner): its loss against a slow per-row
cross-entropy over the available actions (and the authors' form against a slow loop over every slot
and all actions), the policy's symmetries (agents, other agents, entities) and one set of weights on
any entity counts, gradients into every parameter, updates that lower the loss, greedy acting over
available actions as the batch pass, and the flags and inputs it refuses; small configurations, no
simulator. Marked `train`: the train.py command line on the tiny CN world."""
import json
import math
import subprocess
import sys
import types

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

import stairs
import train
from conftest import ROOT
from models import bc
from training import algorithms, baselines, learners
from worlds.files import RunError

torch.set_num_threads(1)
N_BASE, D_OWN, D_OA, D_EN = 3, 3, 2, 3


def small_config(entity_actions: bool = True, **kw) -> bc.BCConfig:
    return bc.BCConfig(**{**dict(d_own=D_OWN, d_oa=D_OA, d_en=D_EN, n_base_actions=N_BASE,
                                 entity_actions=entity_actions, embed_dim=8, ffn_mult=2), **kw})


def make_agent(cfg: bc.BCConfig, seed: int = 0, dtype=torch.float64) -> stairs.StairsAgent:
    torch.manual_seed(seed)
    return bc.build_agent(cfg).to(dtype)


def make_batch(N: int, Ke: int, lens, entity_actions: bool = True, seed: int = 0, dtype=torch.float64) -> stairs.Batch:
    """Random episodes of lengths `lens`: available actions on stored slots (action 0 always), the dataset
    action drawn among them on real steps (0 elsewhere, as EpisodeStore gives them), some episodes
    terminated at their last step."""
    g = torch.Generator().manual_seed(seed)
    lens = np.asarray(lens)
    B, T1, A = len(lens), int(lens.max()) + 1, N_BASE + (Ke if entity_actions else 0)
    t = np.arange(T1)[None]
    filled, stored = torch.as_tensor(t < lens[:, None]), torch.as_tensor(t <= lens[:, None])
    avail = ((torch.rand(B, T1, N, A, generator=g) < 0.6) | (torch.arange(A) == 0)) & stored[..., None, None]
    r = lambda *s: torch.randn(*s, generator=g, dtype=dtype)
    actions = torch.where(avail, torch.rand(B, T1, N, A, generator=g), -1.0).argmax(-1) * filled[..., None]
    ends = torch.rand(B, generator=g) < 0.5
    terminated = torch.as_tensor(t == lens[:, None] - 1) & ends[:, None]
    return stairs.Batch(r(B, T1, N, D_OWN), r(B, T1, N, N - 1, D_OA), r(B, T1, N, Ke, D_EN), r(B, T1, N, 2),
                        r(B, T1, Ke, 2), actions, avail, r(B, T1) * filled, terminated, filled)


sizes = st.tuples(st.integers(1, 4), st.integers(1, 4))                        # (N, Ke)
episode_lens = st.lists(st.integers(1, 5), min_size=1, max_size=3)
seeds = st.integers(0, 2**16)


# ----------------------------------------------------------------------------------------------
# the loss against slow loops


@given(sizes, episode_lens, st.booleans(), seeds)
@settings(max_examples=10)
def test_bc_loss_is_the_mean_cross_entropy_over_available_actions_of_the_real_rows(nk, lens, ea, seed):
    """Oracle: the logits of the reading path (stairs.unroll_plain, one step at a time), then for every
    real (episode, step, agent) row -log softmax over its available actions at the dataset's action,
    summed in a Python loop and divided by the number of such rows."""
    N, Ke = nk
    cfg, batch = small_config(ea), make_batch(N, Ke, lens, ea, seed)
    agent = make_agent(cfg, seed)
    loss, info = bc.bc_loss(agent, batch)
    loss = loss.detach()
    with torch.no_grad():
        logits = stairs.unroll_plain(agent, batch.own, batch.oa, batch.en, batch.filled.sum(1))
    total, rows = 0.0, 0
    B, T1 = batch.filled.shape
    for b in range(B):
        for t in range(T1):
            if not batch.filled[b, t]:
                continue
            for i in range(N):
                ok = [a for a in range(logits.shape[-1]) if batch.avail[b, t, i, a]]
                lse = math.log(sum(math.exp(float(logits[b, t, i, a])) for a in ok))
                total += lse - float(logits[b, t, i, batch.actions[b, t, i]])
                rows += 1
    assert float(loss) == pytest.approx(total / rows, rel=1e-9, abs=1e-12)
    assert float(info["loss"]) == float(loss) and 0.0 <= float(info["accuracy"]) <= 1.0


@given(sizes, episode_lens, st.booleans(), seeds)
@settings(max_examples=10)
def test_public_ce_is_the_authors_sum_over_every_slot_and_all_actions(nk, lens, ea, seed):
    """Oracle, bc_learner.py's form read slot by slot: the unroll over every slot of the padded batch
    (zeros after the bootstrap slot, action 0 where not real), -log softmax over ALL actions at each
    (episode, slot, agent), summed, divided by N x the stored slots that do not follow a terminal step."""
    N, Ke = nk
    cfg, batch = small_config(ea, public_ce=True), make_batch(N, Ke, lens, ea, seed)
    agent = make_agent(cfg, seed)
    loss = bc.bc_loss(agent, batch, public_ce=True)[0].detach()
    B, T1 = batch.filled.shape
    lens_t = batch.filled.sum(1)
    after = torch.arange(T1)[None] > lens_t[:, None]
    zero = lambda x: torch.where(after.view(B, T1, *[1] * (x.dim() - 2)), torch.zeros_like(x), x)
    with torch.no_grad():
        logits = stairs.unroll_plain(agent, zero(batch.own), zero(batch.oa), zero(batch.en),
                                     torch.full_like(lens_t, T1))
    total, counted = 0.0, 0
    for b in range(B):
        for t in range(T1):
            a_data = [int(batch.actions[b, t, i]) if batch.filled[b, t] else 0 for i in range(N)]
            for i in range(N):
                row = [float(v) for v in logits[b, t, i]]
                total += math.log(sum(math.exp(v) for v in row)) - row[a_data[i]]
            if t <= int(lens_t[b]) and not (t >= 1 and batch.terminated[b, t - 1]):
                counted += 1
    assert float(loss) == pytest.approx(total / (N * counted), rel=1e-9)


def test_public_ce_differs_from_the_masked_mean():
    """The two forms are different losses (the test above is not the one above it twice)."""
    cfg, batch = small_config(), make_batch(3, 2, [2, 5], seed=3)
    agent = make_agent(cfg).requires_grad_(False)
    assert float(bc.bc_loss(agent, batch)[0]) != pytest.approx(float(bc.bc_loss(agent, batch, public_ce=True)[0]),
                                                               rel=1e-3)


def test_a_real_row_whose_dataset_action_is_unavailable_is_refused_by_name():
    batch = make_batch(2, 2, [3, 2], seed=1)
    avail = batch.avail.clone()
    avail[1, 1, 0, batch.actions[1, 1, 0]] = False
    avail[1, 1, 0, (batch.actions[1, 1, 0] + 1) % avail.shape[-1]] = True
    agent = make_agent(small_config())
    with pytest.raises(ValueError, match=r"of agent 0 at step 1 of episode 1 is not among its available actions"):
        bc.bc_loss(agent, batch._replace(avail=avail))
    bc.bc_loss(agent, batch._replace(avail=avail), public_ce=True)              # all actions: no refusal
    padded = batch.avail.clone()
    padded[0, 3] = False                                                         # the bootstrap slot is no row
    bc.bc_loss(agent, batch._replace(avail=padded))


# ----------------------------------------------------------------------------------------------
# the policy's symmetries and entity counts


@given(sizes, episode_lens, st.booleans(), seeds, st.randoms(use_true_random=False))
@settings(max_examples=10)
def test_the_policy_is_permutation_equivariant(nk, lens, ea, seed, rnd):
    """Permuting the agents permutes their logits (and leaves the loss as it is); permuting each agent's
    other-agent tokens changes nothing; permuting the entities permutes the entity actions' logits."""
    N, Ke = nk
    cfg, batch = small_config(ea), make_batch(N, Ke, lens, ea, seed)
    agent = make_agent(cfg, seed)
    with torch.no_grad():
        logits = bc.policy_logits(agent, batch)
        p = torch.as_tensor(rnd.sample(range(N), N))
        moved = batch._replace(own=batch.own[:, :, p], oa=batch.oa[:, :, p], en=batch.en[:, :, p],
                               state_ally=batch.state_ally[:, :, p], actions=batch.actions[:, :, p],
                               avail=batch.avail[:, :, p])
        torch.testing.assert_close(bc.policy_logits(agent, moved), logits[:, :, p], rtol=1e-9, atol=1e-10)
        torch.testing.assert_close(bc.bc_loss(agent, moved)[0], bc.bc_loss(agent, batch)[0], rtol=1e-9, atol=1e-12)
        if N > 2:
            q = torch.as_tensor(rnd.sample(range(N - 1), N - 1))
            torch.testing.assert_close(bc.policy_logits(agent, batch._replace(oa=batch.oa[:, :, :, q])), logits,
                                       rtol=1e-9, atol=1e-10)
        e = torch.as_tensor(rnd.sample(range(Ke), Ke))
        expect = torch.cat([logits[..., :N_BASE], logits[..., N_BASE:][..., e]], -1) if ea else logits
        torch.testing.assert_close(bc.policy_logits(agent, batch._replace(en=batch.en[:, :, :, e])), expect,
                                   rtol=1e-9, atol=1e-10)


def test_one_set_of_weights_runs_on_any_numbers_of_agents_and_entities():
    """The same policy on (N, Ke) = (1, 1) ... (5, 4): logits [B, T1, N, n_base + Ke], finite, zero
    after the real steps; a finite loss on each."""
    agent = make_agent(small_config())
    for N, Ke in [(1, 1), (2, 3), (3, 3), (5, 4), (4, 1)]:
        batch = make_batch(N, Ke, [2, 4], seed=N * 10 + Ke)
        logits = bc.policy_logits(agent, batch)
        assert logits.shape == (2, 5, N, N_BASE + Ke) and torch.isfinite(logits).all()
        assert (logits[0, 2:] == 0).all() and (logits[1, 4:] == 0).all()
        assert math.isfinite(float(bc.bc_loss(agent, batch)[1]["loss"]))


def test_gradients_reach_every_parameter_of_the_policy():
    agent = make_agent(small_config())
    loss, _ = bc.bc_loss(agent, make_batch(3, 2, [3, 5], seed=2))
    loss.backward()
    for name, p in agent.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all() and p.grad.abs().sum() > 0, name


# ----------------------------------------------------------------------------------------------
# the learner


def learner_args(**kw) -> learners.TrainingConfig:
    return learners.TrainingConfig(**kw)


def test_updates_lower_the_loss_and_raise_the_accuracy():
    """Thirty Adam steps of BCLearner on one small batch (lr 1e-2): the loss falls below half its first
    value and more rows' greedy action is the dataset's; the empty mixer has no parameters."""
    torch.manual_seed(0)
    learner = baselines.BCLearner(small_config(lr=1e-2), learner_args(), torch.device("cpu"))
    batch = make_batch(2, 2, [4, 5, 3], seed=5, dtype=torch.float32)
    first, _ = learner.update(batch, torch.Generator(), 0)
    for k in range(1, 30):
        info, gnorm = learner.update(batch, torch.Generator(), k)
        assert math.isfinite(float(gnorm))
    last = bc.bc_loss(learner.policy, batch)[0].detach()
    assert float(last) < 0.5 * float(first["loss"]), (float(first["loss"]), float(last))
    assert float(bc.bc_loss(learner.policy, batch)[1]["accuracy"]) > float(first["accuracy"])
    assert stairs.count_parameters(learner.nets["mixer"]) == 0
    assert set(learner.state_dict()) == {"model", "mixer", "optimizer"}


def test_acting_picks_available_actions_as_the_batch_pass_does():
    """learners.GreedyPolicy with the BC policy: only available actions, and over an episode the greedy
    available actions of the batch pass (bc.policy_logits) on what it saw."""
    N, Ke, E, T = 3, 2, 2, 4
    agent = make_agent(small_config(), 1, torch.float32)

    def split_obs(x):
        own, rest = x[..., :D_OWN], x[..., D_OWN:]
        oa, en = rest[..., :(N - 1) * D_OA], rest[..., (N - 1) * D_OA:]
        return own, oa.unflatten(-1, (N - 1, D_OA)), en.unflatten(-1, (Ke, D_EN))
    task = types.SimpleNamespace(n_agents=N, split_obs=split_obs)
    g = torch.Generator().manual_seed(0)
    obs = torch.randn(E, T, N, D_OWN + (N - 1) * D_OA + Ke * D_EN, generator=g)
    avail = torch.rand(E, T, N, N_BASE + Ke, generator=g) < 0.4
    avail[..., 0] |= ~avail.any(-1)
    policy = baselines.BCLearner.acting(agent, task, torch.device("cpu"))
    policy.reset(E)
    acts = [torch.as_tensor(policy.act(obs[:, t].numpy(), None, avail[:, t].numpy(), t, np.ones(E, bool)))
            for t in range(T)]
    actions = torch.stack(acts, 1)                                               # [E, T, N]
    assert avail.gather(-1, actions[..., None]).all()
    own, oa, en = split_obs(obs)
    pad = lambda x: torch.cat([x, torch.zeros_like(x[:, :1])], 1)               # + a bootstrap slot
    b = stairs.Batch(pad(own), pad(oa), pad(en), torch.zeros(E, T + 1, N, 1), torch.zeros(E, T + 1, Ke, 1),
                     pad(actions), pad(avail), torch.zeros(E, T + 1), torch.zeros(E, T + 1, dtype=torch.bool),
                     torch.arange(T + 1)[None].expand(E, -1) < T)
    _, greedy = stairs.masked_max(bc.policy_logits(agent, b)[:, :T], avail)
    assert torch.equal(greedy, actions)


# ----------------------------------------------------------------------------------------------
# the trainer's configuration: flags and --cfg


def stub_task(continuous: bool = False):
    """What BCLearner.config and algorithms.learner_type read of an envs.Task."""
    return types.SimpleNamespace(env="grid", continuous=continuous, d_own=D_OWN, d_oa=D_OA, d_en=D_EN,
                                 n_base_actions=N_BASE, entity_actions=False, d_state_ally=2, d_state_en=2)


@pytest.mark.parametrize("flags, named", [(dict(public_code=True), "--public-code"), (dict(overlap=True), "--overlap"),
                                          (dict(obs_norm=True), "--obs-norm")])
def test_flags_it_has_no_use_for_are_refused_by_name(flags, named):
    with pytest.raises(RunError, match=f"^{named}: .*--algo bc-t"):
        algorithms.model_config(train.Args(algo="bc-t", **flags), stub_task())


def test_cfg_overrides_reach_the_config_and_bad_ones_are_refused():
    cfg = algorithms.model_config(train.Args(algo="bc-t", cfg=["embed_dim=16", "public_ce=true", "depth=2"]),
                                  stub_task())
    assert isinstance(cfg, bc.BCConfig) and (cfg.embed_dim, cfg.public_ce, cfg.depth) == (16, True, 2)
    assert bc.agent_config(cfg).nu == (1, 1) and not bc.agent_config(cfg).temporal
    assert algorithms.model_config(train.Args(algo="bc-t", precision="bf16"), stub_task()).public_ce is False
    with pytest.raises(RunError, match="KEY one of embed_dim, n_heads, depth"):
        algorithms.model_config(train.Args(algo="bc-t", cfg=["lam=1"]), stub_task())
    with pytest.raises(RunError, match="d_own is fixed by the task set"):
        algorithms.model_config(train.Args(algo="bc-t", cfg=["d_own=4"]), stub_task())
    with pytest.raises(RunError, match="divisible by n_heads"):
        algorithms.model_config(train.Args(algo="bc-t", cfg=["n_heads=3"]), stub_task())
    with pytest.raises(RunError, match="--algo bc-t: a discrete-action method"):
        algorithms.learner_type(stub_task(continuous=True), "bc-t")


# ----------------------------------------------------------------------------------------------
# the trainer end to end


@pytest.mark.train
def test_cli_trains_evaluates_and_writes_the_run(tmp_path):
    """`python train.py --algo bc-t` on the tiny CN world, 3 steps over its 2 training tasks: the records
    carry the loss and the accuracy, the table has every task, config.json counts no mixer parameters,
    the checkpoint holds the policy, an empty mixer and the optimiser, and --eval-only reads it back."""
    run = [sys.executable, str(ROOT / "train.py"), "--task-set", "cn", "--quality", "expert", "--algo", "bc-t",
           "--steps", "3", "--eval-interval", "3", "--eval-episodes", "4", "--episodes", "12", "--batch-size", "4",
           "--data-dir", str(tmp_path / "data"), "--out", str(tmp_path / "runs"), "--threads", "1", "--no-tensorboard"]
    out = subprocess.run(run, capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert out.returncode == 0, out.stderr[-3000:]
    (seed_dir,) = (tmp_path / "runs").glob("*/seed0")
    summary = json.loads((seed_dir / "summary.json").read_text())
    assert set(summary["results"]) == {"cn-2", "cn-3", "cn-4", "cn-5"}
    for t in ("cn-2", "cn-3", "cn-4", "cn-5"):
        assert f"| {t} |" in out.stdout
    recs = [json.loads(line) for line in (seed_dir / "metrics.jsonl").read_text().splitlines()]
    assert [r["update"] for r in recs if "loss" in r] == [6] and {"accuracy", "grad_norm"} <= set(recs[0])
    assert [r["update"] for r in recs if "eval" in r] == [6]
    config = json.loads((seed_dir / "config.json").read_text())
    assert config["parameters"]["mixer"] == 0 and config["model"]["public_ce"] is False
    ckpt = torch.load(seed_dir / "ckpt.pt", weights_only=True)
    assert ckpt["update"] == 6 and ckpt["mixer"] == {} and "q_base.weight" in ckpt["model"]
    ev = subprocess.run([sys.executable, str(ROOT / "train.py"), "--eval-only", str(seed_dir / "ckpt.pt"),
                         "--eval-episodes", "2", "--threads", "1"],
                        capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert ev.returncode == 0 and "| cn-5 |" in ev.stdout, ev.stderr[-3000:]
