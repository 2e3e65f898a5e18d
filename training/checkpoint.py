"""What a run writes and how it stops, shared by train.py, sweep.py and tools/hc_behaviour.py: files
written atomically (never half a file), checkpoints saved and read back with torch's safe loader
(`weights_only=True`: tensors and plain Python values only, so opening someone else's checkpoint
runs no code), the Ctrl-C / SIGTERM handler that lets a run stop between two updates, and the one
error type of bad input, which the command lines print as a single `error: ...` line."""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import pickle
import re
import signal
import subprocess
import threading
from pathlib import Path

import torch

from models import stairs_public
from worlds.files import RunError, atomic_write_with, command_line


def save_checkpoint(path: Path, state: dict) -> None:
    """torch.save of `state` (tensors, state_dicts and plain values: what `load_checkpoint` reads), atomically."""
    atomic_write_with(path, lambda tmp: torch.save(state, tmp))


FORMAT = 2      # the layout of train.py's checkpoints, saved as their "format"; 1: those written before the key
# Format 1's config records could also hold the fields the public code's options and TD3+BC's had while
# they lived in StairsConfig (now stairs_public.PublicConfig and stairs_td3bc.TD3BCConfig), each at the
# value every record of the other model had.
FORMAT_1_FIELDS = {**stairs_public.PAPER_VALUES, "mixer_entity_dim": 64, "mixer_attn_dim": 8, "hypernet_dim": 64,
                   "action_space": "discrete", "alpha": 2.5, "policy_noise": 0.2, "noise_clip": 0.5,
                   "policy_delay": 2, "target_update": "polyak", "polyak": 0.005, "target_interval": 80}


def migrate(ckpt: dict, config_type: type) -> dict:
    """A train.py checkpoint of any format as one of FORMAT: its config record with `config_type`'s
    fields only (format 1: FORMAT_1_FIELDS at their value dropped) and those it lacks at their defaults
    (what a run saved before a field existed ran with). A newer format, or a record field that
    `config_type` lacks otherwise, is a RunError naming it."""
    version = ckpt.get("format", 1)
    if version > FORMAT:
        raise RunError(f"the checkpoint has format {version}, newer than this code's {FORMAT}: it comes from a "
                       "later version of the project")
    names = [f.name for f in dataclasses.fields(config_type)]
    former = FORMAT_1_FIELDS if version == 1 else {}
    extra = [f"{k}={v!r}" for k, v in ckpt["config"].items() if k not in names and former.get(k, ...) != v]
    if extra:
        raise RunError(f"the checkpoint's config has {', '.join(extra)}, which {config_type.__name__} does not have "
                       f"(its fields: {', '.join(names)})")
    defaults = {f.name: f.default for f in dataclasses.fields(config_type) if f.default is not dataclasses.MISSING}
    return {**ckpt, "format": FORMAT, "config": {**defaults, **{k: v for k, v in ckpt["config"].items() if k in names}}}


WEIGHTS_FORMAT = "stairs-weights-1"     # the metadata mark of export_weights' files


def export_weights(ckpt: dict, path) -> int:
    """The acting weights of a train.py checkpoint as one safetensors file at `path` (atomically): the
    acting network ("model"), the mixer ("mixer") and the state normalisation ("obs_norm", if the run
    had one) as tensors, the run's arguments and model configuration as JSON metadata; no optimiser,
    RNG states or target networks, and no pickle (safetensors holds tensors only). `load_checkpoint`
    reads it back as a checkpoint that evaluates, draws the attention figures and replays, but does not
    resume. Returns the file's size in bytes."""
    from safetensors.torch import save_file
    tensors = {f"{part}.{k}": v.detach().cpu().contiguous() for part in ("model", "mixer")
               for k, v in ckpt[part].items()}
    tensors |= {f"obs_norm.{k}": v.detach().cpu().contiguous() for k, v in (ckpt.get("obs_norm") or {}).items()}
    meta = {"format": WEIGHTS_FORMAT, "args": json.dumps(ckpt["args"]),
            "config": json.dumps(ckpt["config"], default=list)}
    atomic_write_with(Path(path), lambda tmp: save_file(tensors, str(tmp), metadata=meta))
    return Path(path).stat().st_size


def load_weights(path: Path) -> dict:
    """An export_weights file as a checkpoint dict: "model", "mixer", "obs_norm" (None without one),
    "args", "config"; RunError if it is not one."""
    from safetensors import SafetensorError, safe_open
    try:
        with safe_open(str(path), framework="pt", device="cpu") as f:
            meta = f.metadata() or {}
            tensors = {k: f.get_tensor(k) for k in f.keys()}
    except (SafetensorError, OSError) as e:
        raise RunError(f"{path}: not a safetensors file ({str(e).splitlines()[0]})") from None
    if meta.get("format") != WEIGHTS_FORMAT:
        raise RunError(f"{path}: safetensors without the metadata of stairs weights (format {WEIGHTS_FORMAT}); "
                       "make one with: python -m training.checkpoint export CKPT OUT.safetensors")
    part = lambda name: {k.split(".", 1)[1]: v for k, v in tensors.items() if k.split(".", 1)[0] == name}
    return {"model": part("model"), "mixer": part("mixer"), "obs_norm": part("obs_norm") or None,
            "args": json.loads(meta["args"]), "config": json.loads(meta["config"])}


def load_checkpoint(path, required: tuple[str, ...] = ()) -> dict:
    """A checkpoint's dict, read with torch's safe loader onto the CPU (a `.safetensors` file of
    export_weights: load_weights); RunError if the file is missing, is no checkpoint, holds a pickled
    object other than tensors and plain values (it could run code when opened, so it is refused), or
    lacks one of the `required` keys (shipped weights lack what a resume needs)."""
    path = Path(path)
    if not path.is_file():
        raise RunError(f"checkpoint {str(path)!r} does not exist")
    if path.suffix == ".safetensors":
        ckpt = load_weights(path)
        missing = set(required) - set(ckpt)
        if missing:
            raise RunError(f"{path}: shipped weights, not a training checkpoint (no {', '.join(sorted(missing))}): "
                           "they evaluate (--eval-only), draw the attention figures and replay, but do not resume")
        return ckpt
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as e:                                             # torch's message, then its advice
        text = str(e)
        bad = re.search(r"GLOBAL (\S+?)\.?\s", text)                                # what the pickle would call
        if bad:
            raise RunError(f"{path}: refused: it holds a pickled object other than tensors and plain Python "
                           f"values (it would call {bad[1]}), which could run code when opened; only checkpoints "
                           f"of tensors, dicts, lists, numbers and strings are read") from None
        detail = re.search(r"WeightsUnpickler error:\s*([^\n]+)", text)
        raise RunError(f"{path}: not a checkpoint torch can read "
                       f"({detail[1] if detail else text.splitlines()[0]})") from None
    except RuntimeError as e:                                                        # not a torch file at all
        raise RunError(f"{path}: not a checkpoint torch can read ({str(e).splitlines()[0]})") from None
    except (EOFError, OSError) as e:                                                 # empty, or cut short
        raise RunError(f"{path}: not a checkpoint torch can read (the file is empty or cut short: "
                       f"{type(e).__name__})") from None
    if not isinstance(ckpt, dict):
        raise RunError(f"{path}: not a checkpoint (a {type(ckpt).__name__}, expected a dict)")
    missing = set(required) - set(ckpt)
    if missing:
        raise RunError(f"{path}: not a complete stairs checkpoint (missing {', '.join(sorted(missing))})")
    return ckpt


class StopRequest:
    """Ctrl-C (SIGINT) and SIGTERM (kill, a SLURM time limit, Ray) during training: the first asks the
    loop to stop before the next update (`signum` set), where model, optimiser, RNG streams and task
    order agree, so its checkpoint resumes exactly; a second one stops at once (KeyboardInterrupt).
    `restore()` puts the previous handlers back (train.main also runs in-process, e.g. in the tests)."""

    def __init__(self):
        self.signum, self.previous = None, {}
        if threading.current_thread() is threading.main_thread():         # only it receives signals
            self.previous = {s: signal.signal(s, self._handle) for s in (signal.SIGINT, signal.SIGTERM)}

    def _handle(self, signum, frame):
        if self.signum is not None:
            raise KeyboardInterrupt
        self.signum = signum
        os.write(2, f"\n{self.name}: stopping after this update (send it again to stop at once)\n".encode())

    @property
    def name(self) -> str:
        return signal.Signals(self.signum or signal.SIGINT).name

    @property
    def code(self) -> int:
        """The exit status of a run stopped by this request: 128 + the signal number."""
        return 128 + (self.signum or signal.SIGINT)

    def restore(self):
        for s, handler in self.previous.items():
            signal.signal(s, signal.SIG_DFL if handler is None else handler)


def short_commit(commit: str) -> str:
    """A `git_commit` string as the pages print it: 7 characters of the hash and its uncommitted-changes mark."""
    return commit[:7] + (" (uncommitted changes)" if "uncommitted" in commit else "")


def git_commit() -> str:
    """The commit this file's checkout is at, marked when tracked files differ from it (provenance of
    a benchmark or a trial)."""
    root = Path(__file__).resolve().parents[1]
    try:
        head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True, check=True)
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=root,
                               capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown (no git checkout)"
    return head.stdout.strip() + (" (with uncommitted changes)" if dirty else "")


def main(argv=None):
    p = argparse.ArgumentParser(description="Export a train.py checkpoint's acting weights as safetensors "
                                            "(export_weights): python -m training.checkpoint export CKPT "
                                            "OUT.safetensors")
    sub = p.add_subparsers(dest="cmd", required=True)
    e = sub.add_parser("export", help="write CKPT's acting weights, arguments and configuration to OUT")
    e.add_argument("ckpt")
    e.add_argument("out")
    ns = p.parse_args(argv)
    with command_line():
        if not ns.out.endswith(".safetensors"):
            raise RunError(f"{ns.out}: the weights file's name must end in .safetensors")
        size = export_weights(load_checkpoint(ns.ckpt, ("model", "mixer", "config", "args")), ns.out)
        print(f"{ns.out}: {size / 1e6:.2f} MB")


if __name__ == "__main__":
    main()
