"""Session fixtures: the repository root, the uncompressed LIBERO-Plus task classification, and the cosmos extra."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from liberoplus_data import write_classification_json
from scvc_testing import require_extra

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("WANDB_MODE", "offline")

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
