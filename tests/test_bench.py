"""tools/bench.py gpu, the prepared device run, in its small mode on the CPU: the whole command end to end
on the grid world's tiny datasets (and the real 3m file where ../shared has it), asserting on the
values of the JSON file it writes; and which rows `speed` makes for each method (the trainer's own
flag checks as the oracle)."""
import contextlib
import io
import json
import math
import subprocess
import sys

import numpy as np
import torch
from hypothesis import given
from hypothesis import strategies as st

import envs
import stairs
import train
from conftest import ODIS, ROOT
from tools import bench
from training import algorithms

ODIS_3M = ODIS / "3m" / "medium" / "part_0.h5"
SMALL = ["--device", "cpu", "--threads", "1", "--task-set", "cn", "--quality", "expert", "--episodes", "6",
         "--batch-size", "2", "--warmup", "0", "--updates", "1", "--reps", "2", "--check-updates", "2",
         "--train-updates", "2", "--eval-episodes", "1"]
TASK_3M = envs.get_task("3m", "smax")


def test_gpu_small_mode_on_the_cpu_writes_every_number(tmp_path):
    out = tmp_path / "res" / "gpu.json"
    run = subprocess.run([sys.executable, "-m", "tools.bench", "gpu", *SMALL, "--data-dir", str(tmp_path / "data"),
                          "--odis-3m", str(ODIS_3M), "--authors-code", str(tmp_path / "no-such-checkout"),
                          "--out", str(out)], capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert run.returncode == 0, run.stderr[-3000:]
    assert [p.name for p in out.parent.iterdir()] == ["gpu.json"]               # no temporary file left
    res = json.loads(out.read_text())
    assert res["complete"] is True and res["device_type"] == "cpu" and res["torch"] and res["git_commit"]
    assert res["cuda"] == torch.version.cuda                 # the build's CUDA version (None for a CPU wheel)
    assert (res["task_set"], res["batch_size"], res["reps"], res["updates"]) == ("cn", 2, 2, 1)

    cases = res["cases"]
    assert ([(c["batches"], c["config"], c["precision"]) for c in cases]
            == [*bench.gpu_cases("cn"), ("3m", "authors", "fp32")])
    for c in cases:
        if c["batches"] == "3m" and not ODIS_3M.is_file():
            assert str(ODIS_3M) in c["skipped"]
            continue
        if c["config"] == "authors":                             # no checkout there: said so, not timed
            assert "no-such-checkout" in c["skipped"] and "s_per_update" not in c
            continue
        reps = c["s_per_update_reps"]
        assert len(reps) == 2 and all(math.isfinite(t) and t > 0 for t in reps)
        assert c["s_per_update"] == np.median(reps)
        assert (math.isclose(c["updates_per_s"], 1 / c["s_per_update"])
                and math.isclose(c["ms_per_update"], 1e3 * c["s_per_update"]))
        assert c["peak_gpu_gib"] is None and c["resident_gpu_gib"] is None and c["gpu_busy"] is None   # CPU: none
    assert res["authors_code"] == {"checkout": str(tmp_path / "no-such-checkout"), "timed": False}

    chk = res["loss_check"]                                       # CPU against CPU: the same numbers exactly
    assert chk["updates"] == 2 and len(chk["cpu_losses"]) == len(chk["device_losses"]) == 2
    assert all(math.isfinite(x) and x > 0 for x in chk["cpu_losses"])
    assert chk["device_losses"] == chk["cpu_losses"] and chk["max_rel_diff"] == 0.0 and chk["match"] is True
    assert chk["cfg"] == ["p_drop=0.0"] and chk["rtol"] == bench.CHECK_RTOL

    tr = res["training"]
    assert tr["updates"] == 2 and tr["evaluations"] == 1          # 1 step x 2 training tasks
    assert 0 < tr["eval_s"] < tr["wall_s"] <= res["wall_s"] and tr["updates_per_s"] > 0
    assert set(tr["results"]) == set(envs.TASK_SETS["cn"].eval)
    assert all(0.0 <= r["win_rate"] <= 1.0 for r in tr["results"].values())

    ms, gib = res["goals"]
    paper = cases[0]
    assert (ms["value"] == paper["ms_per_update"] and ms["met"] == (paper["ms_per_update"] <= 40.0)
            and ms["limit"] == 40.0)
    assert gib["value"] is None and gib["met"] is None and gib["limit"] == 2.0    # no GPU memory on the CPU
    assert ms["applies"] is False and gib["applies"] is False    # cn on a CPU is no evidence for the goals
    assert "ms/update" in run.stdout and "match" in run.stdout


@given(st.lists(st.tuples(st.integers(0, 40), st.integers(1, 10)), max_size=12))
def test_union_length_counts_overlaps_once(pairs):
    """Oracle: the unit cells covered by integer intervals, counted one by one."""
    spans = sorted((float(s), float(s + n)) for s, n in pairs)
    cells = {x for s, n in pairs for x in range(s, s + n)}
    assert bench.union_length(spans) == len(cells)


def test_speed_leaves_out_the_rows_the_trainer_refuses_with_its_reason():
    """`speed`'s rows are the runs train.py takes: a baseline with the public code's options, --overlap
    or (HiSSD) bf16 has none, named by the trainer's own message; STAIRS takes all of them."""
    assert bench.refusal("stairs", "public", "bf16", True, TASK_3M) == ""
    assert bench.refusal("hissd", "paper", "fp32", False, TASK_3M) == ""
    assert "--public-code" in bench.refusal("odis", "public", "fp32", False, TASK_3M)
    assert "--overlap" in bench.refusal("bc-t", "paper", "fp32", True, TASK_3M)
    assert "--precision bf16" in bench.refusal("hissd", "paper", "bf16", False, TASK_3M)


def test_a_method_with_a_pretraining_stage_is_timed_in_both_stages():
    """`speed`'s stages are the learner's: odis pre-trains by default (pretrain_steps > 0), the others not."""
    for algo in (*stairs.ALGOS, *algorithms.BASELINES):
        cfg = algorithms.model_config(train.Args(algo=algo), TASK_3M)
        has_stage = getattr(cfg, "pretrain_steps", 0) > 0
        assert bench.stages(algo, TASK_3M) == (["pretrain", "train"] if has_stage else ["train"]), algo
    assert bench.stages("odis", TASK_3M) == ["pretrain", "train"]


@given(cpus=st.lists(st.one_of(st.none(), st.sampled_from(["AMD EPYC", "Intel(R) Xeon(R) Platinum"])),
                     min_size=1, max_size=5))
def test_the_speed_table_names_each_rows_cpu_and_says_where_it_was_not_recorded(cpus, tmp_path_factory):
    """Speeds of different CPU kinds are not comparable: each row of the table shows its own CPU, and
    a row saved before rows recorded it says "not recorded" (no guess from the other rows)."""
    base = {"batches": "3m", "algo": "stairs", "stage": "train", "config": "paper", "precision": "fp32", "threads": 1,
            "overlap": False, "s_per_update": 0.5, "gflop_per_update": 20.0, "matmul_peak_gflops": 100.0,
            "peak_rss_mb": 1024.0, "busy": False}
    rows = [base | ({"cpu": c} if c else {}) for c in cpus]
    path = tmp_path_factory.mktemp("bench") / "rows.json"
    path.write_text(json.dumps(rows))
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        bench.markdown([str(path)])
    header, rule, *lines = out.getvalue().splitlines()
    cells = [[c.strip() for c in line.strip("|").split("|")] for line in lines]
    column = [c.strip() for c in header.strip("|").split("|")].index("CPU")
    assert len(rule.split("|")) == len(header.split("|"))
    assert [c[column] for c in cells] == [c or "not recorded" for c in cpus]
