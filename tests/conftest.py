"""Session fixtures (the repository root, the uncompressed LIBERO-Plus task classification, the cosmos extra) and the
order in which the test files start: the longest first, so that the workers of ``pytest -n`` (pyproject.toml's
addopts) finish together."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from liberoplus_data import write_classification_json
from scvc_testing import require_extra

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("WANDB_MODE", "offline")

if "PYTEST_XDIST_WORKER_COUNT" in os.environ:  # `pytest -n N`: share the cores, or N workers of all-core torch
    # threads spin against each other (measured: a lock-step eval test 25 s alone, 115 s beside another worker)
    _THREADS = str(max(1, (os.cpu_count() or 1) // int(os.environ["PYTEST_XDIST_WORKER_COUNT"])))
    os.environ.setdefault("OMP_NUM_THREADS", _THREADS)  # the subprocesses the tests start
    import torch

    torch.set_num_threads(int(os.environ["OMP_NUM_THREADS"]))

REPO_ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="session")
def task_classification_json(tmp_path_factory) -> Path:
    """The packaged classification decompressed to ``task_classification.json``, for readers that need the plain file
    (its bytes and name are hashed into the shipped marginal's ``source``)."""
    return write_classification_json(tmp_path_factory.mktemp("liberoplus"))


@pytest.fixture(scope="session")
def repo_root() -> Path:
    return REPO_ROOT


@pytest.fixture(scope="module")
def cosmos_extra():
    """diffusers, of the cosmos extra: a skip naming the extra where it is missing, a failure under CI
    (``scvc_testing.missing_extra``). A module of Cosmos tests sets ``pytestmark = pytest.mark.usefixtures(...)``."""
    return require_extra("diffusers", "cosmos")


# the files that take longest (seconds on 2 cores, `--durations`), started first; the rest keep their order
LONGEST_FIRST = (
    "tests/test_readme_commands.py",            # every README command (about 450 s)
    "tests/evaluation/test_batched_eval.py",    # lock-step against one-at-a-time, both benchmarks
    "tests/sim/liberoplus/test_libero_demos.py",
    "tests/sim/liberoplus/test_shipped_libero_reference.py",
    "tests/sim/liberoplus/test_liberoplus_end_to_end.py",
    "tests/sim/liberoplus/test_benchmark_build.py",
    "tests/experiment/test_job_kinds.py",
    "tests/experiment/test_cosmos3_grid.py",
)


def pytest_collection_modifyitems(config, items):
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}

    def key(item):
        relative = Path(str(item.fspath)).resolve().relative_to(REPO_ROOT).as_posix()
        return rank.get(relative, len(rank))

    items.sort(key=key)  # stable: within a file, and among the other files, the collection order stays
