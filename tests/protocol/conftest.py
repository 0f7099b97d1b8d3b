"""Shared fixtures for the protocol tests: the packaged carve and the real LIBERO-Plus task classification."""

from __future__ import annotations

import pytest
from protocol_reference import TASK_JSON

from scvc_lightning.protocol import CarveSpec, load_official_tasks


@pytest.fixture(scope="session")
def carve() -> CarveSpec:
    return CarveSpec.default()


@pytest.fixture(scope="session")
def official():
    return load_official_tasks(TASK_JSON)
