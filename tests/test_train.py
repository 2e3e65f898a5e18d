"""The trainer as users meet it: the CLI end to end, exact resume, deterministic evaluation, and
the promised messages for bad input. Runs on cooperative navigation (the grid world, numpy: no
JIT compilation; one run in the MPE world) with tiny datasets so the whole file stays well under a minute."""
import json
import subprocess
import sys

import numpy as np
import pytest
import torch

import envs
import stairs
import train
from conftest import ROOT

TINY = ["--task-set", "cn", "--quality", "expert", "--episodes", "12", "--eval-episodes", "3",
        "--batch-size", "4", "--eval-interval", "0", "--threads", "1"]


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("data")


def test_cli_smoke_run_prints_the_paper_table(tmp_path, data_dir):
    """`python train.py` on a tiny budget: a table with every task of the set and sane values, and
    every artefact of the run directory."""
    out = subprocess.run([sys.executable, str(ROOT / "train.py"), *TINY, "--steps", "2", "--data-dir", str(data_dir),
                          "--out", str(tmp_path)], capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert out.returncode == 0, out.stderr[-3000:]
    (run,) = tmp_path.iterdir()
    rows = json.loads((run / "results.json").read_text())["rows"]
    tasks = [r["task"] for r in rows]
    assert tasks == ["cn-2", "cn-4", "cn-3", "cn-5", "source_avg", "unseen_avg", "overall_avg"]
    assert envs.load_dataset(data_dir / "grid" / "cn-4" / "expert" / "part_0.h5")["obs"].shape[2:] == (4, 16)  # cn: grid
    assert all(0.0 <= r["win_rate_mean"] <= 1.0 and r["win_rate_std"] == 0.0 for r in rows)
    by = {r["task"]: r["win_rate_mean"] for r in rows}
    assert by["overall_avg"] == pytest.approx(np.mean([by[t] for t in ("cn-2", "cn-3", "cn-4", "cn-5")]))
    assert rows[0]["behaviour_win_rate"] is not None and 0.0 <= rows[0]["behaviour_win_rate"] <= 1.0
    for t in ("cn-2", "cn-3", "cn-4", "cn-5"):
        assert f"| {t} |" in out.stdout
    seed_dir = run / "seed0"
    for f in ("config.json", "metrics.jsonl", "ckpt.pt", "learning_curve.png", "attention.png", "summary.json"):
        assert (seed_dir / f).stat().st_size > 0, f
    for f in ("results.md", "results.csv"):
        assert (run / f).stat().st_size > 0
    ckpt = torch.load(seed_dir / "ckpt.pt", weights_only=False)
    assert {"model", "mixer", "target_model", "target_mixer", "optimizer", "config", "args", "update", "rng"} <= set(ckpt)
    assert ckpt["update"] == 2 * 2                                                  # 2 steps x 2 training tasks
    summary = json.loads((seed_dir / "summary.json").read_text())
    assert 0.0 <= summary["dormant_ratio"] <= 1.0


def test_cli_keeps_the_mpe_world(tmp_path, data_dir):
    """--env mpe: the cn set on mpe2's simple_spread, its own datasets (6N observations) and evaluation."""
    train.main([*TINY, "--env", "mpe", "--steps", "1", "--eval-episodes", "2", "--data-dir", str(data_dir),
                "--out", str(tmp_path)])
    assert envs.load_dataset(data_dir / "mpe" / "cn-4" / "expert" / "part_0.h5")["obs"].shape[2:] == (4, 24)
    (run,) = tmp_path.iterdir()
    results = json.loads((run / "results.json").read_text())
    assert results["args"]["env"] == "mpe" and [r["task"] for r in results["rows"]][:4] == ["cn-2", "cn-4", "cn-3", "cn-5"]


def final_params(run_root):
    (seed_dir,) = run_root.glob("*/seed0")
    ckpt = torch.load(seed_dir / "ckpt.pt", weights_only=False)
    return ckpt, seed_dir / "ckpt.pt"


def test_resume_gives_the_same_parameters_as_an_uninterrupted_run(tmp_path, data_dir):
    """Training 4 steps equals training 2 steps, stopping, and resuming to 4 (same seed)."""
    common = [*TINY, "--data-dir", str(data_dir), "--save-interval", "1"]
    train.main([*common, "--steps", "4", "--out", str(tmp_path / "a")])
    train.main([*common, "--steps", "2", "--out", str(tmp_path / "b")])
    _, path_b = final_params(tmp_path / "b")
    train.main([*common, "--steps", "4", "--resume", str(path_b)])
    a, _ = final_params(tmp_path / "a")
    b, _ = final_params(tmp_path / "b")
    assert a["update"] == b["update"] == 8
    for key in ("model", "mixer", "target_model", "target_mixer"):
        for name, value in a[key].items():
            assert torch.equal(value, b[key][name]), (key, name)
    different = {k: v + 1 if k.endswith("weight") else v for k, v in a["model"].items()}
    assert not all(torch.equal(v, different[k]) for k, v in a["model"].items())   # the comparison can fail


def test_evaluation_is_deterministic_for_a_seed():
    task = envs.get_task("cn-2", "mpe")
    cfg = stairs.make_config("stairs", **train.task_sizes(task))
    torch.manual_seed(0)
    agent = stairs.StairsAgent(cfg)
    runs = [train.evaluate(agent, "mpe", ["cn-2", "cn-3"], 4, seed=s, device=torch.device("cpu")) for s in (3, 3, 4)]
    assert runs[0] == runs[1]
    assert runs[0] != runs[2]                                                      # another seed, other episodes


@pytest.mark.parametrize("argv, message", [
    (["--task-set", "marine"], "invalid choice: 'marine'"),
    (["--algo", "qmix"], "invalid choice: 'qmix'"),
    (["--task-set", "cn", "--quality", "medium-replay"], "cn datasets come in expert, medium"),
    (["--task-set", "cn", "--env", "smax"], "--env smax does not run cn: unknown smax task 'cn-2'; valid: 10m"),
    (["--cfg", "T_H"], "expected KEY=VALUE with KEY one of d_own"),
    (["--cfg", "T_H=zero"], "cannot read 'zero' as int"),
    (["--task-set", "cn", "--quality", "expert", "--cfg", "p_drop=1.5"], "p_drop must be in [0, 1)"),
    (["--device", "cuda"], "no CUDA device is available"),
    (["--eval-only", "/nonexistent/ckpt.pt"], "does not exist"),
])
def test_bad_input_names_the_problem(argv, message, capfd, data_dir):
    if "--device" in argv and torch.cuda.is_available():
        pytest.skip("this machine has CUDA")
    with pytest.raises(SystemExit) as e:
        train.main([*argv, "--data-dir", str(data_dir), "--steps", "1", "--episodes", "12"])
    assert e.value.code == 2
    assert message in capfd.readouterr().err


def test_unwritable_data_dir_and_foreign_checkpoint(tmp_path, capfd, data_dir):
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    with pytest.raises(SystemExit):
        train.main([*TINY, "--steps", "1", "--data-dir", str(blocker / "data"), "--out", str(tmp_path)])
    assert "cannot write there" in capfd.readouterr().err
    train.main([*TINY, "--steps", "1", "--data-dir", str(data_dir), "--out", str(tmp_path / "r")])
    _, ckpt = final_params(tmp_path / "r")
    with pytest.raises(SystemExit):
        train.main([*TINY, "--steps", "2", "--data-dir", str(data_dir), "--algo", "updet-m", "--resume", str(ckpt)])
    err = capfd.readouterr().err
    assert "another configuration" in err and "algo" in err
