"""training/checkpoint.py: atomic writes leave the old file or the whole new one, never a part; the safe
loader reads what a run saves and refuses what is not a checkpoint, each with its reason."""
import pytest
import torch

from training import checkpoint
from worlds import files
from worlds.files import RunError


def test_a_failed_write_leaves_the_old_file_and_no_temporary(tmp_path):
    path = tmp_path / "sub" / "f.json"
    files.atomic_write(path, "old")

    def half_then_fail(tmp):
        tmp.write_text("ne")
        raise KeyboardInterrupt                                                   # e.g. a second Ctrl-C

    with pytest.raises(KeyboardInterrupt):
        files.atomic_write_with(path, half_then_fail)
    assert path.read_text() == "old" and [p.name for p in path.parent.iterdir()] == ["f.json"]
    files.atomic_write(path, "new")
    assert path.read_text() == "new" and [p.name for p in path.parent.iterdir()] == ["f.json"]


def test_a_saved_state_reads_back_equal_and_bad_files_are_refused(tmp_path):
    state = {"model": {"w": torch.arange(6.0).view(2, 3)}, "rng": {"python": (3, tuple(range(5)), None),
             "numpy": {"state": {"state": 2**100 + 1}}}, "order": ["a", "b"], "update": 7}
    checkpoint.save_checkpoint(tmp_path / "ok.pt", state)
    back = checkpoint.load_checkpoint(tmp_path / "ok.pt", ("model", "update"))
    assert torch.equal(back["model"]["w"], state["model"]["w"])
    assert {k: v for k, v in back.items() if k != "model"} == {k: v for k, v in state.items() if k != "model"}
    with pytest.raises(RunError, match=r"not a complete stairs checkpoint \(missing args, config\)"):
        checkpoint.load_checkpoint(tmp_path / "ok.pt", ("model", "config", "args"))
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(RunError, match="junk.pt: not a checkpoint torch can read"):
        checkpoint.load_checkpoint(tmp_path / "junk.pt")
    torch.save([1, 2], tmp_path / "list.pt")
    with pytest.raises(RunError, match=r"not a checkpoint \(a list, expected a dict\)"):
        checkpoint.load_checkpoint(tmp_path / "list.pt")
    with pytest.raises(RunError, match="'.*missing.pt' does not exist"):
        checkpoint.load_checkpoint(tmp_path / "missing.pt")
