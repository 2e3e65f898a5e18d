"""The paper's attention figures from checkpoints (section "Attention Dynamics over Time" and the
appendix "Visualization of attention map"), commands of training/attention.py:

    python -m tools.figures temporal --ckpt A.pt [--ckpt B.pt] --task 3m --steps 0 4 8 --out temporal.png
    python -m tools.figures average --ckpt A.pt [--ckpt B.pt] --task-set marine_easy --out average.png

`temporal`: one greedy episode of each checkpoint; for every agent (one row) and each chosen step
(one column) the agent's attention map, queries (rows) x keys (columns) over the tokens own, A0..
(the other agents, in the observation's order), E0.. (environment entities: enemies, landmarks),
LH, HH (the history tokens h_L, h_H; UPDeT-m has only LH), averaged over heads, raw weights as the
model used them. Tokens that are not live (attention.live_tokens: an unseen or eliminated unit) are
drawn lighter, and the whole map of an eliminated agent too. `average`: each task's attention map
averaged over every step of running episodes and every live agent and head, over the live keys
(attention.live_weights, as attention.attention_stats); one column per task. With two checkpoints
the first one's rows are drawn above the second's, as the paper draws STAIRS above its baseline.
`--layer` picks the Spatial-Former layer application (attention.layer_names; default the last, the
one the Q head reads).
"""
from __future__ import annotations

import argparse
from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch

import envs
from training import attention
from worlds.files import RunError, command_line, save_figure


class Episode(NamedTuple):
    """One greedy episode of T steps (learners.AttnStep's recording, one env), with the layer's
    attention averaged over heads."""
    attn: np.ndarray          # [T, N, L, L] queries x keys of each agent at each step
    live: np.ndarray          # [T, N, L] bool live tokens (attention.live_tokens)
    actions: np.ndarray       # [T, N] the greedy actions
    obs: np.ndarray           # [T+1, N, obs_dim] observations, the last after the last step
    state: np.ndarray         # [T+1, state_dim] world states, likewise
    returns: float            # the episode's return
    won: bool


def token_labels(task: envs.Task, n_his: int) -> list[str]:
    """own, A0.. (other agents), E0.. (entities), LH[, HH]: the paper's names of the L tokens."""
    return ["own", *[f"A{j}" for j in range(task.n_agents - 1)], *[f"E{j}" for j in range(task.n_entities)],
            *["LH", "HH"][:n_his]]


def layer_index(agent, layer: int) -> int:
    names = attention.layer_names(agent.cfg.nu)
    if not -len(names) <= layer < len(names):
        raise RunError(f"--layer {layer}: the model has {len(names)} layer applications ({', '.join(names)}); "
                       f"valid: {-len(names)} .. {len(names) - 1}")
    return layer % len(names)


def record_episode(agent, task: envs.Task, seed: int, index: int, device, layer: int = -1) -> Episode:
    """Episode `index` of the EVAL_BATCH greedy episodes of attention.greedy_steps(seed, k=0)."""
    if not 0 <= index < attention.EVAL_BATCH:
        raise RunError(f"--episode {index}: valid 0 .. {attention.EVAL_BATCH - 1} (one batch of simulators)")
    li = layer_index(agent, layer)
    steps, eps, stats = attention.greedy_steps(agent, task, attention.EVAL_BATCH, seed, 0, device)
    T, E, N = int(stats["lengths"][index]), attention.EVAL_BATCH, task.n_agents
    attn, live = [], []
    for s in steps[:T]:
        a = s.attn[li]
        attn.append(a.view(E, N, *a.shape[1:])[index].mean(1).numpy())             # [E*N, H, L, L] -> [N, L, L]
        live.append(attention.step_live(task, s, agent.cfg.n_his).view(E, N, -1)[index].numpy())  # [E*N, L] -> [N, L]
    return Episode(np.stack(attn), np.stack(live), eps["actions"][index, :T, :, 0], eps["obs"][index, :T + 1],
                   eps["state"][index, :T + 1], float(stats["returns"][index]), bool(stats["wins"][index]))


def average_map(agent, task: envs.Task, n_episodes: int, seed: int, k: int, device, layer: int = -1) -> np.ndarray:
    """The task's attention map [L, L] averaged over the rows (step of a running episode, live agent,
    head) in which each query token is live, over the live keys (attention.live_weights) of
    attention.greedy_steps(seed, k)'s episodes; NaN for a query that is never live."""
    li = layer_index(agent, layer)
    steps, _, _ = attention.greedy_steps(agent, task, n_episodes, seed, k, device)
    total, rows = 0.0, 0
    for s in steps:
        w = attention.live_weights(s.attn[li].double(), attention.step_live(task, s, agent.cfg.n_his))  # [R, H, L, L]
        ok = ~w[..., 0].isnan()                                                   # [R, H, L] rows kept
        total = total + torch.where(ok[..., None], w, 0.0).sum((0, 1))            # [L, L]
        rows = rows + ok.sum((0, 1))                                              # [L]
    return (total / rows[:, None]).numpy()                                        # 0 / 0 = NaN: never live


# ----------------------------------------------------------------------------------------------
# drawing


def pyplot():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def draw_map(ax, a: np.ndarray, labels: list[str], shade: np.ndarray | None = None, faded: bool = False,
             xticks: bool = True, yticks: bool = True):
    """One attention map a [L, L] (queries x keys) on `ax`, colours 0..1; `shade` [L, L] bool cells
    drawn lighter, `faded` the whole map lighter."""
    ax.imshow(a, cmap="viridis", vmin=0, vmax=1, alpha=0.3 if faded else 1.0)
    if shade is not None:
        over = np.zeros((*a.shape, 4))
        over[..., :3], over[..., 3] = 1.0, 0.6 * shade                               # white veil
        ax.imshow(over)
    ax.set_xticks(range(len(labels)), labels if xticks else [], rotation=90, fontsize=6)
    ax.set_yticks(range(len(labels)), labels if yticks else [], fontsize=6)


def colour_bar(plt, fig, label: str, **where):
    """The 0..1 colour scale of draw_map, placed by `where` (fig.colorbar's ax / cax, shrink)."""
    fig.colorbar(plt.cm.ScalarMappable(plt.Normalize(0, 1), "viridis"), **where).set_label(label, fontsize=7)


def cell_size(L: int) -> float:
    return max(1.6, 0.14 * L)


def plot_temporal(blocks: list[tuple[str, Episode, list[str]]], steps: list[int], title: str, path: Path):
    """blocks: (label, episode, token labels) per checkpoint, drawn one below the other; one row per
    agent, one column per step."""
    plt = pyplot()
    for label, ep, _ in blocks:
        if max(steps) >= len(ep.attn):
            raise RunError(f"--steps {max(steps)}: the episode of {label} has steps 0 .. {len(ep.attn) - 1}")
    n_rows = sum(ep.attn.shape[1] for _, ep, _ in blocks)
    size = cell_size(max(len(lab) for _, _, lab in blocks))
    fig, axes = plt.subplots(n_rows, len(steps), figsize=(size * len(steps) + 1.2, size * n_rows + 0.6),
                             squeeze=False, layout="constrained")
    row = 0
    for label, ep, labels in blocks:
        N = ep.attn.shape[1]
        for i in range(N):
            for c, t in enumerate(steps):
                ax, live = axes[row, c], ep.live[t, i]
                draw_map(ax, ep.attn[t, i], labels, ~live[:, None] | ~live[None, :], faded=not live[0],
                              xticks=i == N - 1, yticks=c == 0)
                if row == 0:
                    ax.set_title(f"t={t}", fontsize=8)
                if c == 0:
                    ax.set_ylabel(f"{label}\nagent {i}" if i == 0 else f"agent {i}", fontsize=7)
            row += 1
    fig.suptitle(title, fontsize=9)
    colour_bar(plt, fig, "attention weight", ax=axes, shrink=0.7)
    save_figure(fig, path, dpi=100)
    plt.close(fig)


def plot_average(blocks: list[tuple[str, dict[str, tuple[np.ndarray, list[str]]]]], title: str, path: Path):
    """blocks: (label, {task: (average map, token labels)}) per checkpoint, one row each."""
    plt = pyplot()
    tasks = list(blocks[0][1])
    size = cell_size(max(len(lab) for _, maps in blocks for _, lab in maps.values()))
    fig, axes = plt.subplots(len(blocks), len(tasks), figsize=(size * len(tasks) + 1.4, size * len(blocks) + 0.8),
                             squeeze=False, layout="constrained")
    for r, (label, maps) in enumerate(blocks):
        for c, task in enumerate(tasks):
            a, labels = maps[task]
            draw_map(axes[r, c], a, labels, np.isnan(a))
            axes[r, c].set_title(task, fontsize=8)
            if c == 0:
                axes[r, c].set_ylabel(label, fontsize=7)
    fig.suptitle(title, fontsize=9)
    colour_bar(plt, fig, "mean weight (live keys)", ax=axes, shrink=0.8)
    save_figure(fig, path, dpi=100)
    plt.close(fig)


# ----------------------------------------------------------------------------------------------
# the commands (training/attention.py's subcommands)


def checkpoint_label(args: dict, agent, layer: int) -> str:
    return f"{args['algo']} seed {args['seed']}, {attention.layer_names(agent.cfg.nu)[layer_index(agent, layer)]}"


def loaded(ns) -> list[tuple]:
    """(agent, args, env) of each --ckpt; the checkpoints must run on one simulator."""
    out = [attention.load_agent(p, ns.device) for p in ns.ckpt]
    if len({env for _, _, env in out}) > 1:
        raise RunError(f"--ckpt: the checkpoints run on different simulators ({', '.join(e for _, _, e in out)})")
    return out


def temporal_command(ns):
    if min(ns.steps) < 0:
        raise RunError(f"--steps {min(ns.steps)}: steps are 0 or more")
    blocks = []
    for agent, args, env in loaded(ns):
        task = attention.checked_task(agent, ns.task, env)
        ep = record_episode(agent, task, ns.seed, ns.episode, ns.device, ns.layer)
        blocks.append((checkpoint_label(args, agent, ns.layer), ep, token_labels(task, agent.cfg.n_his)))
    plot_temporal(blocks, ns.steps, f"{ns.task}: attention of each agent (queries x keys), episode {ns.episode}, "
                  f"seed {ns.seed}", Path(ns.out))
    print(f"{ns.out}: " + "; ".join(f"{lab}: {len(ep.attn)} steps, {'won' if ep.won else 'lost'}"
                                    for lab, ep, _ in blocks))


def average_command(ns):
    ts = envs.TASK_SETS.get(ns.task_set)
    if ts is None:
        raise RunError(f"--task-set {ns.task_set!r}: valid: {', '.join(envs.TASK_SETS)}")
    tasks = ns.tasks or list(ts.eval)
    blocks = []
    for agent, args, env in loaded(ns):
        maps = {}
        for k, name in enumerate(tasks):
            task = attention.checked_task(agent, name, env)
            maps[name] = (average_map(agent, task, ns.episodes, ns.seed, k, ns.device, ns.layer),
                          token_labels(task, agent.cfg.n_his))
        blocks.append((checkpoint_label(args, agent, ns.layer), maps))
    plot_average(blocks, f"{ts.name}: attention averaged over {ns.episodes} episodes per task, seed {ns.seed}",
                 Path(ns.out))
    print(f"{ns.out}: {len(blocks)} checkpoint(s) x {len(tasks)} tasks")


COMMANDS = {"temporal": temporal_command, "average": average_command}


def add_commands(sub):
    """The `temporal` and `average` subcommands."""
    t = sub.add_parser("temporal", help="the temporal attention map of one episode (the paper's 3m figure)")
    a = sub.add_parser("average", help="the attention map averaged over whole episodes, per task of a set")
    for c in (t, a):
        c.add_argument("--ckpt", action="append", required=True, help="a train.py checkpoint; twice: first drawn above")
        c.add_argument("--seed", type=int, default=0, help="simulator seed (attention.greedy_steps)")
        c.add_argument("--layer", type=int, default=-1, help="layer application (default -1: the last)")
        c.add_argument("--out", required=True, help="the PNG to write")
    t.add_argument("--task", required=True, help="the map (any of the checkpoint's kind, seen or unseen)")
    t.add_argument("--steps", type=int, nargs="+", default=[0, 4, 8], help="steps to draw (default 0 4 8)")
    t.add_argument("--episode", type=int, default=0, help=f"which of the {attention.EVAL_BATCH} episodes (default 0)")
    a.add_argument("--task-set", required=True, help="task set: " + ", ".join(envs.TASK_SETS))
    a.add_argument("--tasks", nargs="+", help="only these tasks (default: every task of the set)")
    a.add_argument("--episodes", type=int, default=attention.EVAL_BATCH, help="greedy episodes per task (default 32)")


def stats_command(ns):
    for d in map(Path, ns.run_dir):
        agent, args, env = attention.load_agent(d / "ckpt.pt", ns.device)
        episodes = args["eval_episodes"] if ns.episodes is None else ns.episodes
        seed = args["seed"] if ns.seed is None else ns.seed
        out = attention.write_stats(d, agent, env, envs.TASK_SETS[args["task_set"]].eval, episodes, seed, ns.device)
        print(f"{d / 'attention.json'}: {args['algo']}, {episodes} episodes per task, seed {seed}; own-token query of "
              f"{out['last_layer']}: " + ", ".join(f"{k} {v:.3f}" if v is not None else f"{k} n/a"
                                                   for k, v in attention.headline(out).items()))


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="command", required=True)
    st = sub.add_parser("stats", help="attention.json of each run directory's ckpt.pt (every task of its set)")
    st.add_argument("run_dir", nargs="+", help="run directories (train.py's <run>/seed<k>) with a ckpt.pt")
    st.add_argument("--episodes", type=int, default=None,
                    help="greedy episodes per task (default: the run's --eval-episodes)")
    st.add_argument("--seed", type=int, default=None, help="attention_stats' seed (default: the run's seed)")
    add_commands(sub)
    for c in sub.choices.values():
        c.add_argument("--device", default="cpu")
        c.add_argument("--threads", type=int, default=1, help="torch threads (default 1, as train.py)")
    ns = p.parse_args(argv)
    with command_line():
        for flag in ("threads", "episodes"):
            if getattr(ns, flag, None) is not None and getattr(ns, flag) < 1:
                raise RunError(f"--{flag} {getattr(ns, flag)}: must be 1 or more")
        torch.set_num_threads(ns.threads)
        (stats_command if ns.command == "stats" else COMMANDS[ns.command])(ns)


if __name__ == "__main__":
    main()
