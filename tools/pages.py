"""The generated Markdown of the project, built from the files under results/: the generated
blocks of README.md and docs/, the paper's claims with their verdicts, and the results pages
(results/README.md and one page per experiment folder). A sweep folder's own tables and curves are
training/report.py's.

    python -m tools.pages      # rebuild every results page and the '<!-- report: ... -->' blocks of README.md and docs/

A block `<!-- report: NAME -->` ... `<!-- /report -->` holds what `block` makes of NAME: a sweep
folder's report, `claims:results` (the paper's claims and their verdicts, in brief; the full table is
in results/README.md) or `file:PATH` (a
results file verbatim). tests/test_results.py checks that every committed block and page is what
these functions write from results/.
"""
from __future__ import annotations

import argparse
import json
import re
from pathlib import Path

import numpy as np

import envs
from models import stairs_public
from training import evidence, report
from training.checkpoint import short_commit
from worlds.files import RunError, atomic_write, command_line

README_BLOCK = re.compile(r"(<!-- report: (\S+) -->\n)(.*?)(<!-- /report -->)", re.S)   # a block may be empty


# ----------------------------------------------------------------------------------------------
# the generated blocks of README.md and docs/


def cached_report(out: Path, reports: dict) -> str:
    """report.report(out), once per folder: `reports` maps resolved folders to their Markdown."""
    key = out.resolve()
    if key not in reports:
        reports[key] = report.report(out)
    return reports[key]


def block(base: Path, name: str, reports: dict) -> str:
    """The text of a `<!-- report: NAME -->` block of a file in `base`: `claims:DIR` the claims table
    of DIR (results/), `file:PATH` a results file verbatim (a code block), otherwise NAME is a sweep
    folder and the block its report (cached_report)."""
    kind, _, arg = name.partition(":")
    if kind == "claims" and arg:
        return claims_brief(base / arg, link=arg.rstrip("/") + "/")
    if kind == "aggregates" and arg:
        return aggregates_brief(base / arg, link=arg.rstrip("/") + "/")
    if kind == "datasets" and arg:
        return datasets_table(base / arg, link=arg.rstrip("/") + "/")
    if kind == "status" and arg:
        return status_line(base / arg)
    if kind == "commands" and arg:
        return commands_table(base / arg, link=arg.rstrip("/") + "/")
    if kind == "paper-budget" and arg:
        return paper_budget(base / arg, link=arg.rstrip("/") + "/")
    if kind == "bench" and arg:                                # tools/bench.py's own table of its saved rows
        import contextlib
        import io

        from tools import bench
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


# One line per experiment folder under results/: what it is (a sweep folder's tables come from report.report).
EXPERIMENTS = {
    "marine-easy-medium-curves": ("STAIRS, UPDeT-m, ODIS, HiSSD and the ablation-table variants on marine_easy, medium "
                                  "data (the ablations ran on an earlier commit, not recorded; STAIRS seed 4 ran as a "
                                  "train.py run with the sweep command's flags at commit d097a49, and train.py alone "
                                  "writes no attempts.jsonl; the other trials' commits are in their attempts.jsonl)"),
    "marine-easy-6000": "STAIRS and UPDeT-m on marine_easy, medium data, at five times the budget of the other "
                        "marine_easy trials (2,000 steps = 6,000 updates, an evaluation every 600)",
    "medium-comparisons": ("STAIRS, UPDeT-m, ODIS and HiSSD on marine_hard, medium data (each trial's commits are in "
                           "its attempts.jsonl). Seeds 3 and 4 trained on the datasets another CPU kind generates: "
                           "its 9m_vs_10m file differs slightly from the one seeds 0-2 trained on (each trial's "
                           "config.json has the properties of its datasets); the other two maps' files are the same. "
                           "STAIRS seeds 3 and 4 record commit dacd39f with uncommitted changes: their sweep shipped "
                           "dacd39f's files to its workers when it started, and recorded the commit minutes later, "
                           "while the results pages' code of the checkout was being edited"),
    "stalker-zealot-comparisons": ("STAIRS, UPDeT-m, ODIS and HiSSD on stalker_zealot, medium data. The STAIRS and "
                                   "UPDeT-m trials ran on an earlier commit, not recorded; on a CPU kind whose "
                                   "generator writes their datasets again, tools/verify.py replays their first records "
                                   "to the last digits, not bit for bit (results/verify/verify-stalker-zealot.txt). "
                                   "ODIS seed 0 trained on the slightly different datasets another CPU kind generates "
                                   "(its config.json); the other trials' commits are in their attempts.jsonl. ODIS "
                                   "seed 1 and HiSSD seed 2 ran their last attempt (Provenance) with 2 torch threads, "
                                   "their earlier ones with 1 (a config.json records its last attempt's threads)"),
    "smacv2-medium": "STAIRS and UPDeT-m on the SMAC-v2 races (terran, protoss, zerg) on SMAX, medium data",
    "cn-sweep": "STAIRS and UPDeT-m on cooperative navigation (grid world), expert and medium data",
    "public-options": "the public code's options (a)-(f) and double Q, one at a time, beside STAIRS on marine_easy",
    "hc-comparisons": "STAIRS (TD3+BC) and UPDeT-BC on MaMuJoCo HalfCheetah, medium data",
    "hc-obs-norm": "the HalfCheetah comparison with TD3+BC's state normalisation (--obs-norm)",
    "option-d-before-fix": ("option (d) trained by code whose fused attention computed wrong gradients on fully "
                            "masked query rows (large `grad_norm` in its metrics.jsonl, a high `dormant_ratio`); "
                            "the option's trials in public-options use the corrected layer, which "
                            "tests/test_stairs.py checks against an explicit masked_fill layer"),
    "hc-behaviour": "the HalfCheetah behaviour policy (TD3) and its medium datasets (tools/hc_behaviour.py)",
    "odis-diagnosis": ("why ODIS's coordination policy barely acts: its skill labels and its decoder's use of the "
                       "skill after the trials' pre-training and after more, in models/odis.py and in the authors' "
                       "code on the real 3m file (diagnosis.md; the runs in the JSON files, their commands in "
                       "diagnosis.md)"),
    "bench": "training-speed and parameter-count measurements (tools/bench.py) and the side-by-side driver",
    "attention": "attention figures and an episode replay of the shipped marine_easy weights (results/weights; "
                 "tools/figures.py, tools/replay.py; the commands that regenerate them in commands.md)",
    "weights": ("final acting weights of committed trials as safetensors (checkpoint.export_weights: the network, "
                "its mixer, the run's arguments and configuration; no optimiser, no pickle), named "
                "<algo>-<task set>-<quality>-seed<k> after the trial of the folder they come from; "
                "`python train.py --eval-only results/weights/FILE` evaluates one, and `python -m tools.figures` "
                "and `python -m tools.replay` take one as --ckpt"),
    "quick-run": "the README's quick run, from a fresh clone",
    "install": "an install of one of pyproject.toml's extras into a fresh virtual environment: its time, its size, "
               "and the README's quick run in it",
    "faults": ("bad input and damaged files fed to train.py and envs.py in fresh processes (probe.py, its output "
               "probes.txt): the exit status and last line of each; none may end in a traceback"),
    "test-times": "the spec tests' and the full suite's times on a fresh clone",
    "verify": ("tools/verify.py on seed 0 of the comparisons' trials: which committed trials today's code and "
               "datasets reproduce bit for bit (and so compare like for like with new trials)"),
}
RULE = ("Rule: per seed, the average over its last {late} evaluations of the tasks named (win rate %; "
        "HalfCheetah: return), or the dormant-neuron ratio (%) of its final network; figures are mean ± sample "
        "std (ddof = 1) over seeds. For a claim \"A beats B\": the difference of means with its Welch 95% interval "
        "(a one-sample t interval where B is one number, the behaviour policy) and Welch's two-sided p; "
        "**held** / **reversed** where that p, Holm-corrected over the {m} rows of this table that have a test "
        "(family-wise error rate {alpha}), is below {alpha}, A above / below; **equivalent** otherwise where the "
        "90% Welch interval lies inside ±δ (two one-sided tests at 5%; δ = {points:g} points of a % scale, "
        "{ret:g}% of the behaviour policy's return for a return); **inconclusive** otherwise, with the seeds a side "
        "at which the observed difference and spreads would give the test 80% power at the Bonferroni level "
        "{alpha} / {m} (or, inside ±δ, the two one-sided tests 80% power); **not shown** where no result "
        "files hold the comparison with at least two seeds a side. training/evidence.py implements the rule.")
ATTENTION_CLAIM = ("STAIRS's attention is sharper than UPDeT-m's (UPDeT-m's own-token query entropy, % of uniform, "
                   "is above)")
MIN_ATTENTION_SEEDS = 2    # an attention claim is a row only where both sides have attention.json for this many seeds
# (claim, experiment folder, task set, quality, A, B, tasks: "source" | "unseen" | "all" | "dormant" | "attention")
CLAIMS = [
    *[("STAIRS beats UPDeT-m on unseen tasks", exp, ts, "medium", "stairs", "updet-m", "unseen")
      for exp, ts in [("marine-easy-medium-curves", "marine_easy"), ("marine-easy-6000", "marine_easy"),
                      ("medium-comparisons", "marine_hard"), ("stalker-zealot-comparisons", "stalker_zealot"),
                      ("smacv2-medium", "terran"), ("smacv2-medium", "protoss"), ("smacv2-medium", "zerg")]],
    ("STAIRS beats UPDeT-m on unseen tasks", "cn-sweep", "cn", "expert", "stairs", "updet-m", "unseen"),
    ("STAIRS beats UPDeT-m on unseen tasks", "cn-sweep", "cn", "medium", "stairs", "updet-m", "unseen"),
    ("STAIRS beats UPDeT-m on unseen tasks", "", "marine_hard", "expert", "stairs", "updet-m", "unseen"),
    ("STAIRS beats UPDeT-BC on all partitions", "hc-comparisons", "halfcheetah", "medium", "stairs", "updet-bc", "all"),
    *[(f"STAIRS beats {name} on {which} tasks", exp, ts, "medium", "stairs", algo, which)
      for algo, name in (("odis", "ODIS"), ("hissd", "HiSSD")) for which in ("source", "unseen", "all")
      for exp, ts in [("marine-easy-medium-curves", "marine_easy"), ("medium-comparisons", "marine_hard"),
                      ("stalker-zealot-comparisons", "stalker_zealot")]],
    *[("STAIRS beats the behaviour policy of its data on source tasks", exp, ts, "medium",
       "stairs", "behaviour", "source")
      for exp, ts in [("marine-easy-medium-curves", "marine_easy"), ("marine-easy-6000", "marine_easy"),
                      ("medium-comparisons", "marine_hard"), ("stalker-zealot-comparisons", "stalker_zealot")]],
    *[(f"each component matters: STAIRS beats {a}", "marine-easy-medium-curves", "marine_easy", "medium",
       "stairs", a, "unseen") for a in ("wo_temporal", "wo_spatial", "wo_dropout", "wo_st", "wo_std")],
    ("the temporal module lowers the dormant-neuron ratio (the ratio without it is above)",
     "marine-easy-medium-curves", "marine_easy", "medium", "wo_temporal", "stairs", "dormant"),
    ("the spatial module lowers the dormant-neuron ratio (the ratio without it is above)",
     "marine-easy-medium-curves", "marine_easy", "medium", "wo_spatial", "stairs", "dormant"),
    ("the temporal module lowers it more than the spatial one (w/o temporal above w/o spatial)",
     "marine-easy-medium-curves", "marine_easy", "medium", "wo_temporal", "wo_spatial", "dormant"),
    *[(ATTENTION_CLAIM, exp, ts, q, "updet-m", "stairs", "attention")
      for exp, ts, q in [("marine-easy-medium-curves", "marine_easy", "medium"),
                         ("marine-easy-6000", "marine_easy", "medium"), ("medium-comparisons", "marine_hard", "medium"),
                         ("stalker-zealot-comparisons", "stalker_zealot", "medium"), ("cn-sweep", "cn", "expert"),
                         ("cn-sweep", "cn", "medium")]],
]
PAPER_TASK_SETS = {"marine_easy": "Marine-Easy", "marine_hard": "Marine-Hard", "stalker_zealot": "Stalker-Zealot",
                   "terran": "SMAC-v2 Terran", "protoss": "SMAC-v2 Protoss", "zerg": "SMAC-v2 Zerg",
                   "cn": "Cooperative navigation", "halfcheetah": "HalfCheetah"}


def task_names(ts: envs.TaskSet, which: str) -> list[str]:
    return {"source": list(ts.train), "unseen": [n for n in ts.eval if n not in ts.train], "all": list(ts.eval)}[which]


def seed_values(runs: list[dict], ts: envs.TaskSet, which: str) -> np.ndarray:
    """Per seed: the dormant-neuron ratio of its final network (%), the normalised entropy of its final
    policy's own-token query (report.attention_values, % of uniform; seeds with an attention.json), or its
    report.late_average over the tasks `which` names, in the task set's display unit."""
    if which == "dormant":
        return 100.0 * np.array([r["summary"]["dormant_ratio"] for r in runs])
    if which == "attention":
        return report.attention_values(runs, "entropy")
    key, _, scale = report.metric(ts)
    return scale * report.late_average(runs, task_names(ts, which), key)[0]


def paper_figure(claim: tuple, paper: dict, brief: bool = False) -> str:
    """The paper's numbers for a claim row (results/paper.json), or where the paper shows it; `brief`:
    the numbers alone (A vs B, as the claim names them) or "figure" / "not transcribed"."""
    _, _, ts, q, a, b, which = claim
    name = PAPER_TASK_SETS[ts]
    if which == "dormant":
        return "figure" if brief else \
            "Marine-Hard, all 12 tasks (figure \"Average dormant neuron ratios of STAIRS vs. ablations\", no numbers)"
    if which == "attention":
        return "figures" if brief else ("\"Attention Dynamics over Time\": a basic transformer's maps "
                                        "\"nearly uniform\", STAIRS's \"sharper token-level concentration\" "
                                        "(figures, no numbers)")
    if ts == "cn":
        return "not transcribed" if brief else f"{name} table (not transcribed)"
    if b.startswith("wo_"):
        abl = paper["ablation"][ts]
        x, y = abl[a]["unseen_avg"], abl[b]["unseen_avg"]
        return f"{x:.1f} vs {y:.1f}" if brief else f"{a} {x:.1f} vs {b} {y:.1f} ({name}, mean of four qualities)"
    per = paper["per_task"][ts][q]
    names = task_names(envs.TASK_SETS[ts], which)
    if b == "behaviour":
        x = np.mean([per[a][n][0] for n in names])
        return f"{x:.1f}" if brief else f"{a} {x:.1f} ({name}; its datasets' win rates: appendix)"
    avg = lambda m: per[m]["avg"][0] if which == "all" else np.mean([per[m][n][0] for n in names])
    return f"{avg(a):.1f} vs {avg(b):.1f}" if brief else f"{a} {avg(a):.1f} vs {b} {avg(b):.1f} ({name})"


def claim_rows(results: Path, claims=CLAIMS) -> list[dict]:
    """One row per claim of `claims`: its measured figures (mean ± sample std over seeds, as RULE
    averages them), the seeds, the difference with its 95% interval, p, Holm's p and the verdict, all
    from the result files under `results`. Holm's correction runs over every row of CLAIMS that has a
    test, whichever rows are asked for. An attention claim has a row only where both sides have an
    attention.json for MIN_ATTENTION_SEEDS seeds or more."""
    wanted = set(claims)
    rows = [r for r in all_claim_rows(results) if r["key"] in wanted]
    return [{k: v for k, v in r.items() if k != "key"} for r in rows]


def all_claim_rows(results: Path) -> list[dict]:
    """claim_rows of every claim of CLAIMS, each with its claim tuple under "key"; computed once per
    state of the result files (the pages ask for the rows many times)."""
    stamp = (results.resolve(), tuple((p.as_posix(), p.stat().st_mtime_ns) for p in sorted(results.rglob("*.json*"))))
    if stamp not in _ROWS:
        _ROWS.clear()
        _ROWS[stamp] = judged_rows(results)
    return _ROWS[stamp]


_ROWS: dict = {}


def judged_rows(results: Path) -> list[dict]:
    """The rows of every claim of CLAIMS with their verdicts (all_claim_rows, uncached)."""
    paper, groups, rows, tested = json.loads(report.PAPER.read_text()), {}, [], []
    for claim in CLAIMS:
        text, exp, ts_name, q, a, b, which = claim
        ts = envs.TASK_SETS[ts_name]
        if exp and exp not in groups:
            groups[exp] = report.finished(results / exp)
        runs = {k: groups[exp].get((ts_name, q, k)) for k in (a, b)} if exp else {}
        row = {"key": claim, "claim": text, "experiment": exp, "task_set": ts_name, "quality": q, "a": a, "b": b,
               "tasks": which, "paper": paper_figure(claim, paper),
               "paper_brief": paper_figure(claim, paper, brief=True)}
        if b == "behaviour" and runs.get(a):
            ref = json.loads((results / exp / ts_name / f"behaviour-{q}.json").read_text())["reference"]
            runs[b] = [] if any(n not in ref for n in task_names(ts, which)) else None
            level = np.array([report.metric(ts)[2] * np.mean([ref[n] for n in task_names(ts, which)])])
        if which == "attention" and any(len(seed_values(runs.get(k) or [], ts, which)) < MIN_ATTENTION_SEEDS
                                        for k in (a, b)):
            continue                                          # no row without attention.json of enough seeds
        if not exp or len(runs.get(a) or []) < 2 or (b != "behaviour" and len(runs.get(b) or []) < 2):
            rows.append({**row, "measured": "", "verdict": "not shown"})
            continue
        va = seed_values(runs[a], ts, which)
        vb = level if b == "behaviour" else seed_values(runs[b], ts, which)
        d, lo, hi, p, _ = evidence.welch(va, vb)
        row["updates"] = "/".join(f"{n:,}" for n in sorted({r["steps"] * len(ts.train)
                                                            for k in (a, b) for r in runs[k] or []}))
        row.update(measured=f"{evidence.spread(va)} vs {evidence.spread(vb)}",
                   seeds=f"{len(va)}" + ("" if len(vb) == 1 else f" + {len(vb)}"), p=p,
                   difference=f"{d:+.1f} [{lo:+.1f}, {hi:+.1f}]", delta=claim_margin(results, claim, ts))
        rows.append(row)
        tested.append((row, va, vb))
    m = len(tested)
    for (row, va, vb), p_holm in zip(tested, evidence.holm([r["p"] for r, _, _ in tested])):
        row.update(p_holm=float(p_holm), verdict=evidence.judge(va, vb, p_holm, row["delta"]))
        if row["verdict"] == "inconclusive":
            row["resolve"] = evidence.seeds_to_resolve(va, vb, evidence.ALPHA / m, row["delta"])
    return rows


def claim_margin(results: Path, claim: tuple, ts: envs.TaskSet) -> float:
    """delta of a claim row (evidence.margin): a return's is read off its folder's behaviour policy (its
    mean return over the tasks it was measured on)."""
    _, exp, ts_name, q, _, _, which = claim
    key = report.metric(ts)[0] if which in ("source", "unseen", "all") else "percent"
    if key != "return":
        return evidence.margin(which, key)
    ref = json.loads((results / exp / ts_name / f"behaviour-{q}.json").read_text())["reference"]
    return evidence.margin(which, key, float(np.mean(list(ref.values()))))


def resolve_text(r: dict) -> str:
    """An inconclusive row's seeds to resolve it (evidence.seeds_to_resolve): "n seeds a side (verdict)",
    "> MAX_SEEDS seeds a side" where none do."""
    if r.get("verdict") != "inconclusive":
        return ""
    n, word = r["resolve"]
    return f"{n} seeds a side ({word})" if n else f"> {evidence.MAX_SEEDS} seeds a side"


VERDICTS = ("held", "reversed", "equivalent", "inconclusive", "not shown")


def verdict_counts(rows: list[dict]) -> str:
    """"n held, n reversed, ..." over claim rows, in VERDICTS' order."""
    return ", ".join(f"{sum(r['verdict'] == w for r in rows)} {w}" for w in VERDICTS)


def rule_text(results: Path) -> str:
    """RULE with its numbers: the seeds averaged, the family's size, alpha and delta."""
    m = sum("p" in r for r in all_claim_rows(results))
    return RULE.format(late=report.LATE, m=m, alpha=evidence.ALPHA, points=evidence.DELTA_POINTS,
                       ret=100 * evidence.DELTA_RETURN)


def status_line(results: Path) -> str:
    """One sentence: how many of CLAIMS each verdict got, and the largest share of the paper's
    budget that a StarCraft trial behind them used."""
    rows = claim_rows(results)
    share = max(r["steps"] for exp in dict.fromkeys(r["experiment"] for r in rows
                                                    if r["experiment"] and r["verdict"] != "not shown")
                for k, runs in report.finished(results / exp).items() if k[0] != "halfcheetah"
                for r in runs) / PAPER_STEPS
    return (f"Of the paper's {len(rows)} claims checked here, on this CPU at up to {100 * share:.1f}% of its "
            f"training budget: {verdict_counts(rows)}.")


ODIS_MARK = " †"
ODIS_NOTE = ("† ODIS at the committed trials' pre-training budget: its decoder's greedy action hardly depends on "
             "its skill ([odis-diagnosis]({link}odis-diagnosis/diagnosis.md)), so its policy is near its decoder's "
             "behaviour cloning.")


def odis_mark(r: dict) -> str:
    """The mark of a claim row that compares with ODIS (ODIS_NOTE says what it means)."""
    return ODIS_MARK if "odis" in (r["a"], r["b"]) else ""


def claims_table(results: Path, claims=CLAIMS, link: str = "results/") -> str:
    """The claims at a glance: RULE, then one row per claim (claim_rows)."""
    lines = [rule_text(results), "",
             "| claim | ours: task set, data | paper | measured here | seeds | difference [95% CI] | p | p (Holm) | "
             "verdict | seeds to resolve |", "|---" * 10 + "|"]
    rows = claim_rows(results, claims)
    for r in rows:
        va, _, vb = r["measured"].partition(" vs ")
        measured = f"{r['a']} {va} vs {r['b']} {vb}" if r["measured"] else ""
        lines.append(f"| {r['claim']} | {where(r, results, link)}{odis_mark(r)} | {r['paper']} | {measured} | "
                     f"{r.get('seeds', '')} | {r.get('difference', '')} | {p_text(r)} | {p_text(r, 'p_holm')} | "
                     f"{r['verdict']} | {resolve_text(r)} |")
    if any(odis_mark(r) for r in rows):
        lines += ["", ODIS_NOTE.format(link=link)]
    return "\n".join(lines)


COMPARISONS = {"marine-easy-medium-curves": "marine_easy", "medium-comparisons": "marine_hard",
               "stalker-zealot-comparisons": "stalker_zealot"}   # the three SMAC-like four-method comparisons
HEADLINE = [c for c in CLAIMS if c[1] in COMPARISONS and c[4] == "stairs" and c[5] in ("updet-m", "odis", "hissd")
            and c[6] == "unseen"]   # the README's rows: STAIRS against each baseline on the unseen tasks


def claims_brief(results: Path, claims=HEADLINE, link: str = "results/") -> str:
    """The README's claims: the verdict counts of the whole table, then one row per headline claim
    (claim_rows) with what was measured, the difference and the verdict, the claim named once over its
    consecutive rows; the rule, the other rows, the paper's sources and the seeds are in claims_table
    (results/README.md)."""
    every = claim_rows(results)
    lines = [f"All {len(every)} claim rows: {verdict_counts(every)}. Below, the headline rows (STAIRS against each "
             f"baseline on the unseen tasks of the three SMAC-like comparisons); figures are A vs B as each claim "
             f"names them (win rate %, mean ± sample std over seeds); the rule, every row, the paper's sources and "
             f"the seeds: [results/README.md]({link}README.md#claims).",
             "", "| claim | ours: task set, data | paper | here | difference [95% CI] | verdict (p, Holm's p) |",
             "|---" * 6 + "|"]
    refs, shown_claim = {}, None                               # refs: the experiments' pages, linked by reference
    for r in claim_rows(results, claims):
        claim = "" if r["claim"] == shown_claim else r["claim"]
        shown_claim = r["claim"]
        resolve = f"; resolved at {resolve_text(r)}" if r["verdict"] == "inconclusive" else ""
        lines.append(f"| {claim} | {where(r, results, link, refs)}{odis_mark(r)} | {r['paper_brief']} | "
                     f"{r['measured']} | {r.get('difference', '')} | {r['verdict']} "
                     f"({p_text(r)}, {p_text(r, 'p_holm')}{resolve}) |")
    lines += ["", ODIS_NOTE.format(link=link)]
    if refs:
        lines += [""] + [f"[{name}]: {target}" for name, target in refs.items()]
    return "\n".join(lines)


def aggregates_brief(results: Path, link: str = "results/") -> str:
    """The README's aggregate table: per SMAC-like comparison, each method's IQM on the source and the
    unseen tasks and P(STAIRS > it) on the unseen ones, with 95% intervals (report.aggregate_rows)."""
    lines = ["Interquartile mean over (seed x task) scores (win rate %, each seed's last "
             f"{report.LATE} evaluations) and the probability that STAIRS improves on each method, with "
             "stratified-bootstrap 95% intervals; the tables and plots: each comparison's page.", "",
             "| task set (page) | method | seeds | source IQM [95% CI] | unseen IQM [95% CI] | "
             "P(STAIRS > it), unseen |",
             "|---" * 6 + "|"]
    for exp, ts_name in COMPARISONS.items():
        groups = report.finished(results / exp)
        ts = envs.TASK_SETS[ts_name]
        configs = {(q, label): runs
                   for (t, q, label), runs in sorted(groups.items(), key=lambda kv: report.column_order(kv[0][2]))
                   if t == ts_name and label in ("stairs", "updet-m", "odis", "hissd")}
        for i, r in enumerate(report.aggregate_rows(ts, configs, report.metric(ts))):
            first = f"[{ts_name}, {r['quality']}]({link}{exp}/README.md)" if i == 0 else ""
            lines.append(f"| {first} | {r['algo']}{ODIS_MARK if r['algo'] == 'odis' else ''} | {r['seeds']} | "
                         f"{report.interval_text(r['iqm_source'])} | "
                         f"{report.interval_text(r['iqm_unseen'])} | {report.interval_text(r.get('poi_unseen'), 2)} |")
    return "\n".join(lines + ["", ODIS_NOTE.format(link=link)])


def p_text(r: dict, key: str = "p") -> str:
    """A claim row's p value (`key`: "p", or Holm's "p_holm") as the tables print it ("" where it has none)."""
    return "" if key not in r else "< 0.001" if r[key] < 0.001 else f"{r[key]:.3f}"


def where(r: dict, results: Path, link: str, refs: dict | None = None) -> str:
    """A claim row's task set, data and budget, linked to its experiment's page where that exists;
    given refs, the link is a reference [text][experiment] and refs gets the experiment's target."""
    budget = f", {r['updates']} updates" if r.get("updates") else ""
    if not (r["experiment"] and (results / r["experiment"]).is_dir()):
        return f"{r['task_set']}, {r['quality']}"
    target = f"{link}{r['experiment']}/README.md"
    if refs is None:
        return f"[{r['task_set']}, {r['quality']}{budget}]({target})"
    refs[r["experiment"]] = target
    return f"[{r['task_set']}, {r['quality']}{budget}][{r['experiment']}]"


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
    sweep*.json files (one per invocation that is kept), and ran_names, the trials they ran."""
    recs = [json.loads(f.read_text()) for f in sorted(out.glob("sweep*.json"))]
    return {"files": [f.name for f in sorted(out.glob("sweep*.json"))],
            "ran_names": {t for r in recs for t in r["ran"]},
            "wall_s": sum(r["wall_s"] for r in recs), "ran": sum(len(r["ran"]) for r in recs),
            "skipped": sum(len(r["skipped"]) for r in recs),
            "resumed": {k: v for r in recs for k, v in r["resumed"].items()}}


def commands(groups: dict) -> list[str]:
    """The sweep commands that make these trials, read from their config.json: one per set of trials
    that share every flag but the grid's axes (a folder whose algorithms ran with different --cfg, e.g.
    a baseline's shortened pre-training, takes one command each), with every flag whose value is not
    train.Args's default."""
    import train
    defaults = {f: v for f, v in train.field_defaults(train.Args).items()}
    axes = ("task_set", "quality", "algo", "seed", "steps")
    # where, how fast, what logged
    local = ("data_dir", "out", "resume", "eval_only", *train.SPEED_ONLY, *train.LOGGING_ONLY)
    public_cfg = {f"{k}={v}" for o in stairs_public.PUBLIC_CODE.values() for k, v in o.items()}
    shared = lambda a: json.dumps({k: [c for c in v if c not in public_cfg] if k == "cfg" else v
                                   for k, v in a.items() if k not in axes + local})
    runs = {}
    for d in groups["_dirs"]:      # a field saved before it existed ran with its default
        a = {**defaults, **json.loads((Path(d) / "config.json").read_text())["args"]}
        runs.setdefault(shared(a), []).append((Path(d).parent.name, a))
    out = []
    first = lambda item: min(report.column_order(folder.split("-", 2)[2]) for folder, _ in item[1])
    for key, members in sorted(runs.items(), key=first):                       # in the report's column order
        args = [a for _, a in members]
        axis = lambda k: list(dict.fromkeys(str(a[k]) for a in args))
        labels = sorted(dict.fromkeys(folder.split("-", 2)[2] for folder, _ in members), key=report.column_order)
        algos = list(dict.fromkeys(label.partition("+public_")[0] for label in labels))
        options = [label.partition("+public_")[2] or "none" for label in labels]
        words = ["python sweep.py", "--task-set", *axis("task_set"), "--quality", *axis("quality"), "--algo", *algos]
        if any(o != "none" for o in options):
            words += ["--public-option", *dict.fromkeys(options)]
        words += ["--seed", *sorted(set(axis("seed")), key=int), "--steps", *axis("steps")]
        for k, v in json.loads(key).items():
            if v != defaults.get(k) and v not in ([], "", False):
                flag = "--" + k.replace("_", "-")
                words += [flag] if v is True else [flag, *map(str, v)] if isinstance(v, list) else [flag, str(v)]
        out.append(" ".join(words))
    return out


def commands_table(results: Path, link: str = "results/") -> str:
    """Every sweep folder's command (read from its trials) and what its sweep records say it cost."""
    lines = ["| experiment | command | cost here |", "|---|---|---|"]
    for name in EXPERIMENTS:
        out = results / name
        if not out.is_dir() or not is_sweep(out):
            continue
        groups, sw = experiment(out), sweep_files(out)
        unrecorded = [d for d in groups["_dirs"] if Path(d).relative_to(out).as_posix() not in sw["ran_names"]]
        cost = (f"{sw['wall_s'] / 3600:.1f} h wall for {sw['ran']} trials ({', '.join(sw['files'])})"
                + (f"; {len(unrecorded)} more without a sweep record" if unrecorded else "") if sw["files"]
                else f"{len(groups['_dirs'])} trial{'s' if len(groups['_dirs']) != 1 else ''}; no sweep record kept")
        lines.append(f"| [{name}]({link}{name}/README.md) | "
                     + "<br>".join(f"`{c}`" for c in commands(groups)) + f" | {cost} |")
    return "\n".join(lines)


# (task set, experiment folder whose STAIRS trials give the speed): the paper's budget is 30,000 steps
PAPER_STEPS = 30_000
BUDGET_FROM = [("marine_easy", "marine-easy-medium-curves"), ("marine_hard", "medium-comparisons"),
               ("stalker_zealot", "stalker-zealot-comparisons"), ("cn", "cn-sweep")]


def paper_budget(results: Path, link: str = "results/") -> str:
    """The paper's 30,000 steps (one update per training task each) per STAIRS trial, at the
    training speed the committed STAIRS trials logged (updates/s, range over trials)."""
    lines = ["| task set | updates per trial | STAIRS updates/s here (committed trials) | "
             "hours of training per trial |",
             "|---|---|---|---|"]
    for ts, exp in BUDGET_FROM:
        groups = report.finished(results / exp)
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
        lines += [f"| sweep records | {', '.join(sw['files'])} |",
                  f"| wall time | {sw['wall_s']:.0f} s ({sw['wall_s'] / 3600:.2f} h) over {sw['ran']} trials run"
                  f" ({sw['skipped']} skipped as already finished) |"]
    lines.append(f"| resumed trials | "
                 f"{', '.join(f'{k} ({v})' for k, v in resumed_trials(out, sw).items()) or 'none'} |")
    for f in sorted(out.glob("*.csv")):
        lines.append(f"| per-trial wall times | [{f.name}]({f.name}) |")
    for key in (k for k in groups if k != "_dirs"):
        runs = groups[key]
        ups = [np.mean(r["updates_per_s"]) for r in runs]
        rss = [r["summary"]["peak_rss_mb"] / 1024 for r in runs if "peak_rss_mb" in r["summary"]]
        lines.append(f"| {key[2]} ({key[0]}, {key[1]}) | {len(runs)} seed{'s' if len(runs) > 1 else ''}; "
                     f"{min(ups):.2f}-{max(ups):.2f} updates/s "
                     f"per trial" + (f"; peak RSS {min(rss):.2f}-{max(rss):.2f} GiB" if rss else "") + " |")
    lines += attempt_lines(out)
    return lines


def resumed_trials(out: Path, sw: dict) -> dict[str, str]:
    """{trial: where it resumed} of every finished trial that resumed from a checkpoint, by any record
    that says so: the sweep records, an attempt of its attempts.jsonl that started after update 0, or
    (a trial without attempts.jsonl) the resume path its config.json keeps."""
    found = {k: {v} for k, v in sw["resumed"].items()}                 # trial -> the updates it resumed at
    unrecorded = set()
    for summary in sorted(out.glob("*/seed*/summary.json")):
        d, name = summary.parent, summary.parent.relative_to(out).as_posix()
        if (d / "attempts.jsonl").exists():
            starts = {r["from_update"] for r in map(json.loads, (d / "attempts.jsonl").read_text().splitlines())}
            found.setdefault(name, set()).update(u for u in starts if u > 0)
        elif json.loads((d / "config.json").read_text())["args"].get("resume"):
            unrecorded.add(name)
    text = {k: "from update " + ", ".join(map(str, sorted(v))) for k, v in found.items() if v}
    text.update({k: "from a checkpoint, update not recorded: config.json's args.resume"
                 for k in unrecorded - set(text)})
    return dict(sorted(text.items()))


def attempt_lines(out: Path) -> list[str]:
    """Per trial, the commits that trained it and the wall time of its attempts, from the attempts.jsonl
    that sweep.py writes (folders made before it existed: "not recorded")."""
    trials = sorted(out.glob("*/seed*/summary.json"))
    logs = {p.parent: [json.loads(line) for line in (p.parent / "attempts.jsonl").read_text().splitlines()]
            for p in trials if (p.parent / "attempts.jsonl").exists()}
    if not logs:
        return ["| code commit | not recorded in the result files |"]
    lines = ([] if len(logs) == len(trials)
             else ["| code commit of the other trials | not recorded in the result files |"])
    for d, recs in logs.items():
        started = [r for r in recs if "finished" not in r]
        ends = [r["from_update"] for r in started[1:]] + ["end"]
        commits = ", ".join(f"{short_commit(r['commit'])} (updates {r['from_update']}-{e}"
                            + (f", {r['threads']} thread{'s' if r['threads'] != 1 else ''})" if "threads" in r else ")")
                            for r, e in zip(started, ends))
        wall = sum(r["wall_s"] for r in recs if "wall_s" in r)
        gaps = ", ".join(f"{a}-{b}" if a < b else f"{a}" for a, b in record_gaps(d / "metrics.jsonl"))
        lines.append(f"| {d.parent.name}/{d.name} | commits {commits}; "
                     f"{len(started)} attempt{'s' if len(started) != 1 else ''}, the finishing one "
                     f"{wall / 3600:.2f} h wall"
                     + (f"; no training record at updates {gaps} (lost with a killed run: its "
                        f"evaluations are complete)" if gaps else "") + " |")
    return lines


def record_gaps(metrics: Path) -> list[tuple[int, int]]:
    """The runs of missing training records in a metrics.jsonl, as (first, last) updates: train.py
    logs one at every train.LOG_EVERY-th update. (A log flushed only at evaluations lost its later
    records when a run was killed without warning.)"""
    import train
    every = train.LOG_EVERY
    logged = {r["update"] for r in map(json.loads, metrics.read_text().splitlines()) if "eval" not in r}
    runs = []
    for u in range(every, max(logged, default=0), every):
        if u in logged:
            continue
        if runs and runs[-1][1] == u - every:
            runs[-1] = (runs[-1][0], u)      # extends the run that ends just before
        else:
            runs.append((u, u))
    return runs


def experiment(out: Path) -> dict:
    """A sweep folder's finished trials with their directories (under "_dirs")."""
    groups = report.finished(out)
    groups["_dirs"] = sorted(str(s.parent) for s in out.glob("*/seed*/summary.json"))
    return groups


def page(out: Path, md: str, results: Path) -> str:
    """results/<experiment>/README.md of a sweep folder: what it is, its command, provenance, the
    report's tables and curves, and the claims it tests."""
    groups = experiment(out)
    sets = list(dict.fromkeys(k[0] for k in groups if k != "_dirs"))
    mine = [c for c in CLAIMS if c[1] == out.name]
    lines = [f"# {out.name}", "", EXPERIMENTS[out.name] + ".", "", "Generated by `python -m tools.pages` from the "
             "files of this folder; do not edit.", "", "## Command", "", *["    " + c for c in commands(groups)], "",
             "## Provenance", "", *provenance(out, groups), "", "## Tables", "", md, ""]
    lines += [f"![{ts} learning curves]({ts}/learning_curve.png)" for ts in sets]
    lines += [f"![{ts}: IQM with 95% intervals]({ts}/aggregates.png)" for ts in sets
              if (out / ts / "aggregates.png").exists()]
    if mine:
        lines += ["", "## Claims tested here", "", claims_table(results, mine, link="../")]
    return "\n".join(lines) + "\n"


def folder_page(out: Path) -> str:
    """results/<folder>/README.md of a folder that is not a sweep report: what it is and its files."""
    files = sorted(p.relative_to(out).as_posix() for p in out.rglob("*") if p.is_file() and p.name != "README.md")
    return "\n".join([f"# {out.name}", "", EXPERIMENTS[out.name] + ".", "", "Generated by `python -m tools.pages`; "
                      "do not edit.", "", "## Files", "", *[f"- [{f}]({f})" for f in files]]) + "\n"


def is_sweep(out: Path) -> bool:
    """Whether `out` is a sweep folder with a report (finished trials and a task set's folder)."""
    return any(out.glob("*/seed*/summary.json")) and any((out / k).is_dir() for k in envs.TASK_SETS)


def index(results: Path) -> str:
    """results/README.md: one row per experiment folder (task set, data, budget, seeds, headline, link)."""
    lines = ["# Results", "", "Every experiment folder of this directory, generated by `python -m tools.pages` "
             "from its files (do not edit). Headline: the overall average of each configuration at its last "
             "evaluation, mean ± std over seeds; the claims these results test are [below](#claims). Every ± of "
             "these pages and of the README is the sample standard deviation over seeds (ddof = 1); intervals are "
             "95% unless a table says otherwise (training/evidence.py).", "",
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
            what = report.metric(envs.TASK_SETS[ts])
            head += [(f"{ts}: " if len(sets) > 1 else "") + f"{r['algo']} ({r['quality']}) {report.cell(r, what)}"
                     for r in rows if r["task"] == "overall_avg"]
        lines.append(f"| {EXPERIMENTS[name]} | {', '.join(sets)} | {', '.join(dict.fromkeys(k[1] for k in keys))} | "
                     f"{budget} | {seeds} | {'; '.join(head)} | [{name}]({name}/README.md) |")
    lines += ["", "## Claims", "", claims_table(results, link="")]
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


# ----------------------------------------------------------------------------------------------


GENERATED = ("README.md", "docs")     # the files (or folders of .md files) whose blocks `main` rebuilds


def generated_files(root: Path) -> list[Path]:
    """README.md and every page of docs/ that holds a `<!-- report: ... -->` block."""
    files = [f for g in GENERATED for f in ([root / g] if (root / g).is_file() else sorted((root / g).glob("*.md")))]
    return [f for f in files if README_BLOCK.search(f.read_text())]


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.parse_args(argv)
    with command_line():
        results = report.ROOT / "results"
        reports = {}
        texts = pages(results, reports)
        for path, text in texts.items():
            atomic_write(path, text)
        blocks = {f: readme(f, reports) for f in generated_files(report.ROOT)}
        print(f"{results}: {len(texts)} pages, "
              + ", ".join(f"{f.relative_to(report.ROOT)} {n} blocks" for f, n in blocks.items()) + " rebuilt")


if __name__ == "__main__":
    main()
