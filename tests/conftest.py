"""Shared test set-up: hypothesis profiles (derandomized in CI), the kind markers of pyproject.toml
(pytest's configuration there also puts the project root on the import path) given to every test
from its file, and the skip mark of the tests that read the real data beside the repository
(../shared)."""
import fnmatch
import os
import warnings
from pathlib import Path

import pytest
from hypothesis import settings

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared"                 # not part of the repository: the paper and the real ODIS data
ODIS = SHARED / "data" / "odis"

# 15 examples per property (a test may set fewer where one example is costly); "thorough" draws 100
settings.register_profile("ci", deadline=None, derandomize=True, max_examples=15, print_blob=True)
settings.register_profile("dev", deadline=None, max_examples=15)
settings.register_profile("thorough", deadline=None, max_examples=100)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci" if os.environ.get("CI") else "dev"))

# The kind of each test file (file-name patterns; the kinds are pyproject.toml's markers), so that
# `python -m pytest -m spec` runs the model's specification and `-m "not ray"` skips the Ray sweeps.
FILE_KINDS = {
    "test_stairs*.py": ("spec",), "test_td3bc.py": ("spec",), "test_odis.py": ("spec",), "test_hissd.py": ("spec",),
    "test_bc.py": ("spec",),
    "test_envs.py": ("sim",), "test_grid.py": ("sim",), "test_smacv2.py": ("sim",), "test_mamujoco.py": ("sim",),
    "test_hc_behaviour.py": ("sim", "train"), "test_attention.py": ("sim",),
    "test_train.py": ("train",), "test_faults.py": ("train",), "test_verify.py": ("train",),
    "test_checkpoint.py": ("train",),
    "test_sweep.py": ("train",), "test_own_world.py": ("train",), "test_bench.py": ("train",),
    "test_results.py": ("results",), "test_evidence.py": ("results",),
    "test_layers.py": ("code",), "test_style.py": ("code",),
}
# Tests of a simulator file that run the trainer's command line (test-name prefixes) ...
TRAIN_TESTS = ("test_train_cli_", "test_obs_norm_checkpoint_", "test_obs_norm_is_for_", "test_trainer_runs_on_")
# ... and the fixtures that start a Ray cluster: a test using one is a Ray test.
RAY_FIXTURES = ("swept", "cluster")


def pytest_collection_modifyitems(config, items):
    unknown = set()
    for item in items:
        name = item.path.name
        kinds = {k for pattern, ks in FILE_KINDS.items() if fnmatch.fnmatch(name, pattern) for k in ks}
        if getattr(item, "originalname", item.name).startswith(TRAIN_TESTS):
            kinds.add("train")
        if item.get_closest_marker("train"):       # a spec file's end-to-end run is a training test only
            kinds = (kinds - {"spec"}) | {"train"}
        if set(RAY_FIXTURES) & set(item.fixturenames):
            kinds.add("ray")
        if not kinds:
            unknown.add(name)
        for kind in sorted(kinds):
            item.add_marker(kind)
    # files with Ray sweeps first, then those with the most trainings, each file's tests kept together and
    # in order: the long files start first, so that two xdist workers (-n 2 --dist loadfile) end together
    ray, runs = {}, {}
    for item in items:
        ray[item.path] = ray.get(item.path, False) or bool(item.get_closest_marker("ray"))
        runs[item.path] = runs.get(item.path, 0) + bool(item.get_closest_marker("train"))
    items.sort(key=lambda item: (not ray[item.path], -runs[item.path]))
    if unknown:
        warnings.warn(f"tests/conftest.py FILE_KINDS gives no kind (spec, sim, train, ray, results) to "
                      f"{', '.join(sorted(unknown))}")


def needs_shared(path: Path, what: str):
    """Skip mark of a test that reads `path`, a file under ../shared beside the repository (`what` it is)."""
    return pytest.mark.skipif(not path.exists(), reason=f"needs {what}: ../shared/{path.relative_to(SHARED)} "
                                                        f"beside the repository (not part of it; absent here)")
