"""Result tables, learning curves and the generated Markdown of the project: a run's table
(train.py), a sweep's report in the paper's layout (sweep.py --report), and the generated blocks of
README.md, docs/ and the results pages (sweep.py --readme).

    python report.py --report results/cn-sweep        # rebuild one sweep folder's tables and curves
    python report.py --readme README.md docs/*.md     # rebuild the '<!-- report: ... -->' blocks of files
    python report.py --pages                          # rebuild results/README.md and every results/<exp>/README.md

A block `<!-- report: NAME -->` ... `<!-- /report -->` holds what `block` makes of NAME: a sweep
folder's report, `claims:results` (the paper's claims and their verdicts) or `file:PATH` (a
results file verbatim). tests/test_results.py checks that every committed block and page is what
these functions write from results/.
"""
from __future__ import annotations

import argparse
import csv
import json
import re
from pathlib import Path

import numpy as np

import envs
import stairs
import stairs_public
import stairs_td3bc
from checkpoint import RunError, atomic_write, command_line

ROOT = Path(__file__).resolve().parent
PAPER = ROOT / "results" / "paper.json"      # the paper's result tables, transcribed (checked against the .tex)
PAPER_ALGOS = ("stairs", "updet-m", "updet-bc")  # its methods that this project also runs
README_BLOCK = re.compile(r"(<!-- report: (\S+) -->\n)(.*?)(<!-- /report -->)", re.S)   # a block may be empty

WIN_RATE, RETURN = ("win_rate", "win rate %", 100.0), ("return", "return", 1.0)   # (results key, label, display scale)


def task_metric(task: envs.Task) -> tuple[str, str, float]:
    """What evaluation reports for a task set: (key of evaluate's results, label, display scale):
    the win rate in % (StarCraft, CN), the episode return (MaMuJoCo, as the paper's table)."""
    return RETURN if task.continuous else WIN_RATE


# ----------------------------------------------------------------------------------------------
# one run


def plot_learning_curve(history, task_set, path: Path, metrics: Path, what=WIN_RATE):
    """Evaluation (`what` = task_metric) and loss terms over updates."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(10, 3.6))
    upd = [h["update"] for h in history]
    unseen = [n for n in task_set.eval if n not in task_set.train]
    for label, names in (("source avg", task_set.train), ("unseen avg", unseen)):
        if names:
            ax1.plot(upd, [what[2] * np.mean([h["results"][n][what[0]] for n in names]) for h in history], "o-", label=label)
    ax1.set(xlabel="update", ylabel=what[1], title="greedy evaluation", **({"ylim": (-2, 102)} if what[0] == "win_rate" else {}))
    ax1.legend()
    recs = [json.loads(line) for line in open(metrics) if '"loss"' in line]
    ax2.plot([r["update"] for r in recs], [r["td"] for r in recs], label="TD")
    ax2.plot([r["update"] for r in recs], [r["reg"] for r in recs], label="regulariser")
    ax2.set(xlabel="update", title="loss terms", yscale="log")
    ax2.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)



def results_table(per_seed: list[dict], task_set, reference: dict, title: str,
                  what=WIN_RATE) -> tuple[str, list[dict]]:
    """Markdown table in the paper's layout: source tasks, unseen tasks, averages; mean +- std over seeds.
    `what` (task_metric): the win rate in %, or the return of a MaMuJoCo task set."""
    key, label_, scale = what
    rows = []
    def fmt(vals):
        vals = scale * np.asarray(vals)
        return f"{vals.mean():.1f} ± {vals.std():.1f}" if len(vals) > 1 else f"{vals.mean():.1f}"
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
                         f"{key}_std": float(np.std(vals)), "seeds": len(vals), f"behaviour_{key}": ref})
    for label, names in groups + [("Overall", list(task_set.eval))]:
        if names:
            per = [np.mean([r["results"][n][key] for n in names]) for r in per_seed]
            lines.append(f"| *{label} avg* | {fmt(per)} | |")
            rows.append({"task": f"{label.lower()}_avg", "group": "avg", f"{key}_mean": float(np.mean(per)),
                         f"{key}_std": float(np.std(per)), "seeds": len(per), f"behaviour_{key}": None})
    return "\n".join(lines), rows


def write_results(run_dir: Path, md: str, rows: list[dict], extra: dict):
    (run_dir / "results.md").write_text(md + "\n")
    with open(run_dir / "results.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    (run_dir / "results.json").write_text(json.dumps({"rows": rows, **extra}, indent=2))


# ----------------------------------------------------------------------------------------------


def plot_attention(maps: dict[str, tuple[list[np.ndarray], list[str]]], path: Path, n_times: int = 4):
    """Attention maps like the paper's figures: one row per task of `maps` (train.attention_maps:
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
    fig.savefig(path, dpi=120)
    plt.close(fig)


# ----------------------------------------------------------------------------------------------
# a sweep folder


def finished(out: Path) -> dict:
    """{(task set, quality, label): [{seed, steps, summary, evals, updates_per_s}]} of every finished
    trial under out, label being the algorithm or algorithm+public_x (the folder's name after
    `<task set>-<quality>-`): evals are the metrics.jsonl evaluation records, updates_per_s its training-speed
    readings (one per logged window)."""
    groups = {}
    for summary in sorted(out.glob("*/seed*/summary.json")):
        d = summary.parent
        args = json.loads((d / "config.json").read_text())["args"]
        records = [json.loads(line) for line in (d / "metrics.jsonl").read_text().splitlines()]
        label = d.parent.name.removeprefix(f"{args['task_set']}-{args['quality']}-")
        groups.setdefault((args["task_set"], args["quality"], label), []).append(
            {"seed": args["seed"], "steps": args["steps"], "summary": json.loads(summary.read_text()),
             "evals": [r for r in records if "eval" in r],
             "updates_per_s": [r["updates_per_s"] for r in records if "updates_per_s" in r]})
    for runs in groups.values():
        runs.sort(key=lambda r: r["seed"])
    return groups


def metric(ts: envs.TaskSet) -> tuple[str, str, float]:
    """What a task set's tables show (task_metric): win rate % (StarCraft, CN) or return (MaMuJoCo)."""
    return task_metric(envs.get_task(ts.train[0], ts.env))


def cell(row: dict, what=WIN_RATE) -> str:
    key, _, scale = what
    m, s = scale * row[f"{key}_mean"], scale * row[f"{key}_std"]
    return f"{m:.1f} ± {s:.1f}" if row["seeds"] > 1 else f"{m:.1f}"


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
                   what=WIN_RATE) -> str:
    """Table 4's layout for one quality: each configuration's number of seeds and averages; with
    `table4` (the paper's ablation numbers of this task set) those beside."""
    head = ["configuration", "seeds", "source avg", "unseen avg", "overall avg"]
    head += ["paper Table 4: seen", "paper Table 4: unseen"] if table4 is not None else []
    lines = [f"### {title}, average {what[1]} (mean ± std over seeds)", "",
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


def late_table(ts, configs: dict, what=WIN_RATE) -> str:
    """The number of seeds and the source / unseen / overall averages of each configuration over the
    last LATE evaluations (late_average), mean ± std over seeds: a level less sensitive to where a
    noisy curve ends."""
    key, label, _ = what
    groups = {"source avg": list(ts.train), "unseen avg": [n for n in ts.eval if n not in ts.train],
              "overall avg": list(ts.eval)}
    lines = []
    for (q, algo), runs in configs.items():
        cells = []
        for names in groups.values():
            per, updates = late_average(runs, names, key)
            cells.append(cell({f"{key}_mean": per.mean(), f"{key}_std": per.std(), "seeds": len(per)}, what))
        lines.append(f"| {algo} ({q}) | {len(runs)} | {', '.join(map(str, updates))} | " + " | ".join(cells) + " |")
    return "\n".join([f"### {ts.name}: average {label} over the last {LATE} evaluations (mean ± std over seeds)", "",
                      "| configuration | seeds | updates | " + " | ".join(groups) + " |", "|---" * (len(groups) + 3) + "|",
                      *lines])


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
            title = f"{algo} on {ts_name}, {q} data, {'/'.join(map(str, steps))} steps, seeds {[r['seed'] for r in runs]}"
            md, rows = results_table([r["summary"] for r in runs], ts, refs[q], title, what)
            write_results(out / f"{ts_name}-{q}-{algo}", md, rows, {"seeds": [r["seed"] for r in runs]})
            table[(q, algo)] = rows
            long_rows += [{"quality": q, "algo": algo, **row} for row in rows]
        first = table[columns[0]]
        header, cols = [], []                                # cols: one list of cells (aligned with `first`) each
        for q in qualities:
            n_seeds = max(r["seeds"] for a in algos[q] for r in table[(q, a)])
            for algo in algos[q]:
                header.append(f"{q}: {algo}")
                cols.append([cell(r, what) + ("" if r["seeds"] == n_seeds else f" (n={r['seeds']})") for r in table[(q, algo)]])
            header.append(f"{q}: behaviour")
            cols.append(behaviour_column(refs[q], first, what[2]))
            for algo in PAPER_ALGOS:
                per_task = paper["per_task"].get(ts_name, {}).get(q, {}).get(algo)
                if algo in algos[q] and per_task:
                    header.append(f"{q}: {algo} (paper)")
                    cols.append(paper_column(per_task, first))
        lines = [f"### {ts_name}: {what[1]}, mean ± std over seeds", "",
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
    """Sort key of a report column: the algorithm's place in stairs_td3bc.ALL_ALGOS, then its public-code
    option ("stairs" before "stairs+public_a" ... "stairs+public_double_q", in stairs_public.PUBLIC_CODE's order)."""
    algo, _, option = label.partition("+public_")
    return stairs_td3bc.ALL_ALGOS.index(algo), (list(stairs_public.PUBLIC_CODE).index(option) + 1 if option else 0)


def plot_curves(configs: dict, ts, refs: dict, path: Path, what=WIN_RATE):
    """Source and unseen average win rate (or return: `what`, task_metric) vs update, mean (line) and
    std (band) over seeds; the behaviour policy's average of each quality as a dashed line."""
    key, label, scale = what
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    unseen = [n for n in ts.eval if n not in ts.train]
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6), sharey=True)
    for (q, algo), runs in configs.items():
        for ax, names in zip(axes, (ts.train, unseen)):
            updates, per = curve(runs, names, key)
            per = per * scale                                                          # [seeds, evals]
            ax.plot(updates, per.mean(0), "o-", ms=3, label=f"{algo} ({q})")
            ax.fill_between(updates, per.mean(0) - per.std(0), per.mean(0) + per.std(0), alpha=0.2)
    for q, ref in refs.items():
        for ax, names in zip(axes, (ts.train, unseen)):
            if ref and all(n in ref for n in names):
                ax.axhline(scale * np.mean([ref[n] for n in names]), ls="--", lw=1, color="gray")
                ax.annotate(f"behaviour ({q})", (0, scale * np.mean([ref[n] for n in names])), xycoords=("axes fraction", "data"),
                            fontsize=7, color="gray", va="bottom")
    axes[0].set(title=f"{ts.name}: source tasks (avg)", xlabel="update", ylabel=label,
                **({"ylim": (-2, 102)} if key == "win_rate" else {}))
    axes[1].set(title=f"{ts.name}: unseen tasks (avg)", xlabel="update")
    axes[1].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def cached_report(out: Path, reports: dict) -> str:
    """report(out), once per folder: `reports` maps resolved folders to their Markdown."""
    key = out.resolve()
    if key not in reports:
        reports[key] = report(out)
    return reports[key]


def block(base: Path, name: str, reports: dict) -> str:
    """The text of a `<!-- report: NAME -->` block of a file in `base`: `claims:DIR` the claims table
    of DIR (results/), `file:PATH` a results file verbatim (a code block), otherwise NAME is a sweep
    folder and the block its report (cached_report)."""
    kind, _, arg = name.partition(":")
    if kind == "claims" and arg:
        return claims_table(base / arg, link=arg.rstrip("/") + "/")
    if kind == "datasets" and arg:
        return datasets_table(base / arg, link=arg.rstrip("/") + "/")
    if kind == "status" and arg:
        return status_line(base / arg)
    if kind == "commands" and arg:
        return commands_table(base / arg, link=arg.rstrip("/") + "/")
    if kind == "paper-budget" and arg:
        return paper_budget(base / arg, link=arg.rstrip("/") + "/")
    if kind == "bench" and arg:                                # bench.py's own table of its saved rows
        import contextlib
        import io
        import bench
        buf = io.StringIO()
        with contextlib.redirect_stdout(buf):
            bench.markdown([str(f) for f in sorted((base / arg).glob("*.json"))])
        return buf.getvalue().rstrip("\n")
    if kind == "file" and arg:
        return "```\n" + (base / arg).read_text().rstrip("\n") + "\n```"
    return cached_report(base / name, reports)


def readme(path: Path, reports: dict | None = None) -> int:
    """Rebuild every `<!-- report: NAME -->` ... `<!-- /report -->` block of `path` (block; paths
    relative to the file); returns the number of blocks. `reports`: cached_report's cache."""
    text = path.read_text()
    blocks = README_BLOCK.findall(text)
    if not blocks:
        raise RunError(f"{path}: no '<!-- report: NAME -->' ... '<!-- /report -->' blocks in it")
    reports = {} if reports is None else reports
    new = README_BLOCK.sub(lambda m: m[1] + block(path.parent, m[2], reports) + "\n" + m[4], text)
    atomic_write(path, new)
    return len(blocks)


# ----------------------------------------------------------------------------------------------
# the paper's claims, the results pages


# One line per experiment folder under results/: what it is (a sweep folder's tables come from report()).
EXPERIMENTS = {
    "marine-easy-medium-curves": "STAIRS, UPDeT-m and the ablation-table variants on marine_easy, medium data",
    "medium-comparisons": "STAIRS and UPDeT-m on marine_hard, medium data",
    "stalker-zealot-medium": "STAIRS and UPDeT-m on stalker_zealot, medium data",
    "smacv2-medium": "STAIRS and UPDeT-m on the SMAC-v2 races (terran, protoss, zerg) on SMAX, medium data",
    "cn-sweep": "STAIRS and UPDeT-m on cooperative navigation (grid world), expert and medium data",
    "public-options": "the public code's options (a)-(f) and double Q, one at a time, beside STAIRS on marine_easy",
    "hc-comparisons": "STAIRS (TD3+BC) and UPDeT-BC on MaMuJoCo HalfCheetah, medium data",
    "hc-obs-norm": "the HalfCheetah comparison with TD3+BC's state normalisation (--obs-norm)",
    "option-d-before-fix": ("option (d) trained by code whose fused attention computed wrong gradients on fully "
                            "masked query rows (large `grad_norm` in its metrics.jsonl, a high `dormant_ratio`); "
                            "the option's trials in public-options use the corrected layer, which "
                            "tests/test_stairs.py checks against an explicit masked_fill layer"),
    "hc-behaviour": "the HalfCheetah behaviour policy (TD3) and its medium datasets (hc_behaviour.py)",
    "bench": "training-speed and parameter-count measurements (bench.py) and the side-by-side driver",
    "quick-run": "the README's quick run, from a fresh clone",
}
RULE = ("Rule: per seed, the average over its last {late} evaluations of the tasks named (win rate %; "
        "HalfCheetah: return), or the dormant-neuron ratio (%) of its final network; a claim "
        "\"A beats B\" is **held** when A's seeds are above B's by a Welch t-test at p < {p} (a one-sample "
        "t-test where B is one number, the behaviour policy), **reversed** when below at p < {p}, "
        "**level** otherwise, and **not shown** where no result file holds the comparison.")
P_LEVEL = 0.05
# (claim, experiment folder, task set, quality, A, B, tasks: "source" | "unseen" | "all" | "dormant")
CLAIMS = [
    *[("STAIRS beats UPDeT-m on unseen tasks", exp, ts, "medium", "stairs", "updet-m", "unseen")
      for exp, ts in [("marine-easy-medium-curves", "marine_easy"), ("medium-comparisons", "marine_hard"),
                      ("stalker-zealot-medium", "stalker_zealot"), ("smacv2-medium", "terran"),
                      ("smacv2-medium", "protoss"), ("smacv2-medium", "zerg")]],
    ("STAIRS beats UPDeT-m on unseen tasks", "cn-sweep", "cn", "expert", "stairs", "updet-m", "unseen"),
    ("STAIRS beats UPDeT-m on unseen tasks", "cn-sweep", "cn", "medium", "stairs", "updet-m", "unseen"),
    ("STAIRS beats UPDeT-m on unseen tasks", "", "marine_hard", "expert", "stairs", "updet-m", "unseen"),
    ("STAIRS beats UPDeT-BC on all partitions", "hc-comparisons", "halfcheetah", "medium", "stairs", "updet-bc", "all"),
    *[("STAIRS beats the behaviour policy of its data on source tasks", exp, ts, "medium", "stairs", "behaviour", "source")
      for exp, ts in [("marine-easy-medium-curves", "marine_easy"), ("medium-comparisons", "marine_hard"),
                      ("stalker-zealot-medium", "stalker_zealot")]],
    *[("each component matters: STAIRS beats it without", "marine-easy-medium-curves", "marine_easy", "medium",
       "stairs", a, "unseen") for a in ("wo_temporal", "wo_spatial", "wo_dropout", "wo_st", "wo_std")],
    ("the temporal module lowers the dormant-neuron ratio (the ratio without it is above)", "marine-easy-medium-curves", "marine_easy", "medium",
     "wo_temporal", "stairs", "dormant"),
    ("the spatial module lowers the dormant-neuron ratio (the ratio without it is above)", "marine-easy-medium-curves", "marine_easy", "medium",
     "wo_spatial", "stairs", "dormant"),
    ("the temporal module lowers it more than the spatial one (w/o temporal above w/o spatial)", "marine-easy-medium-curves", "marine_easy", "medium",
     "wo_temporal", "wo_spatial", "dormant"),
]
PAPER_TASK_SETS = {"marine_easy": "Marine-Easy", "marine_hard": "Marine-Hard", "stalker_zealot": "Stalker-Zealot",
                   "terran": "SMAC-v2 Terran", "protoss": "SMAC-v2 Protoss", "zerg": "SMAC-v2 Zerg",
                   "cn": "Cooperative navigation", "halfcheetah": "HalfCheetah"}


def task_names(ts: envs.TaskSet, which: str) -> list[str]:
    return {"source": list(ts.train), "unseen": [n for n in ts.eval if n not in ts.train], "all": list(ts.eval)}[which]


def seed_values(runs: list[dict], ts: envs.TaskSet, which: str) -> np.ndarray:
    """Per seed: the dormant-neuron ratio of its final network (%), or its late_average over the tasks
    `which` names, in the task set's display unit."""
    if which == "dormant":
        return 100.0 * np.array([r["summary"]["dormant_ratio"] for r in runs])
    key, _, scale = metric(ts)
    return scale * late_average(runs, task_names(ts, which), key)[0]


def verdict(a: np.ndarray, b: np.ndarray) -> tuple[str, float]:
    """RULE's verdict on "a beats b" and its p-value (two-sided); `b` of one value is a fixed level."""
    from scipy import stats
    t, p = stats.ttest_1samp(a, b[0]) if len(b) == 1 else stats.ttest_ind(a, b, equal_var=False)
    if not np.isfinite(p):                                    # constant seeds: the sign of the gap decides
        p, t = (0.0, np.sign(a.mean() - b.mean())) if a.mean() != b.mean() else (1.0, 0.0)
    return ("held" if t > 0 else "reversed") if p < P_LEVEL else "level", float(p)


def paper_figure(claim: tuple, paper: dict) -> str:
    """The paper's numbers for a claim row (results/paper.json), or where the paper shows it."""
    _, _, ts, q, a, b, which = claim
    name = PAPER_TASK_SETS[ts]
    if which == "dormant":
        return "Marine-Hard, all 12 tasks (figure \"Average dormant neuron ratios of STAIRS vs. ablations\", no numbers)"
    if ts == "cn":
        return f"{name} table (not transcribed)"
    if b.startswith("wo_"):
        abl = paper["ablation"][ts]
        return f"{a} {abl[a]['unseen_avg']:.1f} vs {b} {abl[b]['unseen_avg']:.1f} ({name}, mean of four qualities)"
    per = paper["per_task"][ts][q]
    names = task_names(envs.TASK_SETS[ts], which)
    if b == "behaviour":
        return f"{a} {np.mean([per[a][n][0] for n in names]):.1f} ({name}; its datasets' win rates: appendix)"
    avg = lambda m: per[m]["avg"][0] if which == "all" else np.mean([per[m][n][0] for n in names])
    return f"{a} {avg(a):.1f} vs {b} {avg(b):.1f} ({name})"


def claim_rows(results: Path, claims=CLAIMS) -> list[dict]:
    """One row per claim: its measured figures (mean ± std over seeds, as RULE averages them), the
    seeds, p and the verdict, all from the result files under `results`."""
    paper, groups, rows = json.loads(PAPER.read_text()), {}, []
    for claim in claims:
        text, exp, ts_name, q, a, b, which = claim
        ts = envs.TASK_SETS[ts_name]
        if exp and exp not in groups:
            groups[exp] = finished(results / exp)
        runs = {k: groups[exp].get((ts_name, q, k)) for k in (a, b)} if exp else {}
        row = {"claim": text, "experiment": exp, "task_set": ts_name, "quality": q, "a": a, "b": b, "tasks": which,
               "paper": paper_figure(claim, paper)}
        if b == "behaviour" and runs.get(a):
            ref = json.loads((results / exp / ts_name / f"behaviour-{q}.json").read_text())["reference"]
            runs[b] = [] if any(n not in ref for n in task_names(ts, which)) else None
            level = np.array([metric(ts)[2] * np.mean([ref[n] for n in task_names(ts, which)])])
        if not exp or not runs.get(a) or (b != "behaviour" and not runs.get(b)):
            rows.append({**row, "measured": "", "verdict": "not shown"})
            continue
        va = seed_values(runs[a], ts, which)
        vb = level if b == "behaviour" else seed_values(runs[b], ts, which)
        word, p = verdict(va, vb)
        fmt = lambda v: f"{v.mean():.1f} ± {v.std():.1f}" if len(v) > 1 else f"{v[0]:.1f}"
        rows.append({**row, "measured": f"{fmt(va)} vs {fmt(vb)}", "seeds": f"{len(va)}"
                     + ("" if len(vb) == 1 else f" + {len(vb)}"), "p": p, "verdict": word})
    return rows


def status_line(results: Path) -> str:
    """One sentence: how many of CLAIMS each verdict got, and the largest share of the paper's
    budget that a StarCraft trial behind them used."""
    rows = claim_rows(results)
    counts = {w: sum(r["verdict"] == w for r in rows) for w in ("held", "level", "reversed", "not shown")}
    share = max(r["steps"] for exp in dict.fromkeys(r["experiment"] for r in rows if r["experiment"])
                for k, runs in finished(results / exp).items() if k[0] != "halfcheetah" for r in runs) / PAPER_STEPS
    return (f"Of the paper's {len(rows)} claims checked here, on this CPU at up to {100 * share:.1f}% of its "
            f"training budget: " + ", ".join(f"{n} {w}" for w, n in counts.items()) + ".")


def claims_table(results: Path, claims=CLAIMS, link: str = "results/") -> str:
    """The claims at a glance: RULE, then one row per claim (claim_rows)."""
    lines = [RULE.format(late=LATE, p=P_LEVEL), "",
             "| claim | ours: task set, data | paper | measured here | seeds | p | verdict |", "|---" * 7 + "|"]
    for r in claim_rows(results, claims):
        va, _, vb = r["measured"].partition(" vs ")
        measured = f"{r['a']} {va} vs {r['b']} {vb}" if r["measured"] else ""
        where = f"[{r['task_set']}, {r['quality']}]({link}{r['experiment']}/README.md)" if r["experiment"] \
            else f"{r['task_set']}, {r['quality']}"
        p = "" if "p" not in r else "< 0.001" if r["p"] < 0.001 else f"{r['p']:.3f}"
        lines.append(f"| {r['claim']} | {where} | {r['paper']} | {measured} | "
                     f"{r.get('seeds', '')} | {p} | {r['verdict']} |")
    return "\n".join(lines)


def datasets_table(results: Path, link: str = "results/") -> str:
    """The source datasets of every committed sweep (its behaviour-<quality>.json, written by the
    sweep's driver from the dataset files): trajectories, mean return, win rate and length."""
    lines = ["| task set | quality | task | trajectories | return | win rate | length | file |", "|---" * 8 + "|"]
    seen = set()
    for f in sorted(results.glob("*/*/behaviour-*.json")):
        ts, q = f.parent.name, f.stem.removeprefix("behaviour-")
        if (ts, q) in seen:                                  # the same data trained more than one sweep
            continue
        seen.add((ts, q))
        rel = f.relative_to(results).as_posix()
        for task, d in json.loads(f.read_text())["datasets"].items():
            win = "n/a" if envs.get_task(task, envs.TASK_SETS[ts].env).continuous else f"{d['win_rate']:.3f}"
            lines.append(f"| {ts} | {q} | {task} | {d['trajectories']} | {d['return']:.2f} | {win} | "
                         f"{d['length']:.1f} | [{f.parent.parent.name}]({link}{rel}) |")
    return "\n".join(lines)


def sweep_files(out: Path) -> dict:
    """The sweep's own records of a folder: trials, ran, skipped, resumed and wall_s summed over its
    sweep*.json files (one per invocation that is kept)."""
    recs = [json.loads(f.read_text()) for f in sorted(out.glob("sweep*.json"))]
    return {"files": [f.name for f in sorted(out.glob("sweep*.json"))],
            "wall_s": sum(r["wall_s"] for r in recs), "ran": sum(len(r["ran"]) for r in recs),
            "skipped": sum(len(r["skipped"]) for r in recs),
            "resumed": {k: v for r in recs for k, v in r["resumed"].items()}}


def command(groups: dict) -> str:
    """The sweep command that makes these trials, read from their config.json: the grid's axes and
    every other flag whose value is not train.Args's default."""
    import train
    defaults = {f: v for f, v in train.field_defaults(train.Args).items()}
    args = [json.loads((Path(d) / "config.json").read_text())["args"] for d in groups["_dirs"]]
    axis = lambda k: list(dict.fromkeys(str(a[k]) for a in args))
    labels = sorted(dict.fromkeys(k[2] for k in groups if k != "_dirs"), key=column_order)
    algos = list(dict.fromkeys(label.partition("+public_")[0] for label in labels))
    options = [label.partition("+public_")[2] or "none" for label in labels]
    public_cfg = {f"{k}={v}" for o in stairs_public.PUBLIC_CODE.values() for k, v in o.items()}
    words = ["python sweep.py", "--task-set", *axis("task_set"), "--quality", *axis("quality"), "--algo", *algos]
    if any(o != "none" for o in options):
        words += ["--public-option", *dict.fromkeys(options)]
    words += ["--seed", *sorted(set(axis("seed")), key=int), "--steps", *axis("steps")]
    for k, v in args[0].items():
        if k in ("task_set", "quality", "algo", "seed", "steps", "data_dir", "out", "device", "threads", "resume",
                 "eval_only"):
            continue
        if k == "cfg":
            v = [c for c in v if c not in public_cfg]
        if v != defaults.get(k) and v not in ([], "", False):
            flag = "--" + k.replace("_", "-")
            words += [flag] if v is True else [flag, *map(str, v)] if isinstance(v, list) else [flag, str(v)]
    return " ".join(words)


def commands_table(results: Path, link: str = "results/") -> str:
    """Every sweep folder's command (read from its trials) and what its sweep records say it cost."""
    lines = ["| experiment | command | cost here |", "|---|---|---|"]
    for name in EXPERIMENTS:
        out = results / name
        if not out.is_dir() or not is_sweep(out):
            continue
        groups, sw = experiment(out), sweep_files(out)
        cost = (f"{sw['wall_s'] / 3600:.1f} h wall for {sw['ran']} trials ({', '.join(sw['files'])})" if sw["files"]
                else f"{len(groups['_dirs'])} trials; no sweep record kept")
        lines.append(f"| [{name}]({link}{name}/README.md) | `{command(groups)}` | {cost} |")
    return "\n".join(lines)


# (task set, experiment folder whose STAIRS trials give the speed): the paper's budget is 30,000 steps
PAPER_STEPS = 30_000
BUDGET_FROM = [("marine_easy", "marine-easy-medium-curves"), ("marine_hard", "medium-comparisons"),
               ("stalker_zealot", "stalker-zealot-medium"), ("cn", "cn-sweep")]


def paper_budget(results: Path, link: str = "results/") -> str:
    """The paper's 30,000 steps (one update per training task each) per STAIRS trial, at the
    training speed the committed STAIRS trials logged (updates/s, range over trials)."""
    lines = ["| task set | updates per trial | STAIRS updates/s here (committed trials) | hours of training per trial |",
             "|---|---|---|---|"]
    for ts, exp in BUDGET_FROM:
        groups = finished(results / exp)
        runs = [r for k, v in groups.items() if k[0] == ts and k[2] == "stairs" for r in v]
        ups = [np.mean(r["updates_per_s"]) for r in runs]
        n = PAPER_STEPS * len(envs.TASK_SETS[ts].train)
        lines.append(f"| {ts} | {n:,} | {min(ups):.2f}-{max(ups):.2f} ([{exp}]({link}{exp}/README.md)) | "
                     f"{n / max(ups) / 3600:.0f}-{n / min(ups) / 3600:.0f} |")
    return "\n".join(lines)


def provenance(out: Path, groups: dict) -> list[str]:
    """A page's provenance lines, every figure read from the folder's files."""
    lines = ["| | |", "|---|---|"]
    sw = sweep_files(out)
    if sw["files"]:
        resumed = ", ".join(f"{k} (from update {v})" for k, v in sw["resumed"].items()) or "none"
        lines += [f"| sweep records | {', '.join(sw['files'])} |",
                  f"| wall time | {sw['wall_s']:.0f} s ({sw['wall_s'] / 3600:.2f} h) over {sw['ran']} trials run"
                  f" ({sw['skipped']} skipped as already finished) |",
                  f"| resumed trials | {resumed} |"]
    for f in sorted(out.glob("*.csv")):
        lines.append(f"| per-trial wall times | [{f.name}]({f.name}) |")
    for key in (k for k in groups if k != "_dirs"):
        runs = groups[key]
        ups = [np.mean(r["updates_per_s"]) for r in runs]
        rss = [r["summary"]["peak_rss_mb"] / 1024 for r in runs if "peak_rss_mb" in r["summary"]]
        lines.append(f"| {key[2]} ({key[0]}, {key[1]}) | {len(runs)} seeds; {min(ups):.2f}-{max(ups):.2f} updates/s "
                     f"per trial" + (f"; peak RSS {min(rss):.2f}-{max(rss):.2f} GiB" if rss else "") + " |")
    lines.append("| code commit | not recorded in the result files |")
    return lines


def experiment(out: Path) -> dict:
    """A sweep folder's finished trials with their directories (under "_dirs")."""
    groups = finished(out)
    groups["_dirs"] = sorted(str(s.parent) for s in out.glob("*/seed*/summary.json"))
    return groups


def page(out: Path, md: str, results: Path) -> str:
    """results/<experiment>/README.md of a sweep folder: what it is, its command, provenance, the
    report's tables and curves, and the claims it tests."""
    groups = experiment(out)
    sets = list(dict.fromkeys(k[0] for k in groups if k != "_dirs"))
    mine = [c for c in CLAIMS if c[1] == out.name]
    lines = [f"# {out.name}", "", EXPERIMENTS[out.name] + ".", "", "Generated by `python report.py --pages` from the "
             "files of this folder; do not edit.", "", "## Command", "", "    " + command(groups), "",
             "## Provenance", "", *provenance(out, groups), "", "## Tables", "", md, ""]
    lines += [f"![{ts} learning curves]({ts}/learning_curve.png)" for ts in sets]
    if mine:
        lines += ["", "## Claims tested here", "", claims_table(results, mine, link="../")]
    return "\n".join(lines) + "\n"


def folder_page(out: Path) -> str:
    """results/<folder>/README.md of a folder that is not a sweep report: what it is and its files."""
    files = sorted(p.relative_to(out).as_posix() for p in out.rglob("*") if p.is_file() and p.name != "README.md")
    return "\n".join([f"# {out.name}", "", EXPERIMENTS[out.name] + ".", "", "Generated by `python report.py --pages`; "
                      "do not edit.", "", "## Files", "", *[f"- [{f}]({f})" for f in files]]) + "\n"


def is_sweep(out: Path) -> bool:
    """Whether `out` is a sweep folder with a report (finished trials and a task set's folder)."""
    return any(out.glob("*/seed*/summary.json")) and any((out / k).is_dir() for k in envs.TASK_SETS)


def index(results: Path) -> str:
    """results/README.md: one row per experiment folder (task set, data, budget, seeds, headline, link)."""
    lines = ["# Results", "", "Every experiment folder of this directory, generated by `python report.py --pages` "
             "from its files (do not edit). Headline: the overall average of each configuration at its last "
             "evaluation, mean ± std over seeds; the claims these results test are in the "
             "[README](../README.md#results-at-a-glance).", "",
             "| experiment | task set | data | budget | seeds | headline | page |", "|---|---|---|---|---|---|---|"]
    for name in EXPERIMENTS:
        out = results / name
        if not out.is_dir():
            continue
        if not is_sweep(out):
            lines.append(f"| {EXPERIMENTS[name]} | | | | | | [{name}]({name}/README.md) |")
            continue
        groups = experiment(out)
        keys = [k for k in groups if k != "_dirs"]
        sets = list(dict.fromkeys(k[0] for k in keys))
        budget = "; ".join(dict.fromkeys(f"{r['steps'] * len(envs.TASK_SETS[k[0]].train)} updates"
                                         for k in keys for r in groups[k]))
        seeds = "; ".join(dict.fromkeys(str(len(groups[k])) for k in keys))
        head = []
        for ts in sets:
            rows = json.loads((out / ts / "results.json").read_text())["rows"]
            what = metric(envs.TASK_SETS[ts])
            head += [(f"{ts}: " if len(sets) > 1 else "") + f"{r['algo']} ({r['quality']}) {cell(r, what)}"
                     for r in rows if r["task"] == "overall_avg"]
        lines.append(f"| {EXPERIMENTS[name]} | {', '.join(sets)} | {', '.join(dict.fromkeys(k[1] for k in keys))} | "
                     f"{budget} | {seeds} | {'; '.join(head)} | [{name}]({name}/README.md) |")
    return "\n".join(lines) + "\n"


def pages(results: Path, reports: dict | None = None) -> dict[Path, str]:
    """Every results page's path and text: results/README.md and one README.md per folder of
    EXPERIMENTS, the sweep folders' reports through cached_report's cache `reports`."""
    reports = {} if reports is None else reports
    out = {}
    for name in EXPERIMENTS:
        d = results / name
        if not d.is_dir():
            continue
        if is_sweep(d):
            out[d / "README.md"] = page(d, cached_report(d, reports), results)
        else:
            out[d / "README.md"] = folder_page(d)
    out[results / "README.md"] = index(results)
    return out


def write_pages(results: Path) -> int:
    """Write every results page (pages); returns their number."""
    texts = pages(results)
    for path, text in texts.items():
        atomic_write(path, text)
    return len(texts)


# ----------------------------------------------------------------------------------------------


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    what = p.add_mutually_exclusive_group(required=True)
    what.add_argument("--report", metavar="DIR", help="rebuild DIR's tables and curves from its finished trials")
    what.add_argument("--readme", metavar="FILE", nargs="+", help="rebuild the '<!-- report: ... -->' blocks of each FILE")
    what.add_argument("--pages", metavar="RESULTS", nargs="?", const=str(ROOT / "results"),
                      help="rebuild RESULTS/README.md and the page of every experiment folder (default results/)")
    ns = p.parse_args(argv)
    with command_line():
        if ns.report:
            print(report(Path(ns.report)))
        elif ns.pages:
            print(f"{ns.pages}: {write_pages(Path(ns.pages))} pages rebuilt")
        else:
            for f in ns.readme:
                print(f"{f}: {readme(Path(f))} result blocks rebuilt")


if __name__ == "__main__":
    main()
