"""Smoke test of the HalfCheetah behaviour pipeline (tools/hc_behaviour.py) through its real
CLI in subprocesses: a few hundred TD3 steps, the medium checkpoint, trajectories recorded through
every source partition into dataset files. The real training (1M steps) is not run in tests."""
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

import envs
from tools import hc_behaviour
from worlds import mamujoco

ROOT = Path(__file__).resolve().parents[1]


def cli(*args):
    r = subprocess.run([sys.executable, "-m", "tools.hc_behaviour", *map(str, args)], cwd=ROOT, capture_output=True,
                       text=True, timeout=600)
    return r


def test_train_then_record_every_source_partition(tmp_path):
    """300 TD3 steps (100 random, 200 updates) write two evaluated checkpoints whose actors differ;
    `record` writes each source task's file from the same trajectories: identical states, rewards and
    robot actions in every partition, observations cut from the states, actions in [-1, 1]."""
    run = tmp_path / "td3"
    r = cli("train", "--out", run, "--steps", 300, "--start-steps", 100, "--eval-every", 150,
            "--eval-episodes", 1, "--episode-steps", 50)
    assert r.returncode == 0, r.stderr[-3000:]
    evals = json.loads((run / "evals.json").read_text())
    assert [e[0] for e in evals] == [150, 300] and all(np.isfinite(e[1]) for e in evals)
    a, b = (torch.load(run / e[2], weights_only=True) for e in evals)
    assert any(not torch.equal(a[k], b[k]) for k in a)                      # the actor was trained
    r = cli("record", "--policy", run, "--data-dir", tmp_path / "data", "--episodes", 2, "--episode-steps", 50)
    assert r.returncode == 0, r.stderr[-3000:]
    files = {n: envs.dataset_path(tmp_path / "data", n, "medium", "mamujoco")
             for n in envs.TASK_SETS["halfcheetah"].train}
    loaded = {n: envs.load_dataset(p, envs.get_task(n, "mamujoco")) for n, p in files.items()}
    first = loaded["hc-3-3"]
    assert first["state"].shape == (2, 51, 17) and envs.episode_lengths(first).tolist() == [50, 50]
    for n, d in loaded.items():
        task = envs.get_task(n, "mamujoco")
        np.testing.assert_array_equal(d["state"], first["state"])
        np.testing.assert_array_equal(d["reward"], first["reward"])
        np.testing.assert_allclose(d["obs"], task.local_obs(d["state"]), rtol=1e-6)
        assert np.abs(d["actions"]).max() <= 1.0
        robot = np.zeros((2, 51, 6), np.float32)                              # the joints' actions back in robot order
        for i, g in enumerate(task.groups):
            for k, j in enumerate(g):
                robot[..., mamujoco.HC_CHAIN.index(j)] = d["actions"][:, :, i, k]
        np.testing.assert_array_equal(task.local_actions(robot), d["actions"])
        assert envs.read_attrs(files[n])["partition"] == mamujoco.partition_tag(task)
        assert f"mean return {envs.dataset_properties(d)['return']:.1f}" in r.stdout
    assert "td3 ckpt_" in envs.read_attrs(files["hc-3-3"])["behaviour"]
    table = subprocess.run([sys.executable, "envs.py", "--task-set", "halfcheetah", "--data-dir", tmp_path / "data"],
                           cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert table.returncode == 0, table.stderr[-3000:]
    row = next(line for line in table.stdout.splitlines() if line.startswith("hc-3-3"))
    ret = envs.dataset_properties(loaded["hc-3-3"])["return"]
    assert row.split()[:4] == ["hc-3-3", "medium", "2", f"{ret:.2f}"] and "5043.32" in row   # the paper's beside
    missing = subprocess.run([sys.executable, "envs.py", "--task-set", "halfcheetah", "--data-dir", tmp_path / "none"],
                             cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert missing.returncode == 2 and "tools.hc_behaviour train" in missing.stderr


def test_medium_is_the_checkpoint_nearest_half_the_best(tmp_path):
    (tmp_path / "evals.json").write_text(json.dumps([[1, 100.0, "a.pt"], [2, 45.0, "b.pt"], [3, 70.0, "c.pt"],
                                                     [4, 20.0, "d.pt"]]))
    path, ret, best = hc_behaviour.medium_checkpoint(tmp_path)
    assert (path.name, ret, best) == ("b.pt", 45.0, 100.0)


def test_record_without_a_trained_policy_is_a_clear_error(tmp_path):
    r = cli("record", "--policy", tmp_path / "nothing")
    assert r.returncode == 2 and "evals.json" in r.stderr


def test_ensure_dataset_points_at_the_behaviour_pipeline(tmp_path):
    with pytest.raises(ValueError, match=r"tools\.hc_behaviour"):
        envs.ensure_dataset(tmp_path, envs.get_task("hc-3-3", "mamujoco"), "medium")
