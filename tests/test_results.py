"""The committed results and the paper's numbers beside them: README's result tables are exactly
what `python sweep.py --readme README.md` (pages.readme) builds from the files under results/, and
results/paper.json is what the paper's .tex says (re-read here by an independent parser)."""
import json
import re
import shutil
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import envs
import sweep
import train
from conftest import ROOT, SHARED, needs_shared
from models import stairs_public
from tools import pages
from training import evidence, learners, report

TEX = SHARED / "paper" / "stairs-former.tex"
PAPER = json.loads(report.PAPER.read_text())


GENERATED = ["README.md", *sorted(p.relative_to(ROOT).as_posix() for p in (ROOT / "docs").glob("*.md"))]


def test_generated_blocks_and_results_pages_are_what_the_committed_results_give(tmp_path):
    """README.md's and docs/'s generated blocks and every results page are exactly what tools/pages.py
    writes from the files under results/ (one report per sweep folder, shared by all of them)."""
    shutil.copytree(ROOT / "results", tmp_path / "results", ignore=shutil.ignore_patterns("README.md"))
    for name in GENERATED:
        (tmp_path / name).parent.mkdir(exist_ok=True)
        shutil.copy(ROOT / name, tmp_path / name)
    reports = {}
    texts = pages.pages(tmp_path / "results", reports)
    committed = {p.relative_to(ROOT).as_posix() for p in (ROOT / "results").glob("**/README.md")}
    assert {p.relative_to(tmp_path).as_posix() for p in texts} == committed, "a results page is missing or extra"
    for path, text in texts.items():
        assert text == (ROOT / path.relative_to(tmp_path)).read_text(), \
            f"{path.relative_to(tmp_path)} differs from its generator: run `python -m tools.pages`"
    blocks = sum(pages.readme(tmp_path / name, reports) for name in GENERATED if pages.README_BLOCK.search(
        (tmp_path / name).read_text()))
    assert blocks >= 8
    for name in GENERATED:
        assert (tmp_path / name).read_text() == (ROOT / name).read_text(), \
            f"{name}'s generated blocks differ from the committed results: run `python -m tools.pages`"


def test_readme_is_short_and_tells_no_work_history():
    text = (ROOT / "README.md").read_text()
    assert len(text.encode()) <= 25_000
    for word in ("issue", "session", "SPEC-NOTES", "measured by", "this session"):
        assert word.lower() not in text.lower(), word
    for name in GENERATED[1:]:
        assert "SPEC-NOTES" not in (ROOT / name).read_text() and "issue " not in (ROOT / name).read_text(), name


def test_readme_commands_parse_against_the_command_lines():
    """Every `python train.py ...` and `python sweep.py ...` line of README and docs/ is accepted by
    its argument parser (paths and placeholders aside)."""
    text = "\n".join((ROOT / name).read_text().replace("\\\n", " ") for name in GENERATED)
    commands = re.findall(r"`(python (?:train|sweep)\.py[^`]*)`", text)
    commands += [re.sub(r"\s+#.*$", "", ln.strip()) for ln in text.splitlines()
                 if re.match(r" {4}python (train|sweep)\.py", ln)]
    usable = [c.split() for c in commands if not re.search(r"<|\.\.\.|\[", c)]              # placeholders aside
    train_cmds = [w[2:] for w in usable if w[1] == "train.py"]
    sweep_cmds = [w[2:] for w in usable if w[1] == "sweep.py"]
    assert len(train_cmds) >= 2 and len(sweep_cmds) >= 8
    for argv in train_cmds:
        train.parse_args(argv)
    for argv in sweep_cmds:
        sweep.parse_args(argv)


def test_claim_verdicts_follow_the_stated_rule():
    """Every shown row of the claims table: its p is Welch's on the row's seeds, its Holm p the
    correction over all rows with a test, and its verdict evidence.judge's on those (the rule's one
    implementation, tested in tests/test_evidence.py); an inconclusive row names the seeds to resolve it."""
    rows = [r for r in pages.claim_rows(ROOT / "results") if "p" in r]
    np.testing.assert_allclose([r["p_holm"] for r in rows], evidence.holm([r["p"] for r in rows]))
    assert {r["verdict"] for r in rows} <= {"held", "reversed", "equivalent", "inconclusive"}
    for r in rows:
        if r["verdict"] in ("held", "reversed"):
            assert r["p_holm"] < evidence.ALPHA and r["difference"].startswith("+" if r["verdict"] == "held" else "-")
        else:
            assert r["p_holm"] >= evidence.ALPHA
        assert (r["verdict"] == "inconclusive") == bool(pages.resolve_text(r)), r["claim"]
    table = pages.claims_table(ROOT / "results")
    assert f"Holm-corrected over the {len(rows)} rows" in table


def test_claims_read_the_committed_trials():
    """The dormant-neuron claim's figures are the committed ablation trials' summary.json values, a
    claim without an experiment is "not shown", and the rule is stated above the table."""
    results = ROOT / "results"
    rows = pages.claim_rows(results, [c for c in pages.CLAIMS if c[6] == "dormant" or not c[1]])
    dormant = [r for r in rows if r["tasks"] == "dormant"]
    assert len(dormant) == 3 and all(r["paper"].startswith("Marine-Hard") for r in dormant)
    ratio = lambda algo: 100 * np.array([json.loads(f.read_text())["dormant_ratio"] for f in sorted(
        (results / "marine-easy-medium-curves" / f"marine_easy-medium-{algo}").glob("seed*/summary.json"))])
    wo_t, base = ratio("wo_temporal"), ratio("stairs")
    sd = lambda v: np.std(v, ddof=1)                                       # every ± is a sample std
    assert len(wo_t) == 3 and dormant[0]["measured"] == (f"{wo_t.mean():.1f} ± {sd(wo_t):.1f} vs "
                                                         f"{base.mean():.1f} ± {sd(base):.1f}")
    assert [r["verdict"] for r in rows if not r["experiment"]] == ["not shown"]
    table = pages.claims_table(results, pages.CLAIMS[:1])
    assert table.index("Rule:") < table.index("| claim |")


def test_the_readme_claims_are_the_full_tables_headline_rows_in_brief():
    """The README's brief claims: the verdict counts of the full table, then its headline rows with
    the full rows' measured figures, difference and verdict, and the paper's figures of the full row
    (its numbers, without the algorithm names), the claim named on its first row only."""
    results = ROOT / "results"
    rows, brief = pages.claim_rows(results), pages.claims_brief(results)
    head = pages.claim_rows(results, pages.HEADLINE)
    assert len(head) == 9 and all(r["a"] == "stairs" and r["tasks"] == "unseen" for r in head)
    counts = ", ".join(f"{sum(r['verdict'] == w for r in rows)} {w}" for w in pages.VERDICTS)
    assert f"All {len(rows)} claim rows: {counts}." in brief
    cells = [line.split(" | ")[0].removeprefix("|").strip() for line in brief.splitlines() if line.startswith("| ")][1:]
    named, read = [c for c in cells if c], []
    for c in cells:
        read.append(c or read[-1])                                               # an empty cell: the claim above
    assert read == [r["claim"] for r in head] and len(named) == len(set(named)), \
        "a claim is not named once over its rows"
    for r in head:
        assert f"| {r['paper_brief']} | {r['measured']} | {r['difference']} | {r['verdict']} (" in brief, r["claim"]
        for number in r["paper_brief"].split(" vs "):
            assert number in r["paper"], (r["claim"], number)
    used = set(re.findall(r"\]\[([^\]]+)\]", brief))                # the rows' reference links ...
    defined = dict(re.findall(r"^\[([^\]]+)\]: (\S+)$", brief, re.M))  # ... and their targets
    assert used == set(defined) == set(pages.COMPARISONS)
    assert all((ROOT / target).is_file() for target in defined.values()), defined


def test_every_spread_of_the_tables_is_the_sample_std_of_the_trial_files():
    """Each configuration's results.json row of every committed sweep folder: the mean and the sample
    std (ddof = 1) over its seeds' summary.json final evaluations, recomputed here; and each shown cell."""
    checked = 0
    for rows_file in sorted((ROOT / "results").glob("*/*-*/results.json")):
        summaries = [json.loads(f.read_text()) for f in sorted(rows_file.parent.glob("seed*/summary.json"))]
        if not summaries:
            continue
        rows = json.loads(rows_file.read_text())["rows"]
        for row in rows:
            key = "win_rate" if "win_rate_mean" in row else "return"
            names = [row["task"]] if row["group"] != "avg" else report.average_tasks(rows)[row["task"]]
            vals = np.array([np.mean([s["results"][n][key] for n in names]) for s in summaries])   # [seeds]
            assert row[f"{key}_mean"] == pytest.approx(vals.mean())
            assert row[f"{key}_std"] == (pytest.approx(np.std(vals, ddof=1)) if len(vals) > 1 else None)
            checked += 1
    assert checked > 500                                   # every row of every folder


def test_an_empty_readme_block_is_filled_and_the_text_after_it_kept(tmp_path):
    shutil.copytree(ROOT / "results", tmp_path / "results")
    readme = tmp_path / "README.md"
    readme.write_text("intro\n<!-- report: results/cn-sweep -->\n<!-- /report -->\nbetween\n"
                      "<!-- report: results/cn-sweep -->\nold table\n<!-- /report -->\nend\n")
    assert pages.readme(readme) == 2
    table = report.report(tmp_path / "results" / "cn-sweep")
    block = f"<!-- report: results/cn-sweep -->\n{table}\n<!-- /report -->"
    assert readme.read_text() == f"intro\n{block}\nbetween\n{block}\nend\n"


def test_readme_without_blocks_is_an_error(tmp_path):
    (tmp_path / "notes.md").write_text("# no result blocks here\n")
    with pytest.raises(ValueError, match="no '<!-- report"):
        pages.readme(tmp_path / "notes.md")
    assert (tmp_path / "notes.md").read_text() == "# no result blocks here\n"


def parse_tex_table(tex: str, label: str) -> dict:
    """{task set: {quality: {method: {task: [mean, (std)]}}}} of one of the paper's results tables:
    the SMAC ones have blocks (expert | medium) then (medium-expert | medium-replay); SMAC-v2's has
    (medium | medium-replay) with a block per race, rows "Terran 3" = terran_3_vs_3."""
    body = tex[tex.index(r"\label{%s}" % label):]
    body = body[: body.index(r"\end{table*}")]
    smacv2 = label == "tab:smacv2"
    blocks = [("medium", "medium-replay")] * 3 if smacv2 else [("expert", "medium"), ("medium-expert", "medium-replay")]
    block, out = 0, {}
    for row in re.findall(r"\\taskrow\{(.*)\}\s*$", body, re.M):
        name, *cells = [c.strip() for c in row.split("&")]
        if smacv2:
            race, n = name.lower().split()
            ts, task = race, "avg" if n == "avg" else f"{race}_{n}_vs_{n}"
        else:
            pair = re.fullmatch(r"(\d+)m(\d+)m", name)
            ts, task = label, f"{pair[1]}m_vs_{pair[2]}m" if pair else name.lower() if name == "Avg" else name
        nums = [[float(x) for x in re.findall(r"\d+\.\d+", c)] for c in cells]
        for k, value in enumerate(nums):
            quality, method = blocks[block][k // 4], ("updet-m", "odis", "hissd", "stairs")[k % 4]
            out.setdefault(ts, {}).setdefault(quality, {}).setdefault(method, {})[task] = value
        block += task == "avg"
    return out


@needs_shared(TEX, "the paper's LaTeX source (its tables are checked against results/paper.json)")
def test_paper_numbers_are_the_papers_tables():
    tex = TEX.read_text()
    for ts, label in [("marine_easy", "tab:add_marine_easy"), ("marine_hard", "tab:main_results_marin_hard"),
                      ("stalker_zealot", "tab:main_results_stalker_zealot")]:
        assert PAPER["per_task"][ts] == parse_tex_table(tex, label)[label], ts
    races = parse_tex_table(tex, "tab:smacv2")
    assert races == {race: PAPER["per_task"][race] for race in ("terran", "protoss", "zerg")}
    hc = tex[tex.index(r"\label{tab:mamujoco}"):]                                   # returns, one quality
    hc = hc[: hc.index(r"\end{table*}")]
    partition = lambda name: "avg" if "Avg" in name else "hc-" + "-".join(re.findall(r"\d", name))
    got = {}
    for row in re.findall(r"\\taskrow\{(.*)\}\s*$", hc, re.M):
        name, *cells = [c.strip() for c in row.split("&")]
        for method, c in zip(("updet-bc", "odis", "stairs"), cells):
            got.setdefault(method, {})[partition(name)] = [float(x) for x in re.findall(r"-?\d+\.\d+", c)]
    assert PAPER["per_task"]["halfcheetah"] == {"medium": got}
    assert got["stairs"]["hc-1-1-1-1-1-1"] == [1006.0, 420.4] and got["updet-bc"]["avg"] == [-6.1]
    table4 = tex[tex.index(r"\label{tab:ablation}"):tex.index(r"\label{tab:ablation}") + 3000]
    seen, unseen = table4.split("{Unseen}")[0], table4.split("{Unseen}")[1]
    for ts, row in [("marine_hard", "Marine-Hard"), ("marine_easy", "Marine-Easy"),
                    ("stalker_zealot", "Stalker-Zealot")]:
        for part, key in [(seen, "source_avg"), (unseen, "unseen_avg")]:
            line = next(x for x in part.splitlines() if f"& {row} " in x)
            values = [float(v) for v in re.findall(r"\d+\.\d", line)]
            algos = ["stairs", "wo_temporal", "wo_spatial", "wo_dropout", "wo_st", "wo_std"]
            assert [PAPER["ablation"][ts][a][key] for a in algos] == values, (ts, key)


@pytest.mark.parametrize("ts", ["marine_easy", "marine_hard", "stalker_zealot", "terran", "protoss", "zerg",
                                "halfcheetah"])
def test_paper_tables_cover_our_task_sets(ts):
    """Every method and quality of the paper's table names exactly this project's tasks of the set."""
    for methods in PAPER["per_task"][ts].values():
        for per_task in methods.values():
            assert set(per_task) == set(envs.TASK_SETS[ts].eval) | {"avg"}


@pytest.mark.parametrize("ts", ["marine_easy", "marine_hard", "stalker_zealot"])
def test_table4_averages_are_means_over_the_four_qualities(ts):
    """Why the report says Table 4 is not one quality: its STAIRS seen / unseen numbers are the means of
    the per-quality tables' source / unseen averages (to the table's rounding)."""
    tset, per = envs.TASK_SETS[ts], PAPER["per_task"][ts]
    unseen = [n for n in tset.eval if n not in tset.train]
    for key, names in [("source_avg", tset.train), ("unseen_avg", unseen)]:
        mean = np.mean([np.mean([per[q]["stairs"][n][0] for n in names]) for q in envs.QUALITIES])
        assert abs(mean - PAPER["ablation"][ts]["stairs"][key]) < 0.06


def test_paper_column_averages_its_tasks():
    rows = [{"task": n, "group": "source" if n in ("3m", "5m", "10m") else "unseen"}
            for n in envs.TASK_SETS["marine_easy"].eval]
    rows += [{"task": f"{g}_avg", "group": "avg"} for g in ("source", "unseen", "overall")]
    per_task = PAPER["per_task"]["marine_easy"]["medium"]["stairs"]
    cells = report.paper_column(per_task, rows)
    assert cells[:10] == [f"{per_task[r['task']][0]:.1f}" for r in rows[:10]]
    assert cells[10] == f"*{np.mean([per_task[n][0] for n in ('3m', '5m', '10m')]):.1f}*" == "*88.3*"
    assert cells[12] == "*84.1*"                                       # the paper's own Avg row


def test_public_options_are_one_grid_axis_each_alone(tmp_path):
    ns = sweep.parse_args(["--task-set", "marine_easy", "--quality", "medium", "--algo", "stairs", "--seed", "0", "1",
                           "--public-option", "none", *stairs_public.PUBLIC_CODE, "--cfg", "lr=0.001",
                           "--out", str(tmp_path)])
    trials = sweep.make_trials(ns)
    assert [t.dir.relative_to(tmp_path).as_posix() for t in trials[::2]] == ["marine_easy-medium-stairs/seed0"] + [
        f"marine_easy-medium-stairs+public_{o}/seed0" for o in stairs_public.PUBLIC_CODE]
    sizes = dict(d_own=10, d_oa=13, d_en=13, n_base_actions=5)
    for t, option in zip(trials[::2], ["none", *stairs_public.PUBLIC_CODE]):
        cfg = stairs_public.build_config("stairs", **sizes,
                                         **learners.parse_overrides(t.args.cfg, stairs_public.PublicConfig))
        assert cfg == stairs_public.build_config("stairs", **sizes, lr=0.001,
                                                 **stairs_public.PUBLIC_CODE.get(option, {}))
    everything = {k: v for o in stairs_public.PUBLIC_CODE.values() for k, v in o.items()}
    assert stairs_public.build_config("stairs", True, **sizes) == stairs_public.build_config("stairs", **sizes,
                                                                                            **everything)


def test_report_lays_out_ablations_and_public_options_beside_stairs(tmp_path):
    """Copies of the committed STAIRS trial under an ablation's and an option's folder name: their rows
    of the averages tables must equal STAIRS's, with Table 4's numbers for the ablation."""
    out = tmp_path / "sweep"
    src, keep = ROOT / "results" / "marine-easy-medium-curves", {"marine_easy", "marine_easy-medium-stairs"}
    shutil.copytree(src, out, ignore=lambda d, names: [n for n in names if Path(d) == src and n not in keep])
    for label in ("wo_std", "stairs+public_b"):
        shutil.copytree(out / "marine_easy-medium-stairs", out / f"marine_easy-medium-{label}")
    md = report.report(out)
    stairs_row = next(x for x in md.splitlines() if x.startswith("| stairs | "))
    same = "| " + " | ".join(stairs_row.split(" | ")[1:5])
    assert f"| wo_std {same} | 87.9 | 79.7 |" in md
    assert f"| stairs+public_b {same} |" in md
    header = next(x for x in md.splitlines() if x.startswith("| task |"))
    assert header.split(" | ")[1:4] == ["medium: stairs", "medium: stairs+public_b", "medium: wo_std"]


def test_report_columns_follow_the_algorithms_then_the_public_options_order():
    """Columns: stairs_td3bc.ALL_ALGOS's order, each algorithm's public-code options after it in
    stairs_public.PUBLIC_CODE's order (not alphabetical, which would put double_q between d and e)."""
    labels = ["updet-m", "stairs+public_double_q", "wo_std", "stairs+public_e", "stairs", "stairs+public_d"]
    assert sorted(labels, key=report.column_order) == [
        "stairs", "stairs+public_d", "stairs+public_e", "stairs+public_double_q", "wo_std", "updet-m"]


def test_behaviour_column_averages_only_complete_groups():
    rows = [{"task": "a", "group": "source"}, {"task": "b", "group": "source"}, {"task": "c", "group": "unseen"},
            *[{"task": f"{g}_avg", "group": "avg"} for g in ("source", "unseen", "overall")]]
    assert report.behaviour_column({"a": 0.5, "b": 0.25, "c": 1.0}, rows) == \
        ["50.0", "25.0", "100.0", "*37.5*", "*100.0*", "*58.3*"]
    assert report.behaviour_column({"a": 0.5, "b": 0.25}, rows) == ["50.0", "25.0", "n/a", "*37.5*", "", ""]


def test_halfcheetah_report_shows_returns_beside_the_papers(tmp_path):
    """A MaMuJoCo sweep's tables are episode returns (not win rates x 100): mean ± sample std over seeds, the
    datasets' return as the behaviour column, and the paper's STAIRS and UPDeT-BC numbers beside."""
    ts = envs.TASK_SETS["halfcheetah"]
    out = tmp_path / "sweep"
    (out / "halfcheetah").mkdir(parents=True)
    (out / "halfcheetah" / "behaviour-medium.json").write_text(
        json.dumps({"reference": {n: 2000.0 + k for k, n in enumerate(ts.train)}}))
    returns = {}
    for algo in ("stairs", "updet-bc"):
        for seed in (0, 1):
            d = out / f"halfcheetah-medium-{algo}" / f"seed{seed}"
            d.mkdir(parents=True)
            r = {n: {"win_rate": 0.0, "return": 100.0 * k + 10 * seed + (algo == "stairs"), "length": 1000.0}
                 for k, n in enumerate(ts.eval)}
            returns[(algo, seed)] = r
            (d / "config.json").write_text(json.dumps({"args": {"task_set": "halfcheetah", "quality": "medium",
                                                                "seed": seed, "steps": 4}}))
            (d / "metrics.jsonl").write_text(json.dumps({"update": 12, "updates_per_s": 0.5}) + "\n"
                                             + json.dumps({"update": 12, "eval": r}) + "\n")
            (d / "summary.json").write_text(json.dumps({"results": r}))
    md = report.report(out)
    assert "### halfcheetah: return, mean ± sample std over seeds" in md
    header = next(x for x in md.splitlines() if x.startswith("| task |"))
    assert header == ("| task | medium: stairs | medium: updet-bc | medium: behaviour | medium: stairs (paper) "
                      "| medium: updet-bc (paper) |")
    row = next(x for x in md.splitlines() if x.startswith("| hc-2-2-2 |")).split(" | ")
    k = ts.eval.index("hc-2-2-2")
    # sd of x, x + 10
    assert row[1:] == [f"{100.0 * k + 6:.1f} ± 7.1", f"{100.0 * k + 5:.1f} ± 7.1", "2001.0", "1410.6", "-66.4 |"]
    overall = next(x for x in md.splitlines() if x.startswith("| *Overall avg* |")).split(" | ")
    assert overall[1] == f"{np.mean([returns[('stairs', s)][n]['return'] for s in (0, 1) for n in ts.eval]):.1f} ± 7.1"
    assert overall[-1] == "*-6.1* |" and (out / "halfcheetah" / "learning_curve.png").stat().st_size > 0


@given(st.lists(st.lists(st.floats(0, 1), min_size=6, max_size=6), min_size=2, max_size=4),
       st.integers(1, 5), st.integers(0, 4))
@settings(deadline=None)
def test_late_average_is_the_mean_of_the_last_common_evaluations(values, k, missing):
    """Oracle: per seed, the last k updates that every seed evaluated (seed 0 skips one update),
    averaged over the named tasks, by an explicit loop."""
    names = ["a", "b"]
    runs = []
    for s, vals in enumerate(values):
        updates = [u for u in range(0, 60, 10) if not (s == 0 and u == 10 * missing)]
        runs.append({"evals": [{"update": u, "eval": {"a": {"win_rate": vals[u // 10]},
                                                     "b": {"win_rate": 1 - vals[u // 10] / 2},
                                                     "c": {"win_rate": 7.0}}} for u in updates]})
    common = [u for u in range(0, 60, 10) if u != 10 * missing]
    want_updates = common[-k:]
    want = []
    for vals in values:
        total = 0.0
        for u in want_updates:
            total += (vals[u // 10] + (1 - vals[u // 10] / 2)) / 2
        want.append(total / len(want_updates))
    per, updates = report.late_average(runs, names, "win_rate", k)
    assert updates == want_updates
    np.testing.assert_allclose(per, want, rtol=1e-12)


def test_report_has_the_late_averages_of_the_committed_marine_hard_trials():
    """The late table's overall row equals late_average over the committed trials' metrics."""
    out = ROOT / "results" / "medium-comparisons"
    groups = report.finished(out)
    ts = envs.TASK_SETS["marine_hard"]
    md = report.late_table(ts, {("medium", "stairs"): groups[("marine_hard", "medium", "stairs")]})
    per, updates = report.late_average(groups[("marine_hard", "medium", "stairs")], ts.eval, "win_rate")
    assert len(updates) == report.LATE and len(per) == len(groups[("marine_hard", "medium", "stairs")]) >= 3
    row = next(x for x in md.splitlines() if x.startswith("| stairs (medium) |")).split(" | ")
    assert row[1:3] == [str(len(per)), ", ".join(map(str, updates))]
    assert row[-1] == f"{100 * per.mean():.1f} ± {100 * per.std(ddof=1):.1f} |"


@given(logged=st.sets(st.integers(1, 30)), last=st.integers(1, 30))
@settings(deadline=None)
def test_record_gaps_are_the_runs_of_missing_multiples_of_the_log_interval(logged, last, tmp_path_factory):
    """Oracle: every missing multiple of 20 below the last record lies in exactly one reported run, and
    each run is missing throughout, bounded by logged updates (or the start)."""
    updates = sorted({20 * k for k in logged} | {20 * last})
    path = tmp_path_factory.mktemp("m") / "metrics.jsonl"
    path.write_text("".join(json.dumps({"update": u, "td": 1.0}) + "\n" + json.dumps({"update": u, "eval": {}}) + "\n"
                            for u in updates))
    runs = pages.record_gaps(path)
    missing = [u for u in range(20, max(updates), 20) if u not in updates]
    assert [u for a, b in runs for u in range(a, b + 1, 20)] == missing
    assert all(a - 20 in updates or a == 20 for a, _ in runs) and all(b + 20 in updates for _, b in runs)


def test_attention_layers_table_is_every_seeds_attention_json_averaged():
    """Oracle: each row of the per-layer attention table is, for one layer application and query token
    type, the mean ± std over seeds of the values in each trial's attention.json, read straight from the
    files; its last layer's own row repeats the headline table's figures."""
    out = ROOT / "results" / "marine-easy-6000"
    groups = report.finished(out)
    configs = {("medium", a): groups[("marine_easy", "medium", a)] for a in ("stairs", "updet-m")}
    md = report.attention_layers_table("marine_easy", configs)
    rows = {tuple(x.strip("| ").split(" | ")[:3]): x.strip("| ").split(" | ")[3:]
            for x in md.splitlines() if x.startswith("| stairs") or x.startswith("| updet-m")}
    for algo in ("stairs", "updet-m"):
        files = [json.loads(f.read_text()) for f in sorted(out.glob(f"marine_easy-medium-{algo}/seed*/attention.json"))]
        assert files
        n_rows = 0
        for layer in files[0]["layers"]:
            for kind in files[0]["all"][layer]:
                got = rows[(f"{algo} (medium)", layer, kind)]
                vals = [[100 * f["all"][layer][kind][k] for f in files]
                        for k in ("entropy", "history_mass", "attacked_mass")]
                fmt = ((lambda v: f"{np.mean(v):.1f} ± {np.std(v, ddof=1):.1f}") if len(files) > 1
                       else (lambda v: f"{v[0]:.1f}"))
                assert got == [str(len(files)), *map(fmt, vals)], (algo, layer, kind)
                n_rows += 1
        assert n_rows == sum(1 for k in rows if k[0] == f"{algo} (medium)")
        head = report.attention_table("marine_easy", {("medium", algo): configs[("medium", algo)]})
        headline = next(x for x in head.splitlines() if x.startswith(f"| {algo} (medium)")).strip("| ").split(" | ")[1:]
        assert rows[(f"{algo} (medium)", files[0]["last_layer"], "own")] == headline


def test_report_writes_a_folder_of_trials_that_has_no_task_set_folder(tmp_path):
    """A folder of finished trials alone (no `<task set>/` beside them, as a hand-copied record) gets its
    tables: training/report.py makes the task-set folder instead of failing halfway with its
    per-configuration files written."""
    src = ROOT / "results" / "option-d-before-fix"
    shutil.copytree(src, tmp_path / "exp")
    assert not (tmp_path / "exp" / "marine_easy").exists()
    md = report.report(tmp_path / "exp")
    assert (tmp_path / "exp" / "marine_easy" / "results.md").read_text() == md + "\n"
    assert "| stairs+public_d (medium) | 1 |" in md


def test_values_table_is_the_committed_logs_binned_by_600_updates():
    """Oracle: marine-easy-6000 evaluates every 600 updates, so block k of its Q_tot/TD table is the mean
    over seeds of each trial's training records with update in (600 (k - 1), 600 k], read straight from
    metrics.jsonl; ODIS's blocks on marine_easy leave its pre-training records out."""
    out = ROOT / "results" / "marine-easy-6000"
    groups = report.finished(out)
    runs = groups[("marine_easy", "medium", "updet-m")]
    md = report.values_table("marine_easy", {("medium", "updet-m"): runs})
    assert f"records (one every {train.LOG_EVERY} updates) after" in md     # the trainer's logging interval
    # one record: no gap
    assert report.log_interval({("medium", "updet-m"): [{"training": runs[0]["training"][:1]}]}) == ""
    row = next(x for x in md.splitlines() if x.startswith("| updet-m (medium): TD loss |")).strip("| ").split(" | ")[1:]
    want = []
    for k in range(1, 11):
        per_seed = []
        for d in sorted(out.glob("marine_easy-medium-updet-m/seed*")):
            recs = [json.loads(x) for x in (d / "metrics.jsonl").read_text().splitlines()]
            per_seed.append(np.mean([r["td"] for r in recs if "td" in r and 600 * (k - 1) < r["update"] <= 600 * k]))
        want.append(f"{np.mean(per_seed):.2f}")
    assert row == want
    odis = report.finished(ROOT / "results" / "marine-easy-medium-curves")[("marine_easy", "medium", "odis")]
    assert all(r.get("stage") != "pretrain" for run in odis for r in run["training"])
    assert report.value_blocks(odis[0], "td")      # its main stage logs the TD term


def test_every_resumed_trial_is_named_with_its_updates_and_threads(tmp_path):
    """A trial resumed by the sweep's record, by an attempts.jsonl attempt after update 0, or (without
    attempts.jsonl) by config.json's resume path is in the page's resumed trials; one attempt from
    update 0 is not; an attempt's recorded torch threads are on its provenance line."""
    out = tmp_path / "exp"
    def trial(name, attempts=None, resume=""):
        d = out / name / "seed0"
        d.mkdir(parents=True)
        (d / "summary.json").write_text("{}")
        (d / "config.json").write_text(json.dumps({"args": {"resume": resume}}))
        (d / "metrics.jsonl").write_text("")
        if attempts is not None:
            (d / "attempts.jsonl").write_text("".join(json.dumps(a) + "\n" for a in attempts))
    start = lambda u, **kw: {"started": "t", "commit": "0" * 40, "from_update": u, **kw}
    trial("a", [start(0, threads=1), start(120, threads=2),
                {**start(120, threads=2), "finished": "t", "wall_s": 3600.0}])
    trial("b", None, resume="X/ckpt.pt")
    trial("c", [start(0), {**start(0), "finished": "t", "wall_s": 1.0}])
    trial("d", None)
    sw = {"resumed": {"d/seed0": 40}}
    assert pages.resumed_trials(out, sw) == {
        "a/seed0": "from update 120", "b/seed0": "from a checkpoint, update not recorded: config.json's args.resume",
        "d/seed0": "from update 40"}
    (line,) = [x for x in pages.attempt_lines(out) if x.startswith("| a/seed0 |")]
    assert "(updates 0-120, 1 thread), 0000000 (updates 120-end, 2 threads); 2 attempts" in line


def test_no_page_installs_smac3_for_the_starcraft_adapter():
    """`smac` on the package index is SMAC3 (a hyper-parameter optimiser): every install line of the
    StarCraft adapter is the oxwhirl repository's, as the adapter's own message (smac.SMAC_INSTALL)."""
    from worlds import smac
    pages_ = [ROOT / "README.md", *(ROOT / "docs").glob("*.md"), *(ROOT / "results").glob("**/*.md")]
    lines = [cmd for p in pages_ for cmd in re.findall(r"pip install [^`\n]*", p.read_text())]
    assert lines and all("smac" not in cmd.split() for cmd in lines), [c for c in lines if "smac" in c.split()]
    assert "git+https://github.com/oxwhirl/smac.git" in smac.SMAC_INSTALL
    assert "git+https://github.com/oxwhirl/smac.git" in (ROOT / "README.md").read_text()


def test_pyproject_lists_every_module_and_its_all_extra_is_requirements_txt():
    """pyproject.toml's modules are the top-level .py files and its packages the folders with an __init__.py,
    and the core dependencies with every extra
    (".[all]") are requirements.txt's packages, each pin of an extra the same pin."""
    import tomllib
    meta = tomllib.loads((ROOT / "pyproject.toml").read_text())
    assert sorted(meta["tool"]["setuptools"]["py-modules"]) == sorted(p.stem for p in ROOT.glob("*.py"))
    assert sorted(meta["tool"]["setuptools"]["packages"]) == sorted(p.parent.name for p in ROOT.glob("*/__init__.py"))
    name = lambda req: re.split(r"[=<>~\[ ]", req, maxsplit=1)[0].lower()
    reqs = [line.split("#")[0].strip() for line in (ROOT / "requirements.txt").read_text().splitlines()]
    reqs = {name(r): r for r in reqs if r}
    extras = meta["project"]["optional-dependencies"]
    assert extras["all"] == [f"stairs-former[{','.join(k for k in extras if k != 'all')}]"]
    every = meta["project"]["dependencies"] + [r for k, v in extras.items() if k != "all" for r in v]
    assert sorted(name(r) for r in every) == sorted(reqs)
    for r in (r for k, v in extras.items() if k != "all" for r in v):
        assert r == reqs[name(r)], r
