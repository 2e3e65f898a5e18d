"""Attention statistics of the Spatial-Former: how sharp the attention of the greedy policy is, and
where it goes (the paper's "Attention Dynamics over Time" and its appendix "Visualization of
attention map" say: own tokens first, enemy tokens once met, history tokens when information is
hidden, and sharper concentration than a basic transformer).

Tokens (the order of stairs.SpatioTemporal.spatial, z^0 = [e, h_L, h_H] of eq. 3): the own token, Ka
other-agent tokens (ally), Ke environment-entity tokens (enemy), then the history tokens h_L (LH) and,
with the temporal module, h_H (HH); L = 1 + Ka + Ke + n_his. Attention weights are `attn [R, H, L, L]`
(rows = query tokens, columns = key tokens), as stairs.SpatialLayer returns them with want_attn=True.

Live tokens (`live [R, L]` bool): a token whose raw features are all zero is absent (the StarCraft
observations give an unseen or dead unit zeros), and an agent whose own token is all zero is dead: all
its tokens, history included, are then not live. Dead and absent tokens are excluded, never averaged
in: as keys, the weights of a row are restricted to its live keys and renormalised to sum 1 (the
greedy policy attends over every token, so some mass can sit on absent ones: `masked_mass` says how
much); as queries, their rows are left out. The pure functions below return NaN for a left-out row.

From a checkpoint (train.py's ckpt.pt of a StarCraft or CN run; `--threads 1` and `--device cpu` by default):

    python -m tools.figures stats RUN_DIR...        # RUN_DIR/attention.json (write_stats), as every trial writes it
    python -m tools.figures temporal --ckpt A.pt [--ckpt B.pt] --task 3m --steps 0 4 8 --out temporal.png
    python -m tools.figures average --ckpt A.pt [--ckpt B.pt] --task-set marine_easy --out average.png

`stats` uses the run's --eval-episodes and seed unless --episodes / --seed say otherwise (the same
greedy episodes as its final evaluation, for up to 32 episodes); the figures are tools/figures.py's.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch

import envs
import stairs
from models import stairs_public
from training import learners
from training.checkpoint import load_checkpoint, migrate
from worlds.files import RunError, atomic_write

TOKEN_TYPES = ("own", "ally", "enemy", "LH", "HH")
STATISTICS = ("entropy", "history_mass", "attacked_mass", "masked_mass")


# ----------------------------------------------------------------------------------------------
# pure functions of attention weights


def token_types(n_oa: int, n_en: int, n_his: int) -> list[str]:
    """The TOKEN_TYPES name of each of the L = 1 + n_oa + n_en + n_his token positions."""
    if n_his not in (1, 2):
        raise ValueError(f"n_his must be 1 (h_L) or 2 (h_L, h_H), got {n_his}")
    return ["own", *["ally"] * n_oa, *["enemy"] * n_en, *TOKEN_TYPES[3:3 + n_his]]


def live_tokens(own: torch.Tensor, oa: torch.Tensor, en: torch.Tensor, n_his: int) -> torch.Tensor:
    """own [R, d_own], oa [R, Ka, d_oa], en [R, Ke, d_en] raw tokens -> live [R, L] bool: a token is live
    when its agent is alive (own token not all zero) and its features are not all zero; history tokens
    are live when their agent is."""
    alive = own.ne(0).any(-1)                                                   # [R]
    ent = torch.cat([alive[:, None], oa.ne(0).any(-1), en.ne(0).any(-1)], 1)    # [R, K]
    return torch.cat([ent, alive[:, None].expand(-1, n_his)], 1) & alive[:, None]  # [R, L]


def check_weights(attn: torch.Tensor, live: torch.Tensor):
    R, H, L, L2 = attn.shape
    if L != L2 or live.shape != (R, L) or live.dtype != torch.bool:
        raise ValueError(f"expected attn [R, H, L, L] and a bool live mask [R, L], got attn {tuple(attn.shape)}, "
                         f"live {tuple(live.shape)} {live.dtype}")


def live_weights(attn: torch.Tensor, live: torch.Tensor) -> torch.Tensor:
    """attn [R, H, L, L] restricted to the live keys and renormalised over them -> [R, H, L, L]; NaN rows
    where the query is not live or puts no mass on a live key."""
    check_weights(attn, live)
    w = attn * live[:, None, None, :]                                          # masked keys -> 0
    total = w.sum(-1, keepdim=True)                                            # [R, H, L, 1]
    ok = live[:, None, :, None] & (total > 0)                                  # live query with live mass
    return torch.where(ok, w / total.clamp(min=torch.finfo(w.dtype).tiny), torch.nan)


def normalised_entropy(attn: torch.Tensor, live: torch.Tensor) -> torch.Tensor:
    """-sum_k p_k log p_k / log(number of live keys) per query row, p = the row's weights over its live
    keys (live_weights) -> [R, H, L]: 1 = uniform over the live keys, 0 = all weight on one. NaN for a
    left-out row and for a row with a single live key (its normalised entropy is undefined)."""
    p = live_weights(attn, live)
    h = -torch.special.xlogy(p, p).sum(-1)                                     # [R, H, L] (0 log 0 = 0)
    n = live.sum(-1).to(p.dtype)[:, None, None]                                # [R, 1, 1] live keys
    return torch.where(n >= 2, h / n.clamp(min=2).log(), torch.nan)


def history_mass(attn: torch.Tensor, live: torch.Tensor, n_his: int) -> torch.Tensor:
    """The weight of each query row on the history tokens (the last n_his keys), over its live keys ->
    [R, H, L] in [0, 1] (NaN for a left-out row)."""
    return live_weights(attn, live)[..., -n_his:].sum(-1)


def key_mass(attn: torch.Tensor, live: torch.Tensor, key: torch.Tensor) -> torch.Tensor:
    """The weight of each query row of row r on key token key[r] (long [R]; -1 = none), over its live
    keys -> [R, H, L] (NaN for a left-out row and where key[r] is -1)."""
    p = live_weights(attn, live)
    R, H, L, _ = p.shape
    if key.shape != (R,) or ((key < -1) | (key >= L)).any():
        raise ValueError(f"key must be [R] = [{R}] long in -1 .. {L - 1} (-1 = none), got {key.tolist()}")
    idx = key.clamp(min=0)[:, None, None, None].expand(R, H, L, 1)
    m = p.gather(-1, idx)[..., 0]                                              # [R, H, L]
    return torch.where(key[:, None, None] >= 0, m, torch.nan)


def masked_mass(attn: torch.Tensor, live: torch.Tensor) -> torch.Tensor:
    """The raw weight of each query row on keys that are not live (what live_weights drops) -> [R, H, L]
    (NaN for a query that is not live)."""
    check_weights(attn, live)
    m = (attn * ~live[:, None, None, :]).sum(-1)
    return torch.where(live[:, None, :], m, torch.nan)


def attacked_token(actions: torch.Tensor, n_base_actions: int, n_oa: int, n_en: int) -> torch.Tensor:
    """The key index of the enemy each row attacks: entity action n_base_actions + j (envs.Task's layout)
    is enemy token 1 + n_oa + j; -1 where the action is not an attack. actions long [R] -> [R]."""
    j = actions - n_base_actions
    return torch.where((j >= 0) & (j < n_en), 1 + n_oa + j, -1)


# ----------------------------------------------------------------------------------------------
# statistics of the greedy policy


def step_statistics(attn: torch.Tensor, live: torch.Tensor, attacked: torch.Tensor, n_his: int) -> dict:
    """The four STATISTICS of one layer application for R rows -> name: [R, H, L] (NaN = left out)."""
    return {"entropy": normalised_entropy(attn, live), "history_mass": history_mass(attn, live, n_his),
            "attacked_mass": key_mass(attn, live, attacked), "masked_mass": masked_mass(attn, live)}


def layer_names(nu: tuple[int, ...]) -> list[str]:
    """Names of the Spatial-Former's layer applications in the order of stairs' attns list (eq. 3)."""
    return [f"layer{l + 1}.rec{j + 1}" for l, nu_l in enumerate(nu) for j in range(nu_l)]


class Tally:
    """Sums and counts of the non-NaN values of each (layer, query token type, statistic)."""

    def __init__(self):
        self.sum, self.n = {}, {}

    def add(self, layer: str, types: list[str], stats: dict):
        """Add the non-NaN values of each statistic (x [R, H, L]) to the sums of their query's token type."""
        kinds = list(dict.fromkeys(types))
        onehot = torch.tensor([[t == k for k in kinds] for t in types], dtype=torch.float64)  # [L, types]
        for name, x in stats.items():                                          # x [R, H, L]
            x = x.double()
            ok = ~x.isnan()
            sums = (torch.where(ok, x, 0.0).sum((0, 1)) @ onehot).tolist()     # [L] -> [types]
            counts = (ok.sum((0, 1)).double() @ onehot).long().tolist()
            for tt, total, n in zip(kinds, sums, counts):
                key = (layer, tt, name)
                self.sum[key] = self.sum.get(key, 0.0) + total
                self.n[key] = self.n.get(key, 0) + n

    def merge(self, other: "Tally"):
        for key in other.n:
            self.sum[key] = self.sum.get(key, 0.0) + other.sum[key]
            self.n[key] = self.n.get(key, 0) + other.n[key]

    def table(self) -> dict:
        """{layer: {token type: {statistic: mean or None, statistic + "_rows": count}}}."""
        out = {}
        for (layer, tt, name), n in self.n.items():
            cell = out.setdefault(layer, {}).setdefault(tt, {})
            cell[name], cell[name + "_rows"] = (self.sum[(layer, tt, name)] / n if n else None), n
        return out


def attention_stats(agent, env: str, task_names, n_episodes: int, seed: int, device, pictures=()) -> dict:
    """The attention statistics of `agent` (a discrete task's Q-network) acting greedily
    (learners.GreedyPolicy) on `n_episodes` episodes of each task, simulator seed `seed` as
    train.evaluate uses it, in one batch of n_episodes simulators (32, the
    evaluation's batch, reuses SMAX's compiled simulator; another size compiles once more).

    Returns {"per_task": {task: table}, "all": table over all tasks' rows}, each table
    {layer application ("layer1.rec1", ... as stairs.SpatioTemporal.spatial applies them):
    {query token type (TOKEN_TYPES present): {statistic: value, statistic + "_rows": rows averaged}}}.
    A value is the mean over the rows (step of a running episode, live agent, head, live query token of
    that type) that define it; None where none does. The statistics, all over the row's live keys:
      entropy        normalised attention entropy (1 = uniform over live keys, 0 = one key); rows
                     with at least two live keys;
      history_mass   weight on the history tokens (LH, HH);
      attacked_mass  weight on the enemy the agent attacks at that step (rows whose greedy action
                     attacks an enemy);
      masked_mass    raw weight the row puts on dead / absent tokens (before the renormalisation).
    With task names in `pictures`, also "pictures": {task: picture of its first episode} (`picture`).
    """
    agent_was_training = agent.training
    agent.eval()
    n_his, nu = agent.cfg.n_his, agent.cfg.nu
    per_task, pooled, pics = {}, Tally(), {}
    try:
        for k, name in enumerate(task_names):
            task = envs.get_task(name, env)
            steps, _, _ = greedy_steps(agent, task, n_episodes, seed, k, device)
            tally = task_tally(task, steps, n_his, nu)
            per_task[name] = tally.table()
            pooled.merge(tally)
            if name in pictures:
                pics[name] = picture(task, steps, n_his)
    finally:
        agent.train(agent_was_training)
    return {"per_task": per_task, "all": pooled.table(), **({"pictures": pics} if pictures else {})}


def picture(task: envs.Task, steps: list, n_his: int) -> tuple[list[np.ndarray], list[str]]:
    """The data of report.plot_attention for one task: the last layer application's attention (queries x
    keys) of episode 0, agent 0, head 0 at each of its steps, tokens reordered own / enemy / ally / h_L
    / h_H, and those token labels."""
    Ka, Ke = task.n_agents - 1, task.n_entities
    his = ["h_L", "h_H"][:n_his]
    order = [0, *range(1 + Ka, 1 + Ka + Ke), *range(1, 1 + Ka), *range(1 + Ka + Ke, 1 + Ka + Ke + n_his)]
    labels = ["own", *[f"en{j}" for j in range(Ke)], *[f"al{j}" for j in range(Ka)], *his]
    maps = [s.attn[-1][0, 0][order][:, order].numpy() for s in steps if s.active[0]]  # row 0 = env 0, agent 0
    return maps, labels


def greedy_steps(agent, task: envs.Task, n_episodes: int, seed: int, k: int, device) -> tuple[list, dict, dict]:
    """`n_episodes` greedy episodes of the agent (in one batch of simulators) on task number k of a
    list, seeded as attention_stats seeds them (torch seed + k, simulator seed learners.evaluation_seed) ->
    (learners.AttnStep per step, the rollout's episodes and stats: envs.Task.rollout)."""
    if task.continuous:
        raise ValueError(f"{task.name} is a continuous task; the attention statistics are of the discrete "
                         f"Q-network's greedy policy (StarCraft, CN)")
    torch.manual_seed(seed + k)
    pol = learners.GreedyPolicy(agent, task, device, record_steps=True)
    episodes, stats = task.rollout(pol, n_episodes, seed=learners.evaluation_seed(seed, k), progress=False,
                                   n_envs=n_episodes)
    return pol.steps, episodes, stats


def step_live(task: envs.Task, step: learners.AttnStep, n_his: int) -> torch.Tensor:
    """The live tokens (live_tokens) of one recorded step's rows -> [E*N, L]; the rows of a finished
    episode are not live."""
    E, N = step.actions.shape
    obs = torch.as_tensor(step.obs).reshape(E * N, -1)                         # [E, N, obs] -> [E*N, obs]
    live = live_tokens(*task.split_obs(obs), n_his)                            # [E*N, L]
    return live & torch.as_tensor(np.repeat(step.active, N))[:, None]


def task_tally(task: envs.Task, steps: list, n_his: int, nu: tuple[int, ...]) -> Tally:
    """The Tally of a task's recorded steps (learners.AttnStep list)."""
    Ka, Ke = task.n_agents - 1, task.n_entities
    types, names, tally = token_types(Ka, Ke, n_his), layer_names(nu), Tally()
    for s in steps:
        E, N = s.actions.shape
        live = step_live(task, s, n_his)                                       # [E*N, L]
        attacked = (attacked_token(torch.as_tensor(s.actions).reshape(-1), task.n_base_actions, Ka, Ke)
                    if task.entity_actions else torch.full((E * N,), -1))
        if len(s.attn) != len(names):
            raise ValueError(f"{len(s.attn)} recorded attention maps per step, expected {len(names)} (nu={nu})")
        for layer, attn in zip(names, s.attn):
            tally.add(layer, types, step_statistics(attn.double(), live, attacked, n_his))
    return tally


# ----------------------------------------------------------------------------------------------
# from a checkpoint: attention.json and the command line

EVAL_BATCH = 32          # train.evaluate's simulator batch: rollouts of that many episodes reuse its compiled SMAX
TASK_FIELDS = ("d_own", "d_oa", "d_en", "n_base_actions", "entity_actions")   # what a task fixes of the Q-network


def load_agent(path, device="cpu") -> tuple[stairs.StairsAgent, dict, str]:
    """The acting Q-network of a train.py checkpoint (its "model", "config" and "args"), in eval
    mode, with that run's arguments (a dict) and simulator. RunError for a model without STAIRS's
    token layout (own, ally and enemy tokens, then LH [and HH]), such as the continuous actor-critic."""
    ckpt = load_checkpoint(path, ("model", "config", "args"))
    config, args = ckpt["config"], ckpt["args"]
    what = f"{path} ({args.get('algo')} on {args.get('task_set')})"
    if config.get("action_space", "discrete") != "discrete":
        raise RunError(f"{what}: the continuous actor-critic (stairs_td3bc.JointNet) attends over joint tokens, not "
                       f"STAIRS's token layout (own, ally, enemy, LH, HH) that the attention statistics and "
                       "figures read")
    try:
        config = migrate(ckpt, stairs_public.PublicConfig)["config"]
        agent = stairs_public.build_agent(
            stairs_public.PublicConfig(**{**config, "nu": tuple(config.get("nu", ()))})).to(device)
        agent.load_state_dict(ckpt["model"])
    except (TypeError, ValueError, RuntimeError) as e:
        raise RunError(f"{what}: not a Q-network with STAIRS's token layout (own, ally, enemy, LH, HH) "
                       f"({str(e).splitlines()[0]})") from None
    return agent.eval(), args, args.get("env") or envs.TASK_SETS[args["task_set"]].env


def checked_task(agent: stairs.StairsAgent, name: str, env: str) -> envs.Task:
    """Task `name` of simulator `env`, if the agent's token sizes and action layout fit it (RunError
    naming what differs otherwise)."""
    try:
        task = envs.get_task(name, env)
    except ValueError as e:
        raise RunError(f"--task {name}: {e}") from None
    sizes = stairs.TaskSizes.of(task)
    bad = [f"{k} {sizes[k]} (the model's {getattr(agent.cfg, k)})" for k in TASK_FIELDS
           if sizes[k] != getattr(agent.cfg, k)]
    if bad:
        raise RunError(f"--task {name} ({env}) does not fit the checkpoint's model: {', '.join(bad)}; choose a map "
                       f"of the kind it was trained on")
    return task


def write_stats(run_dir: Path, agent, env: str, task_names, n_episodes: int, seed: int, device, pictures=()) -> dict:
    """attention_stats of `agent` on the tasks, with what they were computed from, written to
    run_dir/attention.json (atomically); returns that dict: "episodes", "seed" (attention_stats'
    arguments), "tasks", "layers" (the layer applications in order), "last_layer" (the one the Q
    head reads), "per_task" and "all" (attention_stats'), and "pictures" (not in the file) when asked."""
    names = layer_names(agent.cfg.nu)
    out = {"episodes": n_episodes, "seed": seed, "tasks": list(task_names), "layers": names, "last_layer": names[-1],
           **attention_stats(agent, env, task_names, n_episodes, seed, device, pictures)}
    atomic_write(Path(run_dir) / "attention.json",
                 json.dumps({k: v for k, v in out.items() if k != "pictures"}, indent=1, allow_nan=False))
    return out


HEADLINE = ("entropy", "history_mass", "attacked_mass")


def headline(stats: dict) -> dict:
    """The numbers a results table shows of an attention.json: the own token's query in the last
    layer application, over all tasks: {statistic of HEADLINE: value or None}."""
    own = stats["all"][stats["last_layer"]]["own"]
    return {k: own[k] for k in HEADLINE}
