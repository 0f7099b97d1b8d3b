"""Fixtures of the LIBERO-Plus tests: the installed extra (required in CI, skipped elsewhere) and built tasks.

Everything here compares with the benchmark's own code or simulator; the extra is installed by the README's test
command (``pip install -e ".[dev,liberoplus]"`` plus Debian ``libmagickwand-6.q16-6``).
"""

from __future__ import annotations

import pytest
from liberoplus_testing import ONE_PER_SUITE
from scvc_testing import missing_extra


def require_liberoplus():
    """The installed extra, ready to import; a skip naming the extra and the fix when it is missing (the
    benchmark, its assets or ImageMagick), a failure under CI (``scvc_testing.missing_extra``)."""
    from scvc_lightning.sim.liberoplus.installation import LiberoPlusMissingError, ensure_liberoplus

    try:
        return ensure_liberoplus()
    except LiberoPlusMissingError as exc:
        missing_extra("liberoplus", str(exc))


@pytest.fixture(scope="session")
def liberoplus_paths():
    return require_liberoplus()


@pytest.fixture(scope="session")
def built_tasks(liberoplus_paths):
    """One built env per suite (ONE_PER_SUITE), at 64 px with the benchmark's own render settings."""
    from scvc_lightning.sim.liberoplus.env import make_liberoplus_env

    envs = {suite: make_liberoplus_env(name, image_size=64, msaa=None, reflections=None)
            for suite, name in ONE_PER_SUITE.items()}
    yield envs
    for env in envs.values():
        env.close()
