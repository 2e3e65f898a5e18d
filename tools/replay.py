"""An episode replay: one greedy SMAX (or grid-world CN) episode of a checkpoint, step by step, as a GIF.

    python -m tools.replay --ckpt runs/<run>/seed0/ckpt.pt --task 4m --out replay.gif

Left, the map around the units at each step (the world state): allies (one colour each) and
enemies (red), a health bar over each unit, an eliminated unit as a grey cross where it fell; the
attacks of the step that follows, an ally's (its greedy action, "attack enemy j") as a solid arrow,
an enemy's as a dashed red arrow (the enemy's last attack, as the allies observe it one step later:
feature 5 of an enemy slot is its attack action / (n_allies + 4), action 5 + k attacking ally
n_allies - 1 - k, SMAX's numbering); each living ally's attention, the own token's query row of the
layer that the Q head reads (mean over heads), as lines in its colour to the units it attends, width
by weight (units it does not see have no token and no line). Right, those rows of every agent over
the keys own, A0.. (allies by their index), E0.., LH, HH; an eliminated agent's row blank. Any SMAX
map of the checkpoint's kind, seen or unseen; the episode is number --episode of
figures.record_episode's batch. It prints the seconds it took (loading, simulation and drawing).
A grid-world CN checkpoint draws the whole grid, agents as circles and landmarks (E0..) as red
squares, no health and no attacks (CN has neither).
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from tools import figures
from training import attention
from worlds.files import RunError, atomic_write_with, command_line
from worlds.smax import SMAX_MAP_SIZE

AGENT_COLOURS = "Dark2"                   # one per ally (8, no red: enemies are red)


def units(task, state: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """state [state_dim] -> (health fraction [M], position [M, 2] (x, y)) of the agents, then the
    entities: SMAX's world state (10 values per unit first; all zero for a dead unit); the grid
    world's cells (x = column, y = size - 1 - row: north up), every unit at health 1."""
    M = task.n_agents + task.n_entities
    if task.env == "grid":
        cells = np.concatenate(task.positions(state)).astype(float)                 # [M, 2] (row, col)
        return np.ones(M), np.stack([cells[:, 1], task.size - 1 - cells[:, 0]], 1)
    u = state[:10 * M].reshape(M, 10)
    return u[:, 0], u[:, 1:3]


def enemy_targets(task, obs: np.ndarray) -> np.ndarray:
    """The ally each enemy attacked in the step before `obs` [N, obs_dim], as the living allies see
    it -> [K] ally index, -1 where no ally sees an attack."""
    N = task.n_agents
    action = np.rint(obs[:, task.en_idx[:, 5]] * (N + 4)).astype(int).max(0)      # [N, K] -> [K]; 0 where unseen
    return np.where(action >= 5, N - 1 - (action - 5), -1)


def own_rows(task, ep: figures.Episode, t: int) -> np.ndarray:
    """Each agent's own-token query row at step t over the keys own, A0..A{N-1} (by ally index, NaN
    at its own), E0.., history -> [N, 1 + N + K + n_his]; NaN rows for eliminated agents."""
    N, L = task.n_agents, ep.attn.shape[-1]
    out = np.full((N, L + 1), np.nan)                                             # the N - 1 ally tokens as N columns
    for i in range(N):
        if not ep.live[t, i, 0]:
            continue
        row = ep.attn[t, i, 0]                                                    # [L] the own token's query
        allies = [j for j in range(N) if j != i]                                  # the observation's order
        out[i, 0], out[i, 1 + np.array(allies)], out[i, 1 + N:] = row[0], row[1:N], row[N:]
    return out


def frame_lines(task, ep: figures.Episode, t: int) -> list[tuple[int, int, float]]:
    """The attention lines of step t: (agent i, unit u (allies 0..N-1, then enemies N..), weight) for
    every living agent and every live ally or enemy token of its own query row."""
    N = task.n_agents
    lines = []
    for i in range(N):
        if not ep.live[t, i, 0]:
            continue
        allies = [j for j in range(N) if j != i]
        for k, u in enumerate(allies + list(range(N, N + task.n_entities))):
            if ep.live[t, i, 1 + k]:
                lines.append((i, u, float(ep.attn[t, i, 0, 1 + k])))
    return lines


def extent(task, ep: figures.Episode, margin: float = 3.0) -> tuple[tuple, tuple]:
    """x and y limits around every living unit of the episode (a square, inside the map); the whole
    grid of a grid world."""
    if task.env == "grid":
        return (-0.5, task.size - 0.5), (-0.5, task.size - 0.5)
    pts = np.concatenate([units(task, s)[1][units(task, s)[0] > 0] for s in ep.state])     # [*, 2]
    centre, half = (pts.min(0) + pts.max(0)) / 2, max((pts.max(0) - pts.min(0)).max() / 2 + margin, 6.0)
    lo = np.clip(centre - half, 0, max(SMAX_MAP_SIZE - 2 * half, 0))
    return (lo[0], lo[0] + 2 * half), (lo[1], lo[1] + 2 * half)


def draw_frame(ax, side, task, ep: figures.Episode, t: int, last_pos: np.ndarray, title: str):
    """Step t on the map `ax` (its units, attacks and attention lines replace the last frame's) and
    in the attention rows `side` (the image of replay's first frame, its data replaced)."""
    import matplotlib.pyplot as plt
    for artist in [*ax.lines, *ax.collections, *ax.texts]:
        artist.remove()
    N, K = task.n_agents, task.n_entities
    health, pos = units(task, ep.state[t])
    alive = health > 0
    last_pos[alive] = pos[alive]
    colours = plt.get_cmap(AGENT_COLOURS)
    T = len(ep.attn)
    if t < T:
        for i, u, w in frame_lines(task, ep, t):
            ax.plot(*zip(last_pos[i], last_pos[u]), color=colours(i % 8), lw=0.3 + 6 * w, alpha=0.6, zorder=1)
        for i, a in enumerate(ep.actions[t]):
            if alive[i] and a >= task.n_base_actions:
                ax.annotate("", last_pos[N + a - task.n_base_actions], last_pos[i],
                            arrowprops=dict(arrowstyle="->", color="navy", lw=1.2), zorder=3)
        for j, i in enumerate(enemy_targets(task, ep.obs[t + 1]) if task.env == "smax" else []):
            if i >= 0 and alive[N + j]:
                ax.annotate("", last_pos[i], last_pos[N + j],
                            arrowprops=dict(arrowstyle="->", color="firebrick", lw=1.0, ls="--"), zorder=3)
    for u in range(N + K):
        if not alive[u] and not last_pos[u].any():
            continue                                                              # never seen alive (not in this map)
        x, y = last_pos[u]
        colour = colours(u % 8) if u < N else "tab:red"
        if task.env == "grid":                                                    # landmarks: squares, no health
            ax.scatter([x], [y], s=90, color=colour if u < N else "none", edgecolor="k" if u < N else "tab:red",
                       marker="o" if u < N else "s", lw=1.0, zorder=4)
        elif alive[u]:
            ax.scatter([x], [y], s=90, color=colour, edgecolor="k", lw=0.5, zorder=4)
            ax.plot([x - 0.6, x - 0.6 + 1.2 * health[u]], [y + 0.7, y + 0.7], color="limegreen", lw=2.5, zorder=5)
        else:
            ax.scatter([x], [y], s=50, marker="x", color="grey", zorder=4)
        name = f"A{u}" if u < N else f"E{u - N}"
        ax.text(x, y - (0.45 if task.env == "grid" else 1.0), name, ha="center", fontsize=6,
                color=colour if alive[u] else "grey")
    ax.set_title(title, fontsize=8)
    side.images[0].set_data(np.ma.masked_invalid(own_rows(task, ep, min(t, T - 1))))
    side.set_title(f"own-token query rows, t={min(t, T - 1)}", fontsize=8)


def replay(agent, task, seed: int, index: int, out: Path, device="cpu", fps: float = 4.0, dpi: int = 72) -> int:
    """Write the GIF of episode `index` (figures.record_episode) to `out`; returns its frame count
    (the episode's steps + 1: the last frame is the state after the last step)."""
    from matplotlib.animation import PillowWriter
    plt = figures.pyplot()
    ep = figures.record_episode(agent, task, seed, index, device)
    N, K = task.n_agents, task.n_entities
    labels = ["own", *[f"A{j}" for j in range(N)], *[f"E{j}" for j in range(K)], *["LH", "HH"][:agent.cfg.n_his]]
    fig, (ax, side, cax) = plt.subplots(1, 3, figsize=(9.0, 4.5), gridspec_kw={"width_ratios": [1.0, 1.0, 0.04]},
                                        layout="constrained")
    figures.colour_bar(plt, fig, "attention weight", cax=cax)
    xlim, ylim = extent(task, ep)
    ax.set(xlim=xlim, ylim=ylim, aspect="equal", xticks=[], yticks=[])
    # draw_map's scale
    side.imshow(np.ma.masked_invalid(own_rows(task, ep, 0)), cmap="viridis", vmin=0, vmax=1, aspect="auto")
    side.set_xticks(range(len(labels)), labels, rotation=90, fontsize=6)
    side.set_yticks(range(N), [f"agent {i}" for i in range(N)], fontsize=6)
    last_pos = np.zeros((N + K, 2))
    def write(tmp):                                    # every frame into a temporary GIF, renamed when whole
        writer = PillowWriter(fps=fps)
        with writer.saving(fig, str(tmp), dpi):
            for t in range(len(ep.attn) + 1):
                end = "" if t < len(ep.attn) else f" (end: {'won' if ep.won else 'lost'}, return {ep.returns:.1f})"
                draw_frame(ax, side, task, ep, t, last_pos, f"{task.name}, episode {index}, step {t}{end}")
                writer.grab_frame()
                fig.set_layout_engine("none")                                     # the first frame's layout for all
    atomic_write_with(Path(out), write)
    plt.close(fig)
    return len(ep.attn) + 1


def main(argv=None):
    import torch
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--ckpt", required=True, help="a train.py checkpoint of a StarCraft task set (SMAX) or of cn (grid)")
    p.add_argument("--task", required=True, help="the map (seen or unseen), e.g. 4m, cn-5")
    p.add_argument("--out", default="replay.gif", help="the GIF to write")
    p.add_argument("--episode", type=int, default=0, help=f"which of the {attention.EVAL_BATCH} episodes (default 0)")
    p.add_argument("--seed", type=int, default=0, help="simulator seed (attention.greedy_steps)")
    p.add_argument("--fps", type=float, default=4.0)
    p.add_argument("--dpi", type=int, default=72)
    p.add_argument("--device", default="cpu")
    ns = p.parse_args(argv)
    with command_line():
        torch.set_num_threads(1)
        t0 = time.perf_counter()
        agent, args, env = attention.load_agent(ns.ckpt, ns.device)
        if env not in ("smax", "grid"):
            raise RunError(f"--ckpt {ns.ckpt}: its task set {args['task_set']} runs on {env}; the replay draws SMAX "
                           f"episodes (StarCraft task sets) and grid-world ones (cn)")
        frames = replay(agent, attention.checked_task(agent, ns.task, env), ns.seed, ns.episode, Path(ns.out),
                        ns.device, ns.fps, ns.dpi)
        print(f"{ns.out}: {frames} frames ({frames - 1} steps) in {time.perf_counter() - t0:.1f} s")


if __name__ == "__main__":
    main()
