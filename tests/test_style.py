"""The code's style, as CI checks it: `ruff check` with pyproject.toml's configuration (pyflakes,
pycodestyle at a line length of 120, sorted imports) finds nothing in the repository, and the same
check does fail on a file that breaks it."""
import subprocess
import sys

from conftest import ROOT


def ruff(*paths) -> subprocess.CompletedProcess:
    command = [sys.executable, "-m", "ruff", "check", "--no-cache", "--config", str(ROOT / "pyproject.toml")]
    return subprocess.run([*command, *map(str, paths)], cwd=ROOT, capture_output=True, text=True, timeout=300)


def test_ruff_finds_nothing_in_the_repository():
    r = ruff(ROOT)
    assert r.returncode == 0, r.stdout[-4000:] + r.stderr[-2000:]


def test_the_check_fails_on_a_long_line_an_unused_import_and_unsorted_imports(tmp_path):
    bad = tmp_path / "bad.py"
    bad.write_text("import sys\nimport json\n\nx = '" + "a" * 130 + "'\n")
    out = ruff(bad).stdout
    assert ruff(bad).returncode == 1
    assert all(code in out for code in ("E501", "F401", "I001")), out
