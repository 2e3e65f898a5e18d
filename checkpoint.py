"""What a run writes and how it stops, shared by train.py, sweep.py and hc_behaviour.py: files
written atomically (never half a file), checkpoints saved and read back with torch's safe loader
(`weights_only=True`: tensors and plain Python values only, so opening someone else's checkpoint
runs no code), the Ctrl-C / SIGTERM handler that lets a run stop between two updates, and the one
error type of bad input, which the command lines print as a single `error: ...` line."""
from __future__ import annotations

import argparse
import contextlib
import json
import os
import pickle
import re
import signal
import subprocess
import sys
import threading
from pathlib import Path
from typing import Callable

import torch


class RunError(ValueError):
    """Bad input or a run that cannot go on; the message names the problem and the valid choices.
    Library code raises it; `command_line` turns it into one `error: ...` line and exit status 2."""


class Stopped(Exception):
    """A run stopped on a signal (after saving what can be resumed); `code` is the exit status the
    command line ends with, 128 + the signal number (130 for SIGINT, 143 for SIGTERM)."""

    def __init__(self, code: int):
        super().__init__(code)                                # args = (code,): survives pickling (Ray)
        self.code = code

    def __str__(self) -> str:
        return f"stopped on a signal, exit status {self.code}"


@contextlib.contextmanager
def command_line():
    """Around a command line's work: a RunError ends the process with its message on one line and
    exit status 2 (no traceback), a Stopped run with its own exit status, a Ctrl-C outside training
    (which stops by Stopped) with one line and 130."""
    try:
        yield
    except RunError as e:
        print(f"error: {e}", file=sys.stderr)
        raise SystemExit(2) from None
    except Stopped as e:
        raise SystemExit(e.code) from None
    except KeyboardInterrupt:                         # Ctrl-C outside training (dataset generation, evaluation)
        print("\ninterrupted (Ctrl-C); files are written whole or not at all, so rerun the command", file=sys.stderr)
        raise SystemExit(130) from None


@contextlib.contextmanager
def descriptors_to(path, fds: tuple[int, ...] = (1, 2)):
    """Point this process's file descriptors `fds` (1 stdout, 2 stderr) at `path`, appended, until the
    block ends: jaxmarl resets sys.stdout when imported and C libraries write to the descriptors, so
    contextlib.redirect_stdout does not reach them."""
    sys.stdout.flush(), sys.stderr.flush()
    saved = [os.dup(fd) for fd in fds]
    with open(path, "a") as f:
        for fd in fds:
            os.dup2(f.fileno(), fd)
    try:
        yield
    finally:
        sys.stdout.flush(), sys.stderr.flush()
        for fd, old in zip(fds, saved):
            os.dup2(old, fd)
            os.close(old)


TMP_NAME = re.compile(r"^\.(?P<name>.+)\.(?P<pid>\d+)\.tmp(\.[^.]*)?$")   # atomic_write_with's temporary files


def temporary_name(path: Path) -> Path:
    """The hidden temporary file beside `path` that atomic_write_with writes first: `.NAME.PID.tmp.SUFFIX`
    (the target's suffix last, for writers that read the format off the name: PNG, GIF)."""
    return path.with_name(f".{path.name}.{os.getpid()}.tmp{path.suffix}")


def atomic_write_with(path: Path, write: Callable[[Path], None]) -> None:
    """`write(tmp)` into a temporary file beside `path`, then rename it to `path` (os.replace, atomic
    on one file system): readers see the old file or the whole new one, and a failure (also a second
    Ctrl-C) leaves no partial file behind. A write the file system refuses (disk full, no permission)
    is a RunError naming the path; the file there before, if any, is intact."""
    path = Path(path)
    tmp = temporary_name(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        write(tmp)
        os.replace(tmp, path)
    except OSError as e:
        tmp.unlink(missing_ok=True)
        raise RunError(f"{path}: cannot write it ({e.strerror or e}); the file there before, if any, is intact") from None
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def writable_folder(flag: str, path: Path) -> None:
    """RunError unless `path` is a folder this process can write to (made if missing): `flag` names
    the command-line flag that gave it."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise RunError(f"{flag} {path}: is a file, not a folder; choose a folder")
    try:
        path.mkdir(parents=True, exist_ok=True)
        probe = path / f".write-test-{os.getpid()}"
        probe.write_text("ok")
        probe.unlink()
    except OSError as e:
        raise RunError(f"{flag} {path}: cannot write there ({e.strerror}); choose a writable folder") from None


def save_figure(fig, path: Path, **kw) -> None:
    """A matplotlib figure into `path` (its format from the suffix), atomically (atomic_write_with)."""
    atomic_write_with(Path(path), lambda tmp: fig.savefig(tmp, **kw))


def atomic_write(path: Path, text: str) -> None:
    """`text` into `path`, atomically (atomic_write_with)."""
    atomic_write_with(path, lambda tmp: tmp.write_text(text))


def save_checkpoint(path: Path, state: dict) -> None:
    """torch.save of `state` (tensors, state_dicts and plain values: what `load_checkpoint` reads), atomically."""
    atomic_write_with(path, lambda tmp: torch.save(state, tmp))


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
    meta = {"format": WEIGHTS_FORMAT, "args": json.dumps(ckpt["args"]), "config": json.dumps(ckpt["config"], default=list)}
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
                       "make one with: python checkpoint.py export CKPT OUT.safetensors")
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
        raise RunError(f"{path}: not a checkpoint torch can read ({detail[1] if detail else text.splitlines()[0]})") from None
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
    root = Path(__file__).resolve().parent
    try:
        head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True, check=True)
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=root,
                               capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown (no git checkout)"
    return head.stdout.strip() + (" (with uncommitted changes)" if dirty else "")


def main(argv=None):
    p = argparse.ArgumentParser(description="Export a train.py checkpoint's acting weights as safetensors "
                                            "(export_weights): python checkpoint.py export CKPT OUT.safetensors")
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
