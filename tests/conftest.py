"""Session fixtures: the repository root and the uncompressed LIBERO-Plus task classification."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from liberoplus_data import write_classification_json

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
