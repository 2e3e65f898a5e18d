"""Result tables and learning curves: a run's table and plots (train.py) and a sweep folder's
report in the paper's layout (printed by sweep.py after its trials). The generated Markdown built from
these (README and docs/ blocks, claims, results pages) is tools/pages.py's: `python -m tools.pages`.
"""
from __future__ import annotations

import collections
import csv
import io
import itertools
import json
from pathlib import Path

import numpy as np

import envs
import stairs
from models import stairs_public
from training import algorithms, attention, evidence, learners
from worlds.files import RunError, atomic_write, save_figure

ROOT = Path(__file__).resolve().parents[1]   # the checkout
PAPER = ROOT / "results" / "paper.json"      # the paper's result tables, transcribed (checked against the .tex)
PAPER_ALGOS = ("stairs", "updet-m", "updet-bc", "odis", "hissd")  # its methods that this project also runs

# ----------------------------------------------------------------------------------------------
# one run


def plot_learning_curve(history, task_set, path: Path, metrics: Path, what=learners.WIN_RATE):
    """Evaluation (`what` = algorithms.metric) and the main stage's loss terms over updates (the records
    of a pre-training stage carry no TD term)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(10, 3.6))
    upd = [h["update"] for h in history]
    unseen = [n for n in task_set.eval if n not in task_set.train]
    for label, names in (("source avg", task_set.train), ("unseen avg", unseen)):
        if names:
            ax1.plot(upd, [what[2] * np.mean([h["results"][n][what[0]] for n in names]) for h in history], "o-",
                     label=label)
    ax1.set(xlabel="update", ylabel=what[1], title="greedy evaluation",
            **({"ylim": (-2, 102)} if what[0] == "win_rate" else {}))
    ax1.legend()
    recs = [json.loads(line) for line in open(metrics) if '"loss"' in line]
    for key, label in (("td", "TD"), ("reg", "regulariser")):           # the terms a record has (a stage may lack one)
        have = [r for r in recs if key in r]
        ax2.plot([r["update"] for r in have], [r[key] for r in have], label=label)
    ax2.set(xlabel="update", title="loss terms", yscale="log")
    ax2.legend()
    fig.tight_layout()
    save_figure(fig, path, dpi=110)
    plt.close(fig)



def results_table(per_seed: list[dict], task_set, reference: dict, title: str,
                  what=learners.WIN_RATE) -> tuple[str, list[dict]]:
    """Markdown table in the paper's layout: source tasks, unseen tasks, averages; mean +- sample std over seeds.
    `what` (algorithms.metric): the win rate in %, or the return of a MaMuJoCo task set."""
    key, label_, scale = what
    rows = []
    fmt = lambda vals: evidence.spread(scale * np.asarray(vals))
    pct = " %" if key == "win_rate" else ""
    lines = [f"### {title}", "", f"| task | {label_} | behaviour policy{pct} |", "|---|---|---|"]
    groups = [("Source", list(task_set.train)), ("Unseen", [n for n in task_set.eval if n not in task_set.train])]
    for label, names in groups:
        if not names:
            continue
        lines.append(f"| **{label} tasks** | | |")
        for n in names:
            vals = [r["results"][n][key] for r in per_seed]
            ref = reference.get(n)
            lines.append(f"| {n} | {fmt(vals)} | {'n/a' if ref is None else f'{scale * ref:.1f}'} |")
            rows.append({"task": n, "group": label.lower(), f"{key}_mean": float(np.mean(vals)),
                         f"{key}_std": seed_sd(vals), "seeds": len(vals), f"behaviour_{key}": ref})
    for label, names in groups + [("Overall", list(task_set.eval))]:
        if names:
            per = [np.mean([r["results"][n][key] for n in names]) for r in per_seed]
            lines.append(f"| *{label} avg* | {fmt(per)} | |")
            rows.append({"task": f"{label.lower()}_avg", "group": "avg", f"{key}_mean": float(np.mean(per)),
                         f"{key}_std": seed_sd(per), "seeds": len(per), f"behaviour_{key}": None})
    return "\n".join(lines), rows


def seed_sd(vals) -> float | None:
    """A results row's spread: the sample std over seeds (evidence.sd), None for one seed."""
    return evidence.sd(vals) if len(vals) > 1 else None


def write_results(run_dir: Path, md: str, rows: list[dict], extra: dict):
    run_dir.mkdir(parents=True, exist_ok=True)                             # a folder of trials without its task-set one
    atomic_write(run_dir / "results.md", md + "\n")
    table = io.StringIO()
    w = csv.DictWriter(table, fieldnames=list(rows[0]), lineterminator="\r\n")   # csv's own line ends, as before
    w.writeheader()
    w.writerows(rows)
    atomic_write(run_dir / "results.csv", table.getvalue())
    atomic_write(run_dir / "results.json", json.dumps({"rows": rows, **extra}, indent=2))


# ----------------------------------------------------------------------------------------------


def plot_attention(maps: dict[str, tuple[list[np.ndarray], list[str]]], path: Path, n_times: int = 4):
    """Attention maps like the paper's figures: one row per task of `maps` (attention.picture:
    queries x keys per step and the token labels), at `n_times` steps spread over the episode."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(len(maps), n_times, figsize=(3.2 * n_times, 3.2 * len(maps)), squeeze=False)
    for row, (name, (attn, labels)) in zip(axes, maps.items()):
        times = np.unique(np.linspace(0, len(attn) - 1, n_times).round().astype(int))
        for ax, t in zip(row, times):
            a = attn[t]
            ax.imshow(a, cmap="viridis", vmin=0, vmax=max(a.max(), 1e-6))
            ax.set_xticks(range(len(labels)), labels, rotation=90, fontsize=6)
            ax.set_yticks(range(len(labels)), labels, fontsize=6)
            ax.set_title(f"{name}, t={t}", fontsize=9)
        for ax in row[len(times):]:
            ax.axis("off")
    fig.supxlabel("keys")
    fig.supylabel("queries")
    fig.tight_layout()
    save_figure(fig, path, dpi=120)
    plt.close(fig)


# ----------------------------------------------------------------------------------------------
# a sweep folder


def finished(out: Path) -> dict:
    """{(task set, quality, label): [{seed, steps, summary, evals, updates_per_s, training, attention}]} of every
    finished trial under out, label being the algorithm or algorithm+public_x (the folder's name after
    `<task set>-<quality>-`): evals are the metrics.jsonl evaluation records, training its main stage's
    training records, updates_per_s its training-speed readings (one per logged window), attention its
    attention.json (attention.write_stats) or None."""
    groups = {}
    for summary in sorted(out.glob("*/seed*/summary.json")):
        d = summary.parent
        args = json.loads((d / "config.json").read_text())["args"]
        records = [json.loads(line) for line in (d / "metrics.jsonl").read_text().splitlines()]
        label = d.parent.name.removeprefix(f"{args['task_set']}-{args['quality']}-")
        groups.setdefault((args["task_set"], args["quality"], label), []).append(
            {"seed": args["seed"], "steps": args["steps"], "summary": json.loads(summary.read_text()),
             "evals": [r for r in records if "eval" in r],
             "updates_per_s": [r["updates_per_s"] for r in records if "updates_per_s" in r],
             "training": [r for r in records if "eval" not in r and r.get("stage") != "pretrain"],
             "attention": json.loads((d / "attention.json").read_text()) if (d / "attention.json").exists() else None})
    for runs in groups.values():
        runs.sort(key=lambda r: r["seed"])
    return groups


def metric(ts: envs.TaskSet) -> tuple[str, str, float]:
    """What a task set's tables show (algorithms.metric): win rate % (StarCraft, CN) or return (MaMuJoCo)."""
    return algorithms.metric(envs.get_task(ts.train[0], ts.env))


def cell(row: dict, what=learners.WIN_RATE) -> str:
    """'mean ± sample std' of a results row (the mean alone for one seed)."""
    key, _, scale = what
    m = scale * row[f"{key}_mean"]
    return f"{m:.1f} ± {scale * row[f'{key}_std']:.1f}" if row["seeds"] > 1 else f"{m:.1f}"


def average_tasks(rows: list[dict]) -> dict[str, list[str]]:
    """The tasks each average row of `rows` (results_table's) is taken over."""
    names = {f"{g}_avg": [r["task"] for r in rows if r["group"] == g] for g in ("source", "unseen")}
    return {**names, "overall_avg": names["source_avg"] + names["unseen_avg"]}


def behaviour_column(ref: dict, rows: list[dict], scale: float = 100.0) -> list[str]:
    """The behaviour policy's win rate (x `scale`: %) or return per task (n/a where it was not
    measured) and its averages over the same tasks as our average rows (blank unless every task has one)."""
    names = average_tasks(rows)
    def avg(task):
        vals = [ref.get(n) for n in names[task]]
        return "" if not vals or None in vals else f"*{scale * np.mean(vals):.1f}*"
    return [avg(r["task"]) if r["group"] == "avg" else "n/a" if ref.get(r["task"]) is None
            else f"{scale * ref[r['task']]:.1f}" for r in rows]


def paper_column(per_task: dict, rows: list[dict]) -> list[str]:
    """The paper's numbers for one (task set, quality, method), aligned with our `rows`: per-task
    means, source / unseen averages of those, and the paper's own Avg row as the overall average."""
    avg = {k: np.mean([per_task[n][0] for n in names]) for k, names in average_tasks(rows).items()}
    avg["overall_avg"] = per_task["avg"][0]
    return [f"{per_task[r['task']][0]:.1f}" if r["group"] != "avg" else f"*{avg[r['task']]:.1f}*" for r in rows]


def averages_table(title: str, q: str, table: dict, labels: list[str], table4: dict | None = None,
                   what=learners.WIN_RATE) -> str:
    """Table 4's layout for one quality: each configuration's number of seeds and averages; with
    `table4` (the paper's ablation numbers of this task set) those beside."""
    head = ["configuration", "seeds", "source avg", "unseen avg", "overall avg"]
    head += ["paper Table 4: seen", "paper Table 4: unseen"] if table4 is not None else []
    lines = [f"### {title}, average {what[1]} (mean ± sample std over seeds)", "",
             "| " + " | ".join(head) + " |", "|---" * len(head) + "|"]
    for label in labels:
        avg = {r["task"]: r for r in table[(q, label)] if r["group"] == "avg"}
        cells = [label, str(avg["overall_avg"]["seeds"]),
                 *(cell(avg[k], what) for k in ("source_avg", "unseen_avg", "overall_avg"))]
        if table4 is not None:
            cells += [str(table4.get(label, {}).get(k, "")) for k in ("source_avg", "unseen_avg")]
        lines.append("| " + " | ".join(cells) + " |")
    if table4 is not None:
        lines += ["", "Table 4's numbers are means over the paper's four dataset qualities (expert, medium, "
                      "medium-expert, medium-replay) at 30,000 steps; this table has one quality."]
    return "\n".join(lines)


LATE = 3   # evaluations in the late average: the final one alone is one noisy point of a curve


def curve(runs: list[dict], names: list[str], key: str) -> tuple[list[int], np.ndarray]:
    """The updates that every seed evaluated and, at each, every seed's average over the tasks
    `names` of metric `key`: ([evals], [seeds, evals])."""
    updates = sorted(set.intersection(*[{e["update"] for e in r["evals"]} for r in runs]))
    per = [[np.mean([e["eval"][n][key] for n in names]) for e in r["evals"] if e["update"] in updates] for r in runs]
    return updates, np.array(per)


def late_average(runs: list[dict], names: list[str], key: str, k: int = LATE) -> tuple[np.ndarray, list[int]]:
    """Per seed, the mean over the last `k` evaluations of its `curve`; returns that [seeds] array
    and the updates it covers."""
    updates, per = curve(runs, names, key)
    return per[:, -k:].mean(1), updates[-k:]


def late_table(ts, configs: dict, what=learners.WIN_RATE) -> str:
    """The number of seeds and the source / unseen / overall averages of each configuration over the
    last LATE evaluations (late_average), mean ± sample std over seeds: a level less sensitive to where a
    noisy curve ends."""
    key, label, _ = what
    groups = {"source avg": list(ts.train), "unseen avg": [n for n in ts.eval if n not in ts.train],
              "overall avg": list(ts.eval)}
    lines = []
    for (q, algo), runs in configs.items():
        cells = []
        for names in groups.values():
            per, updates = late_average(runs, names, key)
            cells.append(cell({f"{key}_mean": per.mean(), f"{key}_std": seed_sd(per), "seeds": len(per)}, what))
        lines.append(f"| {algo} ({q}) | {len(runs)} | {', '.join(map(str, updates))} | " + " | ".join(cells) + " |")
    return "\n".join([f"### {ts.name}: average {label} over the last {LATE} evaluations "
                      "(mean ± sample std over seeds)", "",
                      "| configuration | seeds | updates | " + " | ".join(groups) + " |",
                      "|---" * (len(groups) + 3) + "|", *lines])


def task_scores(runs: list[dict], names: list[str], key: str, scale: float) -> np.ndarray:
    """Per seed and task, the late_average of that task alone (x `scale`) -> [seeds, tasks]."""
    return np.stack([scale * late_average(runs, [n], key)[0] for n in names], axis=1)


def aggregate_rows(ts, configs: dict, what=learners.WIN_RATE) -> list[dict]:
    """Per configuration with two or more seeds, the interquartile mean of its (seed x task) scores
    (task_scores) on the source and on the unseen tasks with stratified-bootstrap 95% intervals and, for
    every configuration beside STAIRS of the same quality, the probability that STAIRS improves on it
    (evidence.iqm_interval, evidence.poi_interval)."""
    key, _, scale = what
    parts = {"source": list(ts.train), "unseen": [n for n in ts.eval if n not in ts.train]}
    rows = []
    for (q, algo), runs in configs.items():
        if len(runs) < 2:
            continue
        row = {"quality": q, "algo": algo, "seeds": len(runs)}
        for part, names in parts.items():
            if not names:
                continue
            row[f"iqm_{part}"] = evidence.iqm_interval(task_scores(runs, names, key, scale))
            base = configs.get((q, "stairs"))
            if algo != "stairs" and base and len(base) > 1:
                row[f"poi_{part}"] = evidence.poi_interval(task_scores(base, names, key, scale),
                                                           task_scores(runs, names, key, scale))
        rows.append(row)
    return rows


def interval_text(v: tuple | None, digits: int = 1) -> str:
    """'x [lo, hi]' of an (estimate, lo, hi), "" for none."""
    return "" if v is None else f"{v[0]:.{digits}f} [{v[1]:.{digits}f}, {v[2]:.{digits}f}]"


def aggregate_table(ts, rows: list[dict], what=learners.WIN_RATE) -> str:
    """aggregate_rows' `rows` as a Markdown table ("" where no configuration has two seeds)."""
    if not rows:
        return ""
    lines = [f"### {ts.name}: aggregates over (seed x task) scores, last {LATE} evaluations", "",
             f"IQM: the interquartile mean of every seed's {what[1]} on every task of the partition (each task's "
             f"score is the seed's average over its last {LATE} evaluations); P(STAIRS > it): the probability that a "
             "random STAIRS seed scores above a random seed of the configuration on a task, averaged over tasks. "
             f"Intervals: stratified percentile bootstrap, 95%, {evidence.N_RESAMPLES:,} resamples (the seeds of "
             "each task resampled apart; training/evidence.py).", "",
             "| configuration | seeds | source IQM [95% CI] | unseen IQM [95% CI] | P(STAIRS > it), source | "
             "P(STAIRS > it), unseen |", "|---" * 6 + "|"]
    for r in rows:
        lines.append(f"| {r['algo']} ({r['quality']}) | {r['seeds']} | " + " | ".join(
            interval_text(r.get(k), 2 if k.startswith("poi") else 1)
            for k in ("iqm_source", "iqm_unseen", "poi_source", "poi_unseen")) + " |")
    return "\n".join(lines)


def plot_aggregates(ts, rows: list[dict], path: Path, what=learners.WIN_RATE) -> bool:
    """The IQM with its 95% interval of each configuration (aggregate_rows' `rows`), source and unseen
    tasks side by side; returns whether there was anything to draw."""
    parts = [p for p in ("source", "unseen") if rows and f"iqm_{p}" in rows[0]]
    if not rows:
        return False
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(1, len(parts), figsize=(4.2 * len(parts), 0.45 * len(rows) + 1.2), sharey=True,
                             squeeze=False)
    labels = [f"{r['algo']} ({r['quality']}, {r['seeds']} seeds)" for r in rows]
    for ax, part in zip(axes[0], parts):
        est = np.array([r[f"iqm_{part}"] for r in rows])                     # [configs, (iqm, lo, hi)]
        y = np.arange(len(rows))[::-1]
        ax.errorbar(est[:, 0], y, xerr=[est[:, 0] - est[:, 1], est[:, 2] - est[:, 0]], fmt="o", capsize=3)
        ax.set(title=f"{ts.name}: {part} tasks", xlabel=f"IQM {what[1]} (95% CI)", yticks=y)
        ax.set_yticklabels(labels, fontsize=8)
        ax.grid(axis="x", alpha=0.3)
    fig.tight_layout()
    save_figure(fig, path, dpi=110)
    plt.close(fig)
    return True


VALUES = {"q_taken": "Q_tot", "td": "TD loss"}   # terms of the objective of §4.4 (eqs. (6), (7)) that train.py logs


def value_blocks(run: dict, key: str) -> dict[int, float]:
    """{k: the mean of training-record term `key` over the updates after evaluation k - 1, up to
    evaluation k} for k = 1, 2, ... (blocks without a record are left out)."""
    blocks, prev = {}, 0
    for k, e in enumerate(run["evals"], 1):
        vals = [r[key] for r in run["training"] if prev < r["update"] <= e["update"] and key in r]
        if vals:
            blocks[k] = float(np.mean(vals))
        prev = e["update"]
    return blocks


def log_interval(configs: dict) -> str:
    """How often the trials logged a training record, as the records show it: " (one every G updates)" with
    G the most common gap between two, "" where no trial has two."""
    gaps = collections.Counter(b - a for runs in configs.values() for r in runs
                               for a, b in itertools.pairwise(sorted(x["update"] for x in r["training"])))
    return f" (one every {gaps.most_common(1)[0][0]} updates)" if gaps else ""


def values_table(ts_name: str, configs: dict) -> str:
    """Each configuration's Q_tot and TD loss by block of updates between evaluations, mean over seeds
    (a block that some seed lacks is blank): whether the values have settled where the win rates are read."""
    rows = {}
    for (q, algo), runs in configs.items():
        for key, name in VALUES.items():
            blocks = [value_blocks(r, key) for r in runs]
            if all(blocks):
                common = set.intersection(*map(set, blocks))
                rows[f"{algo} ({q}): {name}"] = {k: np.mean([b[k] for b in blocks]) for k in common}
    if not rows:
        return ""
    ks = range(1, max(max(v, default=0) for v in rows.values()) + 1)
    return "\n".join([f"### {ts_name}: Q_tot and TD loss by block of updates (mean over seeds)", "",
                      f"Column k: the mean of the training records{log_interval(configs)} after evaluation k - 1, "
                      "up to evaluation k (the evaluations' updates: the curves), of Q_tot of the data's actions "
                      "(`q_taken` in metrics.jsonl) and of the TD term of the loss.", "",
                      "| configuration | " + " | ".join(map(str, ks)) + " |", "|---" * (len(ks) + 1) + "|",
                      *[f"| {label} | " + " | ".join(f"{v[k]:.2f}" if k in v else "" for k in ks) + " |"
                        for label, v in rows.items()]])


ATTENTION_COLUMNS = {"entropy": "own-query entropy", "history_mass": "history mass",
                     "attacked_mass": "attacked-enemy mass"}


def percents(stats: list[dict], key: str) -> np.ndarray:
    """`key` of each seed's attention statistics that has a value, in % -> [seeds]."""
    return 100.0 * np.array([s[key] for s in stats if s[key] is not None])


def attention_values(runs: list[dict], key: str) -> np.ndarray:
    """Per seed with an attention.json and a value: attention.headline's `key`, in % -> [seeds]."""
    return percents([attention.headline(r["attention"]) for r in runs if r["attention"]], key)


def spread_cells(values: list[np.ndarray]) -> str:
    """Table cells "mean ± std" over seeds of each array of per-seed values (one seed: the value; none: n/a)."""
    return " | ".join(cell({"v_mean": v.mean(), "v_std": seed_sd(v), "seeds": len(v)}, ("v", "", 1.0))
                      if len(v) else "n/a" for v in values)


def attention_table(ts_name: str, configs: dict) -> str:
    """Each configuration's attention statistics (attention.headline of its trials' attention.json),
    mean ± std over the seeds that have them; "" where no trial has one."""
    lines = []
    for (q, algo), runs in configs.items():
        n = sum(r["attention"] is not None for r in runs)
        if n:
            lines.append(f"| {algo} ({q}) | {n} | "
                         + spread_cells([attention_values(runs, k) for k in ATTENTION_COLUMNS]) + " |")
    if not lines:
        return ""
    return "\n".join([f"### {ts_name}: attention of the final greedy policy (%, mean ± sample std over seeds)", "",
                      "The own token's query in the last Spatial-Former layer application, over every task of the set "
                      "(attention.json): its entropy normalised by log(number of live keys) (100 = uniform), its "
                      "weight on the history tokens, and on the enemy the agent attacks (at the steps it attacks).", "",
                      "| configuration | seeds | " + " | ".join(ATTENTION_COLUMNS.values()) + " |", "|---" * 5 + "|",
                      *lines])


def attention_layers_table(ts_name: str, configs: dict) -> str:
    """Every layer application and query token type of each configuration's attention.json (training/attention.py:
    `all`, over every task of the set), mean ± std over the seeds that have it, in a folded block; ""
    where no trial has one. The headline table's figures are this table's `own` row of the last layer."""
    lines = []
    for (q, algo), runs in configs.items():
        stats = [r["attention"] for r in runs if r["attention"]]
        if not stats:
            continue
        for layer in stats[0]["all"]:                                      # the layer applications, in order
            for kind in attention.TOKEN_TYPES:
                per_seed = [s["all"][layer][kind] for s in stats if kind in s["all"].get(layer, {})]
                if not per_seed:
                    continue
                lines.append(f"| {algo} ({q}) | {layer} | {kind} | {len(per_seed)} | "
                             + spread_cells([percents(per_seed, k) for k in ATTENTION_COLUMNS]) + " |")
    if not lines:
        return ""
    return "\n".join([f"<details><summary>{ts_name}: attention by layer application and query token type</summary>", "",
                      "Each row is one layer application (layerM.recJ: layer M, J-th application of the recursion) "
                      "and one type of query token (own, ally, enemy; LH, HH: the history tokens), over every task "
                      "of the set (attention.json): the query's entropy normalised by log(number of live keys) "
                      "(100 = uniform), its weight on the history tokens, and on the enemy the agent attacks (at the "
                      "steps it attacks).", "",
                      "| configuration | layer | query | seeds | entropy | history mass | attacked-enemy mass |",
                      "|---" * 7 + "|", *lines, "", "</details>"])


def report(out: Path) -> str:
    """Write every table and learning curve of `out` from its finished trials; returns the Markdown.

    Beside our columns: the behaviour policy's win rate (computed by the sweep's driver) and, where
    the paper reports the same task set, quality and method, the paper's number (results/paper.json);
    with two or more of STAIRS and its ablations on one quality, a Table-4 layout, and with public-code
    options, their averages beside STAIRS's; then every configuration's averages over its last
    evaluations (late_table) and its training speed."""
    groups = finished(out)
    if not groups:
        raise RunError(f"{out}: no finished trials there (looked for */seed*/summary.json)")
    paper = json.loads(PAPER.read_text())
    mds = []
    for ts_name in sorted({k[0] for k in groups}, key=list(envs.TASK_SETS).index):
        ts, ts_dir = envs.TASK_SETS[ts_name], out / ts_name
        what = metric(ts)
        columns = sorted(((k[1], k[2]) for k in groups if k[0] == ts_name),
                         key=lambda c: (envs.QUALITIES.index(c[0]), *column_order(c[1])))
        qualities = list(dict.fromkeys(q for q, _ in columns))
        algos = {q: [a for qq, a in columns if qq == q] for q in qualities}
        refs = {}
        for q in qualities:
            path = ts_dir / f"behaviour-{q}.json"
            refs[q] = json.loads(path.read_text())["reference"] if path.exists() else {}
        table, long_rows = {}, []
        for q, algo in columns:
            runs = groups[(ts_name, q, algo)]
            steps = sorted({r["steps"] for r in runs})
            title = (f"{algo} on {ts_name}, {q} data, {'/'.join(map(str, steps))} steps, "
                     f"seeds {[r['seed'] for r in runs]}")
            md, rows = results_table([r["summary"] for r in runs], ts, refs[q], title, what)
            att = attention_table(ts_name, {(q, algo): runs})
            md += f"\n\n{att}" if att else ""
            write_results(out / f"{ts_name}-{q}-{algo}", md, rows, {"seeds": [r["seed"] for r in runs]})
            table[(q, algo)] = rows
            long_rows += [{"quality": q, "algo": algo, **row} for row in rows]
        first = table[columns[0]]
        header, cols = [], []                                # cols: one list of cells (aligned with `first`) each
        for q in qualities:
            n_seeds = max(r["seeds"] for a in algos[q] for r in table[(q, a)])
            for algo in algos[q]:
                header.append(f"{q}: {algo}")
                cols.append([cell(r, what) + ("" if r["seeds"] == n_seeds else f" (n={r['seeds']})")
                             for r in table[(q, algo)]])
            header.append(f"{q}: behaviour")
            cols.append(behaviour_column(refs[q], first, what[2]))
            for algo in PAPER_ALGOS:
                per_task = paper["per_task"].get(ts_name, {}).get(q, {}).get(algo)
                if algo in algos[q] and per_task:
                    header.append(f"{q}: {algo} (paper)")
                    cols.append(paper_column(per_task, first))
        lines = [f"### {ts_name}: {what[1]}, mean ± sample std over seeds", "",
                 "| task | " + " | ".join(header) + " |", "|---" * (len(header) + 1) + "|"]
        for i, row in enumerate(first):
            if i == 0 or (row["group"] != first[i - 1]["group"] and row["group"] != "avg"):
                lines.append(f"| **{row['group'].capitalize()} tasks** |" + " |" * len(header))
            label = row["task"] if row["group"] != "avg" else f"*{row['task'].replace('_avg', '').capitalize()} avg*"
            lines.append(f"| {label} | " + " | ".join(c[i] for c in cols) + " |")
        for q in qualities:
            ablations = [a for a in algos[q] if a in stairs.ALGOS[:7]]
            if len(ablations) > 1:
                lines += ["", averages_table(f"{ts_name}: ablations on {q} data", q, table, ablations,
                                             paper["ablation"].get(ts_name, {}), what)]
            options = [a for a in algos[q] if a.startswith("stairs+public_")]
            if options and "stairs" in algos[q]:
                lines += ["", averages_table(f"{ts_name}: the public code's options one at a time, {q} data", q,
                                             table, ["stairs", *options], what=what)]
        configs = {c: groups[(ts_name, *c)] for c in columns}
        lines += ["", late_table(ts, configs, what)]
        agg_rows = aggregate_rows(ts, configs, what)                   # the bootstrap once, for table and plot
        agg = aggregate_table(ts, agg_rows, what)
        if agg and plot_aggregates(ts, agg_rows, ts_dir / "aggregates.png", what):
            lines += ["", agg]
        att = attention_table(ts_name, configs)
        lines += ["", att, "", attention_layers_table(ts_name, configs)] if att else []
        values = values_table(ts_name, configs)
        lines += ["", values] if values else []
        lines += ["", "Training speed per trial (mean over its logged windows, updates/s): " + "; ".join(
            f"{a} ({q}) {np.mean([np.mean(r['updates_per_s']) for r in groups[(ts_name, q, a)]]):.2f}"
            for q, a in columns) + "."]
        unfinished = sorted(str(d.relative_to(out)) for d in out.glob(f"{ts_name}-*/seed*")
                            if not (d / "summary.json").exists())
        if unfinished:
            lines += ["", "Trials without results: " + ", ".join(
                d + (f" ({(out / d / 'error.txt').read_text().strip()})" if (out / d / "error.txt").exists() else "")
                for d in unfinished)]
        md = "\n".join(lines)
        write_results(ts_dir, md, long_rows, {"task_set": ts_name, "columns": [list(c) for c in columns],
                                                    "unfinished": unfinished})
        plot_curves(configs, ts, refs, ts_dir / "learning_curve.png", what)
        mds.append(md)
    return "\n\n".join(mds)


def column_order(label: str) -> tuple[int, int]:
    """Sort key of a report column: the algorithm's place in algorithms.ALGOS, then its public-code
    option ("stairs" before "stairs+public_a" ... "stairs+public_double_q", in stairs_public.PUBLIC_CODE's order)."""
    algo, _, option = label.partition("+public_")
    return algorithms.ALGOS.index(algo), (list(stairs_public.PUBLIC_CODE).index(option) + 1 if option else 0)


def plot_curves(configs: dict, ts, refs: dict, path: Path, what=learners.WIN_RATE):
    """Source and unseen average win rate (or return: `what`, algorithms.metric) vs update, mean over seeds
    (line) with its 95% t interval (band, evidence.mean_band); the behaviour policy's average of each
    quality as a dashed line."""
    key, label, scale = what
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    unseen = [n for n in ts.eval if n not in ts.train]
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6), sharey=True)
    for (q, algo), runs in configs.items():
        for ax, names in zip(axes, (ts.train, unseen)):
            updates, per = curve(runs, names, key)
            mean, lo, hi = evidence.mean_band(per * scale)                             # per: [seeds, evals]
            ax.plot(updates, mean, "o-", ms=3, label=f"{algo} ({q})")
            ax.fill_between(updates, lo, hi, alpha=0.2)
    for q, ref in refs.items():
        for ax, names in zip(axes, (ts.train, unseen)):
            if ref and all(n in ref for n in names):
                ax.axhline(scale * np.mean([ref[n] for n in names]), ls="--", lw=1, color="gray")
                ax.annotate(f"behaviour ({q})", (0, scale * np.mean([ref[n] for n in names])),
                            xycoords=("axes fraction", "data"), fontsize=7, color="gray", va="bottom")
    axes[0].set(title=f"{ts.name}: source tasks (avg)", xlabel="update", ylabel=label,
                **({"ylim": (-2, 102)} if key == "win_rate" else {}))
    axes[1].set(title=f"{ts.name}: unseen tasks (avg)", xlabel="update")
    axes[1].legend(fontsize=8)
    fig.tight_layout()
    save_figure(fig, path, dpi=110)
    plt.close(fig)
