"""sweep.py as users meet it: a real CLI in a subprocess on a real local Ray, on cooperative
navigation with tiny datasets (2 algorithms x 2 seeds, 2 steps). The tables must equal the trial
files recomputed by hand; a second invocation runs nothing; a trial with a corrupt checkpoint is
retried, reported, and the others finish; a sweep killed with SIGKILL resumes from the trial's
last periodic checkpoint. One sweep runs on the local Ray sweep.py starts itself; the others join
one cluster held for the whole file (its address passed with --address, which also exercises the
code shipping of cluster mode)."""
import json
import os
import shutil
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import torch

import envs
import sweep
from conftest import ROOT
from test_train import BAD_NUMBERS
from training import checkpoint, report

TINY = ["--task-set", "cn", "--quality", "expert", "--episodes", "12", "--eval-episodes", "3",
        "--batch-size", "4", "--eval-interval", "0", "--threads", "1"]
CN = envs.TASK_SETS["cn"]
ALGOS = ["stairs", "updet-m"]


JOIN = dict(os.environ, RAY_AUTH_MODE="token")     # a driver joining a cluster with Ray's default token auth


def run_sweep(*argv, timeout=600):
    return subprocess.run([sys.executable, str(ROOT / "sweep.py"), *TINY, *argv], capture_output=True, text=True,
                          timeout=timeout, cwd=ROOT, env=JOIN if "--address" in argv else None)


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("data")


@pytest.fixture(scope="module")
def cluster():
    """A Ray cluster held by a child process for the whole file; yields its address."""
    holder = subprocess.Popen(
        [sys.executable, "-c", "import logging, sys, ray; ray.init(address='local', num_cpus=2, "
         "include_dashboard=False, logging_level=logging.WARNING, object_store_memory=100 * 2**20); "
         "print(ray.get_runtime_context().gcs_address, flush=True); sys.stdin.read()"],
        stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    address = holder.stdout.readline().strip()
    assert address, "the Ray cluster did not start"
    yield address
    holder.stdin.close()                                                           # ray.shutdown() at its exit
    holder.wait(timeout=60)


@pytest.fixture(scope="module")
def swept(tmp_path_factory, data_dir):
    """The tiny sweep on sweep.py's own local Ray: 2 algorithms x 2 seeds."""
    out = tmp_path_factory.mktemp("sweep")
    res = run_sweep("--algo", *ALGOS, "--seed", "0", "1", "--steps", "2", "--num-cpus", "2",
                    "--data-dir", str(data_dir), "--out", str(out))
    assert res.returncode == 0, res.stderr[-3000:]
    return out, res


def by_hand(out, algo, seeds):
    """mean / sample std over seeds per task and per group average, from each trial's summary.json."""
    results = [json.loads((out / f"cn-expert-{algo}" / f"seed{s}" / "summary.json").read_text())["results"]
               for s in seeds]
    unseen = [n for n in CN.eval if n not in CN.train]
    want = {}
    for n in CN.eval:
        vals = [r[n]["win_rate"] for r in results]
        want[n] = (np.mean(vals), np.std(vals, ddof=1))
    for label, names in (("source_avg", CN.train), ("unseen_avg", unseen), ("overall_avg", CN.eval)):
        per = [np.mean([r[n]["win_rate"] for n in names]) for r in results]
        want[label] = (np.mean(per), np.std(per, ddof=1))
    return want


def table(out):
    rows = json.loads((out / "cn" / "results.json").read_text())["rows"]
    return {(r["algo"], r["task"]): r for r in rows}


def test_tables_equal_the_trial_files_recomputed_by_hand(swept):
    out, res = swept
    rows = table(out)
    assert {a for a, _ in rows} == set(ALGOS)
    assert [t for a, t in rows if a == "stairs"] == ["cn-2", "cn-4", "cn-3", "cn-5", "source_avg", "unseen_avg",
                                                     "overall_avg"]
    for algo in ALGOS:
        per_config = {r["task"]: r
                      for r in json.loads((out / f"cn-expert-{algo}" / "results.json").read_text())["rows"]}
        for task, (mean, std) in by_hand(out, algo, [0, 1]).items():
            r = rows[(algo, task)]
            assert (r["win_rate_mean"], r["win_rate_std"], r["seeds"]) == pytest.approx((mean, std, 2)), (algo, task)
            assert per_config[task]["win_rate_mean"] == pytest.approx(mean)
        for s in (0, 1):
            ckpt = torch.load(out / f"cn-expert-{algo}" / f"seed{s}" / "ckpt.pt", weights_only=False)
            assert ckpt["update"] == 2 * 2 and ckpt["args"]["algo"] == algo and ckpt["args"]["seed"] == s
    behaviour = json.loads((out / "cn" / "behaviour-expert.json").read_text())["reference"]
    datasets = json.loads((out / "cn-expert-stairs" / "seed0" / "config.json").read_text())["datasets"]
    for n in CN.train:                                                              # source: the dataset's wins
        assert rows[("stairs", n)]["behaviour_win_rate"] == behaviour[n] == datasets[n]["win_rate"]
    assert all(0.0 <= behaviour[n] <= 1.0 for n in CN.eval)                          # unseen: a rollout
    md = (out / "cn" / "results.md").read_text()
    assert "| task | expert: stairs | expert: updet-m | expert: behaviour |" in md
    assert md in res.stdout
    assert (out / "cn" / "learning_curve.png").stat().st_size > 0
    assert (out / "cn" / "results.csv").read_text().count("\n") == len(rows) + 1


def test_report_rebuilds_the_tables_from_the_trial_files(swept, tmp_path):
    """Known win rates written into copies of the trial files give the table's exact cells; a
    trial without results shows as fewer seeds and is listed."""
    out = tmp_path / "copy"
    shutil.copytree(swept[0], out, ignore=shutil.ignore_patterns("*.pt", "*.png"))
    for s, wins in ((0, [0.25, 0.5, 1.0, 0.0]), (1, [0.75, 0.5, 0.0, 0.0])):
        path = out / "cn-expert-stairs" / f"seed{s}" / "summary.json"
        summary = json.loads(path.read_text())
        for n, w in zip(CN.eval, wins):                                             # cn-2, cn-3, cn-4, cn-5
            summary["results"][n]["win_rate"] = w
        path.write_text(json.dumps(summary))
    (out / "cn-expert-updet-m" / "seed1" / "summary.json").unlink()
    report.report(out)                                  # what a finished sweep prints (training/report.py)
    rows = table(out)
    assert ((rows[("stairs", "cn-2")]["win_rate_mean"], rows[("stairs", "cn-2")]["win_rate_std"])
            == pytest.approx((0.5, np.std([0.25, 0.75], ddof=1))))
    assert rows[("stairs", "source_avg")]["win_rate_mean"] == pytest.approx(np.mean([(0.25 + 1.0) / 2, 0.75 / 2]))
    assert rows[("stairs", "overall_avg")]["win_rate_mean"] == pytest.approx((1.75 / 4 + 1.25 / 4) / 2)
    assert rows[("updet-m", "cn-2")]["seeds"] == 1
    md = (out / "cn" / "results.md").read_text()
    assert "| cn-2 | 50.0 ± 35.4 |" in md and "(n=1)" in md                            # sample std of 25, 75
    assert "Trials without results: cn-expert-updet-m/seed1" in md
    assert by_hand(out, "stairs", [0, 1])["cn-3"] == (0.5, 0.0)


def test_a_second_invocation_runs_nothing(swept, data_dir, capsys):
    """In this process (nothing to run, so no Ray): the same command skips every finished trial."""
    out, _ = swept
    trial_files = sorted(out.glob("cn-expert-*/seed*/*"))
    before = {p: p.stat().st_mtime_ns for p in trial_files}
    sweep.main([*TINY, "--algo", *ALGOS, "--seed", "0", "1", "--steps", "2", "--data-dir", str(data_dir),
                "--out", str(out)])
    stdout = capsys.readouterr().out
    status = json.loads((out / "sweep.json").read_text())
    assert status["ran"] == [] and len(status["skipped"]) == 4
    assert "4 finished (skipped)" in stdout and "0 ran, 4 skipped" in stdout
    assert {p: p.stat().st_mtime_ns for p in sorted(out.glob("cn-expert-*/seed*/*"))} == before


def test_another_configuration_in_the_same_folder_is_refused(swept, data_dir):
    res = run_sweep("--algo", "stairs", "--seed", "0", "--steps", "2", "--batch-size", "8",
                    "--data-dir", str(data_dir), "--out", str(swept[0]))
    assert res.returncode == 2
    assert "was made with another configuration (differs in: batch_size)" in res.stderr


def test_a_failing_trial_is_reported_and_the_others_finish(swept, cluster, data_dir, tmp_path):
    """Two trials fail, each retried once, each reported with its own exception: one with a corrupt
    checkpoint to resume, one with a checkpoint of another configuration (train.py's RunError, raised
    in the worker); seed 3 of both algorithms finishes."""
    out = tmp_path / "sweep"
    shutil.copytree(swept[0], out)
    bad, foreign = out / "cn-expert-updet-m" / "seed2", out / "cn-expert-stairs" / "seed2"
    bad.mkdir()
    (bad / "ckpt.pt").write_bytes(b"not a checkpoint")                               # a corrupt checkpoint to resume
    foreign.mkdir()
    shutil.copy(out / "cn-expert-updet-m" / "seed0" / "ckpt.pt", foreign / "ckpt.pt")  # updet-m's, in a stairs trial
    res = run_sweep("--algo", *ALGOS, "--seed", "0", "1", "2", "3", "--steps", "2", "--address", cluster,
                    "--data-dir", str(data_dir), "--out", str(out))
    assert res.returncode == 1
    status = json.loads((out / "sweep.json").read_text())
    assert sorted(status["ran"]) == ["cn-expert-stairs/seed2", "cn-expert-stairs/seed3", "cn-expert-updet-m/seed2",
                                     "cn-expert-updet-m/seed3"]
    assert sorted(status["failed"]) == ["cn-expert-stairs/seed2", "cn-expert-updet-m/seed2"]
    assert "failed: cn-expert-updet-m/seed2" in res.stderr
    assert status["failed"]["cn-expert-updet-m/seed2"].startswith(f"RuntimeError: cannot resume from {bad / 'ckpt.pt'}")
    assert status["failed"]["cn-expert-stairs/seed2"].startswith("RunError: --resume ") and \
        "checkpoint was made with another configuration (differs in: " in status["failed"]["cn-expert-stairs/seed2"]
    for d in (bad, foreign):
        assert (d / "error.txt").read_text().strip() == status["failed"][f"{d.parent.name}/{d.name}"]
        assert (d / "trial.log").read_text().count("attempt in pid") == 2           # retried once
    assert (out / "cn-expert-stairs" / "seed3" / "summary.json").exists()
    rows = table(out)
    assert rows[("stairs", "cn-2")]["seeds"] == 3 and rows[("updet-m", "cn-2")]["seeds"] == 3
    assert "Trials without results: cn-expert-stairs/seed2 (" in (out / "cn" / "results.md").read_text()


def test_a_killed_sweep_resumes_from_the_last_checkpoint(cluster, data_dir, tmp_path):
    argv = ["--algo", "stairs", "--seed", "0", "--steps", "10", "--save-interval", "2", "--address", cluster,
            "--data-dir", str(data_dir), "--out", str(tmp_path)]
    trial = tmp_path / "cn-expert-stairs" / "seed0"
    driver = subprocess.Popen([sys.executable, str(ROOT / "sweep.py"), *TINY, *argv], cwd=ROOT, env=JOIN,
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 300
    while not (trial / "ckpt.pt").exists():
        assert driver.poll() is None and time.monotonic() < deadline, "no checkpoint before the sweep ended"
        time.sleep(0.05)
    driver.send_signal(signal.SIGKILL)
    driver.wait()
    worker = int((trial / "trial.log").read_text().split("attempt in pid ")[1].split()[0])
    while os.path.exists(f"/proc/{worker}") and time.monotonic() < deadline:        # Ray ends the dead driver's task
        time.sleep(0.2)
    assert not os.path.exists(f"/proc/{worker}")
    assert not (trial / "summary.json").exists()
    killed_at = torch.load(trial / "ckpt.pt", weights_only=False)["update"]
    assert 0 < killed_at < 20
    res = run_sweep(*argv)
    assert res.returncode == 0, res.stderr[-3000:]
    assert json.loads((tmp_path / "sweep.json").read_text())["resumed"] == {"cn-expert-stairs/seed0": killed_at}
    assert f"resuming from {trial / 'ckpt.pt'} at update {killed_at}" in (trial / "trial.log").read_text()
    assert torch.load(trial / "ckpt.pt", weights_only=False)["update"] == 20
    updates = [json.loads(line)["update"] for line in open(trial / "metrics.jsonl") if "\"loss\"" in line]
    assert updates == sorted(set(updates))                                           # no record twice
    assert json.loads((trial / "summary.json").read_text())["results"].keys() == set(CN.eval)
    attempts = [json.loads(line) for line in open(trial / "attempts.jsonl")]          # started, started, finished
    assert [a["from_update"] for a in attempts] == [0, killed_at, killed_at]
    assert "finished" not in attempts[1] and attempts[2]["wall_s"] > 0
    assert {a["commit"] for a in attempts} == {checkpoint.git_commit()}


@pytest.mark.parametrize("argv, message", [
    *[([flag, value], message) for flag, value, message in BAD_NUMBERS],
    (["--num-cpus", "0"], "--num-cpus 0: must be an integer >= 1"),
    (["--cpus-per-trial", "0"], "--cpus-per-trial 0: must be an integer >= 1"),
    (["--num-cpus", "2", "--cpus-per-trial", "3"], "--cpus-per-trial 3: must be between 1 and --num-cpus (2)"),
    (["--gpus-per-trial", "0"], "--gpus-per-trial 0.0: must be a number > 0 (0.5: two trials per GPU)"),
    (["--num-cpus", "2", "--cpus-per-trial", "1", "--threads", "2"],
     "--threads 2 exceeds --cpus-per-trial 1: trials would oversubscribe cores"),
])
def test_a_numeric_flag_out_of_range_is_refused_before_any_work(argv, message, capfd, tmp_path):
    """sweep.py checks its own numeric flags and every trainer flag before it writes anything or
    starts Ray; the one-line error names the flag and its valid range."""
    with pytest.raises(SystemExit) as e:
        sweep.main([*TINY, *argv, "--data-dir", str(tmp_path / "data"), "--out", str(tmp_path / "out")])
    assert e.value.code == 2
    assert capfd.readouterr().err == f"error: {message}\n"
    assert not list(tmp_path.iterdir())
