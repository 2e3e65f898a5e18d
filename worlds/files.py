"""Files written whole or not at all, and how a command stops: atomic writes (a temporary file renamed
into place, so a killed or refused write never leaves half a file), the one error type of bad input
(which the command lines print as a single `error: ...` line), and the exit of a run stopped by a
signal. Used by the worlds' dataset files, the trainer and the tools alike."""
from __future__ import annotations

import contextlib
import os
import re
import sys
from pathlib import Path
from typing import Callable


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
        raise RunError(f"{path}: cannot write it ({e.strerror or e}); "
                       "the file there before, if any, is intact") from None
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
