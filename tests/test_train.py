"""The trainer as users meet it: the CLI end to end, exact resume (also after SIGTERM), deterministic
evaluation, the mixer a configuration builds, and the promised messages for bad input. Runs on
cooperative navigation (the grid world, numpy: no JIT compilation; one run in the MPE world) with
tiny datasets so the whole file stays around a minute."""
import dataclasses
import importlib.util
import json
import re
import shlex
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

import envs
import stairs
import train
from conftest import ROOT
from models import stairs_public, stairs_td3bc
from training import algorithms, checkpoint, learners
from worlds import datasets
from worlds.files import RunError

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
    # cn: grid
    assert datasets.load_dataset(data_dir / "grid" / "cn-4" / "expert" / "part_0.h5")["obs"].shape[2:] == (4, 16)
    assert all(0.0 <= r["win_rate_mean"] <= 1.0 and r["win_rate_std"] is None for r in rows)   # one seed: no spread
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
    ckpt = torch.load(seed_dir / "ckpt.pt", weights_only=True)
    assert {"model", "mixer", "target_model", "target_mixer", "optimizer",
            "config", "args", "update", "rng"} <= set(ckpt)
    assert ckpt["update"] == 2 * 2                                                  # 2 steps x 2 training tasks
    summary = json.loads((seed_dir / "summary.json").read_text())
    assert 0.0 <= summary["dormant_ratio"] <= 1.0


def test_cli_keeps_the_mpe_world(tmp_path, data_dir):
    """--env mpe: the cn set on mpe2's simple_spread, its own datasets (6N observations) and evaluation."""
    train.main([*TINY, "--env", "mpe", "--steps", "1", "--eval-episodes", "2", "--data-dir", str(data_dir),
                "--out", str(tmp_path)])
    assert datasets.load_dataset(data_dir / "mpe" / "cn-4" / "expert" / "part_0.h5")["obs"].shape[2:] == (4, 24)
    (run,) = tmp_path.iterdir()
    results = json.loads((run / "results.json").read_text())
    assert (results["args"]["env"] == "mpe"
            and [r["task"] for r in results["rows"]][:4] == ["cn-2", "cn-4", "cn-3", "cn-5"])


def final_params(run_root):
    (seed_dir,) = run_root.glob("*/seed0")
    ckpt = torch.load(seed_dir / "ckpt.pt", weights_only=True)
    return ckpt, seed_dir / "ckpt.pt"


# the entries a discrete checkpoint needs to resume: the learner's, then the run's
RESUMED = {"model", "mixer", "target_model", "target_mixer", "optimizer", "args", "config", "update", "order", "rng",
           "history"}


@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_resume_gives_the_same_parameters_as_an_uninterrupted_run(tmp_path, data_dir, precision):
    """Training 4 steps equals training 2 steps, stopping, and resuming to 4 (same seed), in both
    precisions; the resumed checkpoint (read with the safe loader) is cut down to the entries resuming
    reads and its arguments to those of a run saved before --window existed, so a checkpoint of that
    older layout resumes exactly too, as does its config record in the layout of before the public
    code's and TD3+BC's fields left StairsConfig (format 1, `checkpoint.FORMAT_1_FIELDS`). The 2-step parameters
    differ from the 4-step ones, so the comparison can fail."""
    common = [*TINY, "--data-dir", str(data_dir), "--save-interval", "1", "--precision", precision]
    train.main([*common, "--steps", "4", "--out", str(tmp_path / "a")])
    train.main([*common, "--steps", "2", "--out", str(tmp_path / "b")])
    half, path_b = final_params(tmp_path / "b")
    old = {k: v for k, v in torch.load(path_b, weights_only=True).items() if k in RESUMED}
    old["args"] = {k: v for k, v in old["args"].items() if k != "window"}
    old["config"] = {**checkpoint.FORMAT_1_FIELDS, **old["config"]}
    torch.save(old, path_b)
    train.main([*common, "--steps", "4", "--resume", str(path_b)])
    a, _ = final_params(tmp_path / "a")
    b, _ = final_params(tmp_path / "b")
    assert half["update"] == 4 and a["update"] == b["update"] == 8
    for key in ("model", "mixer", "target_model", "target_mixer"):
        for name, value in a[key].items():
            assert torch.equal(value, b[key][name]), (key, name)
    assert not all(torch.equal(v, half["model"][k]) for k, v in a["model"].items())   # 2 more steps trained them


def test_every_checkpoint_has_its_records_on_disk_and_a_resume_drops_the_later_ones(tmp_path, data_dir, monkeypatch):
    """A run killed without warning (SIGKILL, a lost machine) loses no record it checkpointed: when a
    checkpoint is written, metrics.jsonl on disk already holds every record up to it; and resuming
    from a checkpoint first drops the records after it and a line cut short (train.log_upto), so each
    update is logged once."""
    on_disk, save = [], train.Run.save
    def spy(run):
        records = [json.loads(line) for line in open(run.dir / "metrics.jsonl")]
        on_disk.append((run.update, [r["update"] for r in records if "eval" not in r]))   # the training records
        save(run)
    monkeypatch.setattr(train.Run, "save", spy)
    train.main([*TINY, "--steps", "30", "--save-interval", "10", "--data-dir", str(data_dir), "--out", str(tmp_path)])
    assert [u for u, _ in on_disk] == [20, 40, 60, 60]                              # 10 steps x 2 tasks; the end
    for update, records in on_disk[:3]:
        assert records == list(range(20, update + 1, 20)), (update, records)        # a training record every 20
    (seed_dir,) = tmp_path.glob("*/seed0")
    log = seed_dir / "metrics.jsonl"
    with open(log, "a") as f:
        f.write('{"update": 80, "los')                                             # torn by a kill
    train.log_upto(log, 40)
    assert [json.loads(line)["update"] for line in open(log)] == [20, 40]


def test_sigterm_checkpoints_and_the_printed_command_resumes_exactly(tmp_path, data_dir):
    """SIGTERM (kill, a SLURM time limit, Ray) is handled like Ctrl-C: the CLI, killed once its first
    checkpoint exists (at whatever update it has reached), stops after that update, saves, prints
    the command that resumes it and exits 143. That command run to S steps gives the parameters of
    an uninterrupted S-step run. Synchronisation is by polling for the checkpoint file only."""
    handlers = [signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)]
    common = [*TINY, "--data-dir", str(data_dir), "--save-interval", "1"]
    out_path, err_path = tmp_path / "stdout.txt", tmp_path / "stderr.txt"
    with open(out_path, "w") as out, open(err_path, "w") as err:
        proc = subprocess.Popen([sys.executable, str(ROOT / "train.py"), *common, "--steps", "100000",
                                 "--out", str(tmp_path / "a")], stdout=out, stderr=err, cwd=ROOT)
        try:
            deadline = time.monotonic() + 600
            while not list((tmp_path / "a").glob("*/seed0/ckpt.pt")):
                assert proc.poll() is None, f"exited early ({proc.returncode}): {err_path.read_text()[-3000:]}"
                assert time.monotonic() < deadline, "no checkpoint within 600 s"
                time.sleep(0.05)                                                   # polling interval
            proc.send_signal(signal.SIGTERM)
            returncode = proc.wait(timeout=600)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    stdout = out_path.read_text()
    assert returncode == 128 + signal.SIGTERM == 143, err_path.read_text()[-3000:]
    (ckpt_path,) = (tmp_path / "a").glob("*/seed0/ckpt.pt")
    m = re.search(r"SIGTERM at update (\d+)/200000: checkpoint saved to (\S+); resume with\n  (.+)\n", stdout)
    assert m, stdout[-3000:]
    assert m.group(2) == str(ckpt_path) and "stopping after this update" in err_path.read_text()
    update = torch.load(ckpt_path, weights_only=True)["update"]
    assert update == int(m.group(1)) >= 2
    argv = shlex.split(m.group(3))
    assert argv[:2] == ["python", "train.py"] and argv[-2:] == ["--resume", str(ckpt_path)]
    steps = update // 2 + 2                                                        # S: past the kill
    argv[argv.index("--steps") + 1] = str(steps)
    train.main(argv[2:])
    train.main([*common, "--steps", str(steps), "--out", str(tmp_path / "b")])
    a, _ = final_params(tmp_path / "a")
    b, _ = final_params(tmp_path / "b")
    assert a["update"] == b["update"] == 2 * steps
    for key in ("model", "mixer", "target_model", "target_mixer", "optimizer"):
        la, lb = flat(a[key]), flat(b[key])
        assert len(la) == len(lb) and all(torch.equal(x, y) if torch.is_tensor(x) else x == y
                                          for x, y in zip(la, lb)), key
    assert [signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)] == handlers  # in-process runs restore them


def flat(tree):
    """The leaves of a nested dict / list (a state_dict, an optimizer state)."""
    if isinstance(tree, dict):
        return [x for v in tree.values() for x in flat(v)]
    if isinstance(tree, (list, tuple)):
        return [x for v in tree for x in flat(v)]
    return [tree]


def test_public_code_builds_mt_qattn_and_cfg_switches_back():
    """Public-code option (f): --public-code trains with the mt_qattn mixer (online and target), and
    --cfg mixer=qatten switches back to the paper's Qatten."""
    task = envs.get_task("cn-2", "mpe")
    for extra, cls in (([], stairs_public.MTQattnMixer), (["--cfg", "mixer=qatten"], stairs.QattenMixer)):
        args = train.parse_args(["--task-set", "cn", "--public-code", *extra])
        nets = learners.QLearner(algorithms.model_config(args, task), learners.TrainingConfig.of(args),
                                 torch.device("cpu")).nets
        assert type(nets["mixer"]) is cls and type(nets["target_mixer"]) is cls


def test_evaluation_is_deterministic_for_a_seed():
    task = envs.get_task("cn-2", "mpe")
    cfg = stairs_public.build_config("stairs", **stairs.TaskSizes.of(task))
    torch.manual_seed(0)
    agent = stairs.StairsAgent(cfg)
    runs = [train.evaluate(agent, "mpe", ["cn-2", "cn-3"], 4, seed=s, device=torch.device("cpu")) for s in (3, 3, 4)]
    assert runs[0] == runs[1]
    assert runs[0] != runs[2]                                                      # another seed, other episodes


@pytest.mark.parametrize("argv, message", [
    (["--task-set", "marine"], "invalid choice: 'marine'"),
    (["--algo", "qmix"], "invalid choice: 'qmix'"),
    (["--precision", "fp16"], "invalid choice: 'fp16' (choose from 'fp32', 'bf16')"),
    (["--task-set", "cn", "--quality", "medium-replay"], "cn datasets come in expert, medium"),
    (["--task-set", "terran", "--quality", "expert"], "terran datasets come in medium, medium-replay"),
    (["--task-set", "cn", "--env", "smax"], "--env smax does not run cn: unknown smax task 'cn-2'; valid: 10m"),
    (["--cfg", "T_H"], "expected KEY=VALUE with KEY one of embed_dim"),
    (["--cfg", "T_H=zero"], "cannot read 'zero' as int"),
    (["--task-set", "cn", "--quality", "expert", "--cfg", "p_drop=1.5"], "p_drop must be in [0, 1)"),
    (["--task-set", "cn", "--quality", "expert", "--cfg", "mixer=qmix"], "mixer must be one of qatten, mt_qattn"),
    (["--device", "cuda"], "no CUDA device is available"),
    (["--eval-only", "/nonexistent/ckpt.pt"], "--eval-only /nonexistent/ckpt.pt: no such checkpoint file"),
    (["--task-set", "cn", "--quality", "expert", "--window", "-1"],
     "--window -1: must be 0 (whole episodes) or a number"),
])
def test_bad_input_names_the_problem(argv, message, capfd, data_dir):
    if "--device" in argv and torch.cuda.is_available():
        pytest.skip("this machine has CUDA")
    with pytest.raises(SystemExit) as e:
        train.main([*argv, "--data-dir", str(data_dir), "--steps", "1", "--episodes", "12"])
    assert e.value.code == 2
    assert message in capfd.readouterr().err


def test_a_checkpoint_of_format_1_reads_as_todays():
    """Format 1 (checkpoints without "format", some written when StairsConfig held every model's fields):
    the public code's and TD3+BC's fields at the value every record of the other model had are dropped,
    at another value the record is refused, naming the field; a record of today's format that holds one
    is refused, as is a newer format; a field the record lacks takes its default."""
    F1 = checkpoint.FORMAT_1_FIELDS
    migrate = lambda config, kind, **kw: checkpoint.migrate({"config": config, **kw}, kind)
    pub = dataclasses.asdict(stairs_public.build_config(d_own=3, d_oa=4, d_en=5, n_base_actions=4))
    assert migrate({**F1, **pub}, stairs_public.PublicConfig) == {"format": checkpoint.FORMAT, "config": pub}
    td = dataclasses.asdict(stairs_td3bc.make_td3bc_config(d_state_ally=3, d_state_en=2))
    assert migrate({**F1, **td}, stairs_td3bc.TD3BCConfig)["config"] == td
    with pytest.raises(RunError, match=r"alpha=3\.0, which PublicConfig does not have"):
        migrate({**F1, **pub, "alpha": 3.0}, stairs_public.PublicConfig)
    with pytest.raises(RunError, match=r"alpha=2\.5, .*target_interval=80, which PublicConfig"):
        migrate({**F1, **pub}, stairs_public.PublicConfig, format=checkpoint.FORMAT)
    with pytest.raises(RunError, match=rf"format {checkpoint.FORMAT + 1}, newer than this code's {checkpoint.FORMAT}"):
        migrate(pub, stairs_public.PublicConfig, format=checkpoint.FORMAT + 1)
    assert migrate({k: v for k, v in pub.items() if k != "double_q"}, stairs_public.PublicConfig)["config"] == pub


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
    assert "made with other flags (algo)" in err and "--algo" not in err.split("resume it with")[1]


@pytest.fixture(scope="module")
def cn_store(data_dir):
    args = train.Args(task_set="cn", quality="expert", episodes=12, data_dir=str(data_dir))
    stores, _ = train.load_task_data(args, "grid", envs.TASK_SETS["cn"], torch.device("cpu"))
    return stores["cn-4"]


@given(window=st.integers(1, 30), period=st.integers(1, 8), seed=st.integers(0, 2**16))
def test_a_window_batch_is_its_slice_of_the_whole_episode_batch(cn_store, window, period, seed):
    """--window: each episode's window starts at a multiple of T_H inside the episode and holds its next
    min(window, len - offset) transitions and the bootstrap slot after them, every field equal to the
    whole-episode batch's at the same steps; the rest is padding, as in any batch."""
    rng = np.random.default_rng(seed)
    ep = rng.choice(len(cn_store), 4, replace=False)
    offset = cn_store.windows(ep, window, period, rng)
    full, win = cn_store.batch(ep), cn_store.batch(ep, offset, window)
    lens = cn_store.len[ep]
    assert (offset % period == 0).all() and (offset >= 0).all() and (offset < lens).all()
    w_lens = np.minimum(window, lens - offset)
    assert win.filled.sum(1).tolist() == w_lens.tolist() and win.filled.shape[1] == w_lens.max() + 1
    for b in range(len(ep)):
        o, n = int(offset[b]), int(w_lens[b])
        for name in ("own", "oa", "en", "state_ally", "state_en", "avail"):         # the n steps and the bootstrap slot
            assert torch.equal(getattr(win, name)[b, :n + 1], getattr(full, name)[b, o:o + n + 1]), (name, b)
        for name in ("actions", "reward", "terminated"):                            # the n transitions
            assert torch.equal(getattr(win, name)[b, :n], getattr(full, name)[b, o:o + n]), (name, b)
        assert not win.actions[b, n:].any() and not win.reward[b, n:].any()         # the bootstrap slot is no step


def test_window_offsets_are_uniform_over_the_multiples_of_T_H(cn_store):
    ep = np.zeros(20_000, np.int64)                                               # one episode, many draws
    n = int(cn_store.len[0])
    offsets = cn_store.windows(ep, 1, 3, np.random.default_rng(0))
    starts, counts = np.unique(offsets, return_counts=True)
    assert starts.tolist() == list(range(0, n, 3))
    assert counts.min() > 0.8 * counts.mean()
    with pytest.raises(ValueError, match="window and period must be positive"):
        cn_store.windows(ep, 0, 3, np.random.default_rng(0))
    with pytest.raises(ValueError, match="offset must be"):
        cn_store.batch(ep[:2], np.array([0, n]), 4)


def test_window_trains_on_windows_and_old_runs_still_resume(tmp_path, data_dir, monkeypatch):
    """--window 3: every update's batch is at most 3 steps (+ the bootstrap slot) long; without it the
    whole episodes. A checkpoint's arguments saved before the option existed compare as window 0."""
    seen = []
    real = learners.QLearner.update
    monkeypatch.setattr(learners.QLearner, "update",
                        lambda self, batch, *a: (seen.append(batch.filled.shape[1]), real(self, batch, *a))[1])
    train.main([*TINY, "--steps", "2", "--window", "3", "--data-dir", str(data_dir), "--out", str(tmp_path / "w")])
    assert len(seen) == 4 and max(seen) <= 4
    seen.clear()
    train.main([*TINY, "--steps", "2", "--data-dir", str(data_dir), "--out", str(tmp_path / "e")])
    assert max(seen) > 4                                                          # whole episodes are longer
    args = dataclasses.asdict(train.Args())
    old = {k: v for k, v in args.items() if k != "window"}
    assert train.comparable(old) == train.comparable(args) != train.comparable({**args, "window": 3})


def test_a_run_resumes_under_other_speed_flags_but_not_other_training_flags():
    """--threads and --overlap change only the speed (the overlapped target pass is bit-identical:
    tests/test_stairs_loss.py), so a checkpoint resumes under other values; --window changes the training."""
    args = dataclasses.asdict(train.Args())
    assert train.comparable({**args, "overlap": True, "threads": 2}) == train.comparable(args)
    assert train.differing(train.comparable(args),
                           train.comparable({**args, "overlap": True, "window": 3})) == ["window"]


# a bad value of every numeric flag (train.LIMITS) and the message naming the flag and its valid range
BAD_NUMBERS = [
    ("--seed", "-3", "--seed -3: must be an integer in [0, 2**32 - 1]"),
    ("--seed", str(2**32), f"--seed {2**32}: must be an integer in [0, 2**32 - 1]"),
    ("--steps", "-5", "--steps -5: must be an integer in [1, 100,000,000]"),
    ("--steps", "0", "--steps 0: must be an integer in [1, 100,000,000]"),
    ("--episodes", "0", "--episodes 0: must be an integer in [1, 1,000,000]"),
    ("--batch-size", "0", "--batch-size 0: must be an integer in [1, 100,000]"),
    ("--target-interval", "0", "--target-interval 0: must be an integer >= 1"),
    ("--eval-episodes", "0", "--eval-episodes 0: must be an integer in [1, 100,000]"),
    ("--save-interval", "0", "--save-interval 0: must be an integer >= 1"),
    ("--window", "-1", "--window -1: must be 0 (whole episodes) or a number of steps up to 100,000"),
    ("--eval-interval", "-1", "--eval-interval -1: must be an integer >= 0 (0: evaluate at the end only)"),
    ("--threads", "-1",
     f"--threads -1: must be an integer in [0, {train.CORES}] (0: all cores; this machine has {train.CORES})"),
    ("--grad-clip", "0", "--grad-clip 0.0: must be a finite number > 0"),
    ("--grad-clip", "nan", "--grad-clip nan: must be a finite number > 0"),
]


def test_every_numeric_argument_has_a_limit_and_a_bad_value_here():
    numeric = {f.name for f in dataclasses.fields(train.Args) if f.type in ("int", "float")} | {"seed"}
    assert set(train.LIMITS) == numeric
    assert {flag[2:].replace("-", "_") for flag, _, _ in BAD_NUMBERS} == numeric


@pytest.mark.parametrize("flag, value, message", BAD_NUMBERS)
def test_a_numeric_argument_out_of_range_is_refused_before_any_work(flag, value, message, capfd, tmp_path):
    """The one-line error names the flag and its valid range, and nothing was written: no dataset,
    no run directory (the checks come before any work), also for --eval-only."""
    for extra in ([], ["--eval-only", str(tmp_path / "ckpt.pt")]):
        with pytest.raises(SystemExit) as e:
            train.main([*TINY, flag, value, "--data-dir", str(tmp_path / "data"),
                        "--out", str(tmp_path / "runs"), *extra])
        assert e.value.code == 2
        assert capfd.readouterr().err == f"error: {message}\n"
        assert not list(tmp_path.iterdir())


def test_a_checkpoint_carrying_a_pickled_object_is_refused_unopened(tmp_path, capfd):
    """A checkpoint is read with torch's safe loader: one whose pickle would call a function when
    opened (here: write a file) is refused with a message saying why, and the function never runs."""
    marker = tmp_path / "ran"

    class Payload:
        def __reduce__(self):
            return (marker.write_text, ("opened",))

    ckpt = tmp_path / "ckpt.pt"
    torch.save({"model": {}, "mixer": {}, "config": {}, "args": {}, "payload": Payload()}, ckpt)
    with pytest.raises(SystemExit) as e:
        train.main(["--eval-only", str(ckpt)])
    err = capfd.readouterr().err
    assert (e.value.code == 2 and err.startswith(f"error: {ckpt}: refused: it holds a pickled object")
            and "could run code" in err)
    assert not marker.exists()
    assert torch.load(ckpt, weights_only=False) and marker.read_text() == "opened"   # the unsafe loader would run it


@pytest.mark.skipif(importlib.util.find_spec("smac") is not None, reason="needs a machine without SMAC installed")
def test_a_missing_simulator_is_one_line_without_a_traceback(tmp_path):
    r = subprocess.run([sys.executable, str(ROOT / "train.py"), "--task-set", "marine_easy", "--env", "smac",
                        "--data-dir", str(tmp_path), "--out", str(tmp_path)], capture_output=True, text=True,
                       timeout=300, cwd=ROOT)
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr[-3000:]
    (line,) = [ln for ln in r.stderr.splitlines() if ln.startswith("error: ")]
    assert "the SMAC adapter needs the real StarCraft II" in line and "env='smax'" in line


def test_a_run_writes_its_records_and_evaluations_as_tensorboard_events(tmp_path, data_dir):
    """RUN/seed0/tensorboard holds every training record of metrics.jsonl (loss terms, gradient norm,
    speed) at its update, every evaluation per task and its source / unseen averages, and the
    configuration; --no-tensorboard writes none."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
    train.main([*TINY[:-4], "--eval-interval", "1", "--threads", "1", "--steps", "2", "--data-dir", str(data_dir),
                "--out", str(tmp_path / "on")])
    (seed_dir,) = (tmp_path / "on").glob("*/seed0")
    board = EventAccumulator(str(seed_dir / "tensorboard"))
    board.Reload()
    records = [json.loads(line) for line in (seed_dir / "metrics.jsonl").read_text().splitlines()]
    train_recs, evals = [r for r in records if "eval" not in r], [r for r in records if "eval" in r]
    assert train_recs and len(evals) == 2
    for key in ("loss", "td", "grad_norm", "updates_per_s"):
        got = [(e.step, e.value) for e in board.Scalars(f"train/{key}")]
        assert got == [(r["update"], pytest.approx(r[key])) for r in train_recs], key
    for name in envs.TASK_SETS["cn"].eval:
        got = [(e.step, e.value) for e in board.Scalars(f"eval/win_rate/{name}")]
        assert got == [(r["update"], pytest.approx(100 * r["eval"][name]["win_rate"])) for r in evals], name
    src = [100 * np.mean([r["eval"][n]["win_rate"] for n in envs.TASK_SETS["cn"].train]) for r in evals]
    assert [e.value for e in board.Scalars("eval/win_rate/source_avg")] == pytest.approx(src)
    assert "config" in board.Tags()["tensors"] or "config/text_summary" in board.Tags()["tensors"]
    train.main([*TINY, "--steps", "1", "--no-tensorboard", "--data-dir", str(data_dir), "--out", str(tmp_path / "off")])
    (seed_dir,) = (tmp_path / "off").glob("*/seed0")
    assert not (seed_dir / "tensorboard").exists()
