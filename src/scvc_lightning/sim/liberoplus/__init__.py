"""The real LIBERO-Plus benchmark behind the ``liberoplus`` extra (``pip install -e ".[liberoplus]"``).

``installation``  config file, assets link and the one "install the extra" error (:func:`ensure_liberoplus`)
``tasks``         the benchmark's tasks by name: camera track, base tasks, closest-name and category errors
``env``           :func:`make_liberoplus_env`: a task by name as a :class:`~scvc_lightning.sim.env.SimEnv`

Importing this package imports neither the benchmark nor robosuite; the functions do, on first use.
"""

from __future__ import annotations

from typing import Any

_EXPORTS = {
    "LiberoPlusMissingError": "installation", "ensure_liberoplus": "installation",
    "BenchmarkTask": "tasks", "NotACameraTaskError": "tasks", "UnknownTaskError": "tasks", "catalogue": "tasks",
    "resolve_task": "tasks", "SUITES": "tasks",
    "LiberoEnv": "env", "LiberoPlusEnvError": "env", "make_liberoplus_env": "env", "CANONICAL_AGENTVIEW": "env",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name not in _EXPORTS:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    import importlib

    return getattr(importlib.import_module(f"{__name__}.{_EXPORTS[name]}"), name)
