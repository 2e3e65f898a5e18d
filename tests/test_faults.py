"""Faults and bad input, one class at a time, as a new user meets them on the cn grid world (tiny
datasets): run folders are claimed whole and a resume writes into its own; files are written whole or
not at all; a non-finite loss stops the run after a checkpoint of the last finite state; every input is
checked before any work; corrupt or foreign files end in one line that names them; flags mean what they
say. (Kill-and-resume is tests/test_train.py's.)"""
import errno
import json
import os
import shutil

import h5py
import numpy as np
import pytest
import torch

import envs
import train
from training import checkpoint, learners
from worlds import datasets, files
from worlds.files import RunError

TINY = ["--task-set", "cn", "--quality", "expert", "--episodes", "12", "--eval-episodes", "3",
        "--batch-size", "4", "--eval-interval", "0", "--threads", "1"]


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    """cn expert datasets of 12 episodes (what TINY trains on), made once."""
    d = tmp_path_factory.mktemp("data")
    for name in envs.TASK_SETS["cn"].train:
        datasets.ensure_dataset(d, envs.get_task(name, "grid"), "expert", 12, progress=False)
    return d


def error_of(argv, capfd) -> str:
    """The one line train.main prints for bad input (exit status 2, no traceback)."""
    with pytest.raises(SystemExit) as e:
        train.main(argv)
    err = capfd.readouterr().err
    lines = err.strip().replace("\r", "\n").splitlines()                        # a progress bar may come first
    assert e.value.code == 2 and lines[-1].startswith("error: ") and err.count("error: ") == 1, err
    assert "Traceback" not in err, err
    return lines[-1]


def copy_data(data_dir, tmp_path):
    shutil.copytree(data_dir, tmp_path / "data")
    return tmp_path / "data", datasets.dataset_path(tmp_path / "data", "cn-2", "expert", "grid")


# ----------------------------------------------------------------------------------------------
# data lost


def test_two_runs_started_in_the_same_second_get_two_run_folders(tmp_path, data_dir, monkeypatch):
    monkeypatch.setattr(train.time, "strftime", lambda fmt, *a: "20260101-000000")   # the same second
    for steps in ("1", "2"):
        train.main([*TINY, "--steps", steps, "--data-dir", str(data_dir), "--out", str(tmp_path)])
    runs = sorted(p.name for p in tmp_path.iterdir())
    assert runs == ["cn-expert-stairs-20260101-000000", "cn-expert-stairs-20260101-000000-2"]
    steps = [json.loads((tmp_path / r / "seed0" / "config.json").read_text())["args"]["steps"] for r in runs]
    assert steps == [1, 2]                                                          # neither overwrote the other


def test_a_resume_writes_into_its_checkpoints_own_folder(tmp_path, data_dir):
    """A checkpoint moved to X/Y/ckpt.pt resumes into X/Y (its run's files beside it), never into X."""
    train.main([*TINY, "--steps", "1", "--save-interval", "1", "--data-dir", str(data_dir),
                "--out", str(tmp_path / "r")])
    (seed_dir,) = (tmp_path / "r").glob("*/seed0")
    moved = tmp_path / "X" / "Y"
    shutil.copytree(seed_dir, moved)
    train.main([*TINY, "--steps", "2", "--data-dir", str(data_dir), "--resume", str(moved / "ckpt.pt")])
    assert sorted(p.name for p in (tmp_path / "X").iterdir()) == ["Y"]
    assert (moved / "results.md").is_file() and (moved / "summary.json").is_file()
    assert torch.load(moved / "ckpt.pt", weights_only=True)["update"] == 2 * len(envs.TASK_SETS["cn"].train)


def test_a_failed_write_names_the_path_and_keeps_the_earlier_file(tmp_path):
    """A write the file system refuses half way (disk full) is one RunError naming the file; the file
    before is intact and no temporary file is left."""
    path = tmp_path / "results.md"
    files.atomic_write(path, "the earlier results\n")
    def half_then_full(tmp):
        tmp.write_text("half of the new")
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
    with pytest.raises(RunError, match=r"results\.md: cannot write it \(No space left on device\); "
                                       r"the file there before"):
        files.atomic_write_with(path, half_then_full)
    assert path.read_text() == "the earlier results\n" and sorted(p.name for p in tmp_path.iterdir()) == ["results.md"]


def test_pictures_are_written_whole_or_not_at_all(tmp_path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig = plt.figure()
    files.save_figure(fig, tmp_path / "a.png")
    assert (tmp_path / "a.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"                # the format from the name
    fig.savefig = lambda tmp, **kw: (open(tmp, "wb").write(b"\x89PNG"),
                                     (_ for _ in ()).throw(OSError(errno.ENOSPC, "full")))
    with pytest.raises(RunError, match="b.png: cannot write it"):
        files.save_figure(fig, tmp_path / "b.png")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.png"]
    plt.close(fig)


def test_a_killed_writes_temporary_file_is_removed_when_the_run_starts_again(tmp_path, data_dir):
    """A temporary file of a dead process (a checkpoint write killed by SIGKILL) goes; one of a live
    process stays (its write is under way)."""
    seed_dir = tmp_path / "run" / "seed0"
    seed_dir.mkdir(parents=True)
    dead = seed_dir / ".ckpt.pt.4194304.tmp.pt"                                       # above any pid in use
    alive = seed_dir / f".ckpt.pt.{os.getpid()}.tmp.pt"
    dead.write_bytes(b"half"), alive.write_bytes(b"half")
    args = train.parse_args([*TINY, "--steps", "1", "--data-dir", str(data_dir)])
    task_set, env = train.check_args(args)
    stores, props = train.load_task_data(args, env, task_set, torch.device("cpu"))
    train.start_run(args, 0, seed_dir, env, task_set, stores, props, None, torch.device("cpu"))
    assert not dead.exists() and alive.exists()


# ----------------------------------------------------------------------------------------------
# training on garbage


def test_a_non_finite_loss_stops_the_run_after_a_checkpoint_of_the_last_finite_state(tmp_path, data_dir, capfd,
                                                                                      monkeypatch):
    """Update 3 trains on a batch whose observations are NaN: the run stops with one line naming the
    update, its task and the loss term; ckpt.pt holds the state after update 2 (finite); no results."""
    real = learners.QLearner.update
    def update(self, batch, gen, k):
        if k == 2:
            batch = batch._replace(own=batch.own * float("nan"))
        return real(self, batch, gen, k)
    monkeypatch.setattr(learners.QLearner, "update", update)
    err = error_of([*TINY, "--steps", "3", "--save-interval", "100", "--data-dir", str(data_dir),
                    "--out", str(tmp_path)], capfd)
    (seed_dir,) = tmp_path.glob("*/seed0")
    ckpt = torch.load(seed_dir / "ckpt.pt", weights_only=True)
    assert "update 3 (task cn-" in err and "the loss term 'td' (nan) is not finite" in err and "update 2" in err
    assert ckpt["update"] == 2 and all(torch.isfinite(v).all() for v in ckpt["model"].values())
    assert not (seed_dir / "summary.json").exists() and not list(tmp_path.glob("*/results.md"))
    last = json.loads((seed_dir / "metrics.jsonl").read_text().splitlines()[-1])
    assert last["update"] == 3 and np.isnan(last["td"])                              # the failing record is kept


def test_a_dataset_with_non_finite_values_or_foreign_actions_is_refused_by_file_and_field(tmp_path, data_dir, capfd):
    data, path = copy_data(data_dir, tmp_path)
    with h5py.File(path, "r+") as f:
        obs = f["obs"][()]
        obs[1, 2, 0, 3] = np.nan
        f["obs"][...] = obs
    err = error_of([*TINY, "--steps", "1", "--data-dir", str(data), "--out", str(tmp_path / "r")], capfd)
    assert f"{path}: obs holds a non-finite value (nan) at index (1, 2, 0, 3)" in err
    with h5py.File(path, "r+") as f:
        obs[1, 2, 0, 3] = 0.0
        f["obs"][...] = obs
        actions = f["actions"][()]
        actions[0, 1, 1, 0] = 99
        f["actions"][...] = actions
    err = error_of([*TINY, "--steps", "1", "--data-dir", str(data), "--out", str(tmp_path / "r")], capfd)
    assert f"{path}: actions holds 99 at index (0, 1, 1, 0)" in err and "not an action of task cn-2" in err
    assert not (tmp_path / "r").exists() or not list((tmp_path / "r").glob("*/seed0/metrics.jsonl"))


@pytest.mark.parametrize("cfg, message", [
    ("lam=nan", "--cfg 'lam=nan': lam must be a finite number"),
    ("mixer_dim=0", "mixer_dim must be an integer >= 1, got 0"),
    ("mixer_heads=0", "mixer_heads must be an integer >= 1, got 0"),
    ("lr=-1", "lr must be a finite number > 0, got -1.0"),
    ("hypernet_dim=0", "hypernet_dim must be an integer >= 1, got 0"),
    ("d_own=3", "d_own is fixed by the task set's observations and actions"),
    ("entity_actions=false", "entity_actions is fixed by the task set"),
])
def test_a_config_value_that_cannot_train_is_refused_before_any_work(cfg, message, tmp_path, capfd):
    err = error_of([*TINY, "--steps", "1", "--cfg", cfg, "--data-dir", str(tmp_path / "d"),
                    "--out", str(tmp_path / "r")], capfd)
    assert message in err and not (tmp_path / "d").exists()


# ----------------------------------------------------------------------------------------------
# checks before any work


@pytest.mark.parametrize("flags, message", [
    (["--threads", "100000"], "--threads 100000: must be an integer in [0, "),
    (["--window", "10000000"], "--window 10000000: must be 0 (whole episodes) or a number of steps up to 100,000"),
    (["--episodes", "10000000"], "--episodes 10000000: must be an integer in [1, 1,000,000]"),
    (["--grad-clip", "inf"], "--grad-clip inf: must be a finite number > 0"),
    (["--seed", "0", "0"], "--seed 0 0: a seed is given twice"),
])
def test_values_that_exhaust_the_machine_or_repeat_are_refused(flags, message, tmp_path, capfd):
    err = error_of([*TINY, "--steps", "1", *flags, "--data-dir", str(tmp_path / "d"),
                    "--out", str(tmp_path / "r")], capfd)
    assert message in err and not list(tmp_path.iterdir())


def test_paths_are_checked_before_any_data_is_made(tmp_path, capfd):
    a_file = tmp_path / "file"
    a_file.write_text("x")
    for flags, message in ((["--out", str(a_file)], f"--out {a_file}: is a file, not a folder"),
                           (["--data-dir", str(a_file), "--out", str(tmp_path / "r")],
                            f"--data-dir {a_file}: is a file"),
                           (["--resume", str(tmp_path)],
                            f"--resume {tmp_path}: no such checkpoint file (it is a folder)")):
        err = error_of([*TINY, "--steps", "1", *([] if "--data-dir" in flags else ["--data-dir", str(tmp_path / "d")]),
                        *flags], capfd)
        assert message in err and not (tmp_path / "d").exists(), err


def test_a_resume_reads_its_checkpoint_first(tmp_path, data_dir, capfd):
    """The checkpoint's own flags are compared before any dataset is made (the default task set's
    would be generated otherwise), and a --steps below what the checkpoint has done is refused."""
    train.main([*TINY, "--steps", "2", "--save-interval", "1", "--data-dir", str(data_dir),
                "--out", str(tmp_path / "r")])
    (ckpt,) = (tmp_path / "r").glob("*/seed0/ckpt.pt")
    err = error_of(["--steps", "3", "--data-dir", str(tmp_path / "fresh"), "--resume", str(ckpt)], capfd)
    assert "the checkpoint was made with other flags (" in err and "task_set" in err and "--task-set cn" in err
    assert not (tmp_path / "fresh").exists()                                          # nothing generated
    err = error_of([*TINY, "--steps", "1", "--data-dir", str(data_dir), "--resume", str(ckpt)], capfd)
    assert ("--steps 1: the checkpoint has done 4 updates, more than the 2 of --steps 1; "
            "resume with --steps 2 or more") in err


def test_envs_command_line_checks_as_train_does(tmp_path, capsys):
    a_file = tmp_path / "file"
    a_file.write_text("x")
    for argv, message in ((["--episodes", "0"], "--episodes 0: must be an integer in [1, 1,000,000]"),
                          (["--seed", "-1"], "--seed -1: must be an integer in [0, 2**32 - 1]"),
                          (["--env", "smax"], "--env smax does not run cn"),
                          (["--data-dir", str(a_file)], "is a file, not a folder")):
        with pytest.raises(SystemExit) as e:
            envs.main(["--task-set", "cn", "--quality", "expert", "--data-dir", str(tmp_path / "d"), *argv])
        err = capsys.readouterr().err
        assert e.value.code == 2 and message in err and "Traceback" not in err, err


# ----------------------------------------------------------------------------------------------
# corrupt or foreign files


@pytest.mark.parametrize("damage", ["truncated", "empty", "no key", "a folder"])
def test_an_unreadable_dataset_is_one_line_naming_it_and_how_to_make_it_again(damage, tmp_path, data_dir, capfd):
    data, path = copy_data(data_dir, tmp_path)
    if damage == "truncated":
        path.write_bytes(path.read_bytes()[:4096])
    elif damage == "empty":
        path.write_bytes(b"")
    elif damage == "no key":
        with h5py.File(path, "r+") as f:
            del f["avail_actions"]
    else:
        path.unlink()
        path.mkdir()
    err = error_of([*TINY, "--steps", "1", "--data-dir", str(data), "--out", str(tmp_path / "r")], capfd)
    assert f"{path}: not a readable dataset (" in err and "delete it and make it again (python envs.py" in err, err
    if damage == "no key":
        assert "avail_actions" in err


def test_an_empty_incomplete_or_foreign_checkpoint_is_one_line(tmp_path, data_dir, capfd):
    train.main([*TINY, "--steps", "1", "--save-interval", "1", "--data-dir", str(data_dir),
                "--out", str(tmp_path / "r")])
    (ckpt,) = (tmp_path / "r").glob("*/seed0/ckpt.pt")
    state = torch.load(ckpt, weights_only=True)
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"")
    err = error_of([*TINY, "--steps", "2", "--data-dir", str(data_dir), "--resume", str(bad)], capfd)
    assert "not a checkpoint torch can read (the file is empty or cut short" in err
    torch.save({k: v for k, v in state.items() if k != "rng"}, bad)
    err = error_of([*TINY, "--steps", "2", "--data-dir", str(data_dir), "--resume", str(bad)], capfd)
    assert "not a complete stairs checkpoint (missing rng)" in err
    torch.save({**state, "args": {**state["args"], "colour": "red"}}, bad)
    err = error_of(["--eval-only", str(bad)], capfd)
    assert "its arguments hold colour, which this train.py does not have" in err


# ----------------------------------------------------------------------------------------------
# flags mean what they say


def test_episodes_other_than_a_cached_datasets_size_are_refused(tmp_path, data_dir, capfd):
    err = error_of([*TINY[:4], "--episodes", "100", *TINY[6:], "--steps", "1", "--data-dir", str(data_dir),
                    "--out", str(tmp_path)], capfd)
    assert "made with 12 episodes, but --episodes asks for 100; pass --episodes 12 to use it" in err


# ----------------------------------------------------------------------------------------------
# shipped weights (checkpoint.export_weights): tensors and JSON only, no pickle


def test_shipped_weights_evaluate_as_the_checkpoint_does_but_do_not_resume(tmp_path, data_dir, capfd):
    """A checkpoint's exported safetensors: --eval-only prints the same table, attention.load_agent gives
    the same network, the file holds no optimiser, RNG or target network, and a resume from it is one
    line naming why; a safetensors file without the weights' metadata is refused."""
    import safetensors

    from training import attention
    train.main([*TINY, "--steps", "1", "--data-dir", str(data_dir), "--out", str(tmp_path / "r")])
    (ckpt,) = (tmp_path / "r").glob("*/seed0/ckpt.pt")
    weights = tmp_path / "stairs-cn.safetensors"
    checkpoint.main(["export", str(ckpt), str(weights)])
    with safetensors.safe_open(str(weights), framework="pt") as f:
        assert {k.split(".", 1)[0] for k in f.keys()} == {"model", "mixer"}
    tables = []
    for path in (ckpt, weights):
        capfd.readouterr()
        train.main(["--eval-only", str(path), "--eval-episodes", "3"])
        tables.append(capfd.readouterr().out.split("\n", 2)[2])                      # past the title naming the file
    assert tables[0] == tables[1] and "| cn-5 |" in tables[0]
    a, _, _ = attention.load_agent(ckpt)
    b, args, env = attention.load_agent(weights)
    assert env == "grid" and args["task_set"] == "cn"
    assert all(torch.equal(x, y) for x, y in zip(a.state_dict().values(), b.state_dict().values()))
    err = error_of([*TINY, "--steps", "2", "--data-dir", str(data_dir), "--resume", str(weights)], capfd)
    assert "shipped weights, not a training checkpoint" in err and "do not resume" in err
    from safetensors.torch import save_file
    save_file({"x": torch.zeros(2)}, str(tmp_path / "other.safetensors"))
    err = error_of(["--eval-only", str(tmp_path / "other.safetensors")], capfd)
    assert "without the metadata of stairs weights" in err
