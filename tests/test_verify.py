"""tools/verify.py, the reproduction check of a trial: a trial replayed by the code that trained it, on its
data, is identical record by record; a logged value one ulp off, or datasets with other properties,
are found and named (exit status 1); a folder that is not a trial, or arguments this checkout does not
know, are refused with one line (exit status 2)."""
import json
import math
import shutil

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import train
from test_train import TINY
from tools import verify


@pytest.fixture(scope="module")
def trial(tmp_path_factory):
    """A tiny cn trial of 4 updates (2 steps of its 2 training tasks): one record, at its last update."""
    root = tmp_path_factory.mktemp("verify")
    train.main([*TINY, "--data-dir", str(root / "data"), "--steps", "2", "--out", str(root / "runs")])
    (seed_dir,) = (root / "runs").glob("*/seed0")
    return seed_dir, root / "data"


def copy_of(trial, tmp_path):
    shutil.copytree(trial, tmp_path / "seed0", ignore=shutil.ignore_patterns("*.pt", "*.png"))
    return tmp_path / "seed0"


def test_the_code_that_trained_a_trial_reproduces_it(trial, capsys):
    seed_dir, data = trial
    assert verify.main([str(seed_dir), "--updates", "4", "--data-dir", str(data)]) == 0
    out = capsys.readouterr().out
    assert "trained at no recorded commit (no attempts.jsonl); replayed at " in out
    assert "datasets (" in out and "the properties the trial recorded" in out
    assert [line for line in out.splitlines() if line.startswith("update")] == [
        f"update     4 ({json.loads(line)['task']}): identical"
        for line in (seed_dir / "metrics.jsonl").read_text().splitlines() if '"loss"' in line]
    assert out.endswith("reproduced: yes\n")


def test_a_record_one_ulp_off_is_named(trial, tmp_path, capsys):
    seed_dir, data = trial
    copy = copy_of(seed_dir, tmp_path)
    records = [json.loads(line) for line in (copy / "metrics.jsonl").read_text().splitlines()]
    (rec,) = [r for r in records if "loss" in r]
    true_loss, rec["loss"] = rec["loss"], math.nextafter(rec["loss"], math.inf)
    (copy / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in records))
    assert verify.main([str(copy), "--updates", "4", "--data-dir", str(data)]) == 1
    out = capsys.readouterr().out
    rel = (rec["loss"] - true_loss) / rec["loss"]
    assert (f"update     4 ({rec['task']}): differs in loss (replayed {true_loss}, recorded {rec['loss']}); "
            f"largest relative difference {rel:.1e}\n") in out
    assert out.endswith(f"largest relative difference: {rel:.1e} (loss at update 4)\nreproduced: no\n")


numbers = st.floats(-1e6, 1e6, allow_nan=False) | st.integers(-10**6, 10**6)


@settings(deadline=None)
@given(st.dictionaries(st.sampled_from(["loss", "td", "reg", "task"]), st.tuples(numbers | st.text(max_size=3),
                                                                                  numbers | st.text(max_size=3))))
def test_the_largest_relative_difference_is_the_slow_one_over_the_differing_keys(diff):
    """largest's value is the maximum over the keys of |a - b| / max(|a|, |b|), 0 for equal values and
    infinite for a non-number (a task name) that differs; no differing key: (0, "")."""
    def slow(a, b):
        if a == b:
            return 0.0
        if isinstance(a, str) or isinstance(b, str):
            return math.inf
        return abs(a - b) / max(abs(a), abs(b))
    rel, key = verify.largest(diff)
    want = [slow(a, b) for a, b in diff.values()]
    assert rel == max(want, default=0.0)
    assert (key == "") if not diff else (slow(*diff[key]) == rel)
    assert all(verify.relative_difference(b, a) == verify.relative_difference(a, b) for a, b in diff.values())


def test_datasets_with_other_properties_are_named(trial, tmp_path, capsys):
    seed_dir, data = trial
    copy = copy_of(seed_dir, tmp_path)
    config = json.loads((copy / "config.json").read_text())
    name = next(iter(config["datasets"]))
    config["datasets"][name]["return"] += 0.001
    (copy / "config.json").write_text(json.dumps(config))
    (copy / "attempts.jsonl").write_text("".join(json.dumps({"commit": c * 40, "from_update": u}) + "\n"
                                                 for c, u in (("a", 0), ("a", 2), ("b", 2))))  # as sweep.py writes it
    assert verify.main([str(copy), "--updates", "4", "--data-dir", str(data)]) == 1
    out = capsys.readouterr().out
    assert "trained at commit aaaaaaa, bbbbbbb; replayed at " in out
    assert "DIFFERENT properties" in out and f"\n  {name}: recorded {config['datasets'][name]}\n" in out
    assert ": identical" in out and out.endswith("reproduced: no\n")    # same training, other data record


def test_the_replay_stops_at_the_first_evaluation(trial, capsys):
    seed_dir, data = trial
    assert verify.main([str(seed_dir), "--updates", "1000", "--data-dir", str(data)]) == 0
    assert "replaying 4 updates, not 1000: the trial evaluated after update 4" in capsys.readouterr().out


@pytest.mark.parametrize("case, message", [
    ("no_config", "no config.json; a trial folder holds config.json and metrics.jsonl"),
    ("unknown_arg", "its arguments no_such_flag are not options of this checkout's train.py"),
    ("updates_0", "--updates 0: must be an integer >= 1"),
])
def test_what_cannot_be_replayed_is_one_line(trial, tmp_path, capfd, case, message):
    seed_dir, data = trial
    copy = copy_of(seed_dir, tmp_path)
    updates = "0" if case == "updates_0" else "4"
    if case == "no_config":
        (copy / "config.json").unlink()
    if case == "unknown_arg":
        config = json.loads((copy / "config.json").read_text())
        config["args"]["no_such_flag"] = 1
        (copy / "config.json").write_text(json.dumps(config))
    with pytest.raises(SystemExit) as e:
        verify.main([str(copy), "--updates", updates, "--data-dir", str(data)])
    assert e.value.code == 2
    err = capfd.readouterr().err
    assert err.startswith("error: ") and message in err and err.count("\n") == 1


def test_a_term_both_runs_leave_nan_is_no_difference():
    """A term an update does not compute is NaN in the record and in the replay (TD3+BC's actor terms
    on a critic-only update): identical; NaN against a number, or a changed value, differs."""
    nan = float("nan")
    assert verify.differences({"reg": nan, "td": 1.0}, {"update": 2, "reg": nan, "td": 1.0}) == {}
    assert set(verify.differences({"reg": 0.5, "td": 1.5}, {"update": 2, "reg": nan, "td": 1.0})) == {"reg", "td"}
