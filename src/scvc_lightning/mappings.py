"""Nested mappings as YAML configs hold them: merge one into another, and read one as dotted keys.

This module imports nothing of the package, so every layer may use it: the experiment merges fit overlays with
:func:`deep_merge` and compares fit configs key by key with :func:`flatten`, the report compares the configs
LightningCLI saved, and the benchmarks build their fit configs the same way.
"""

from __future__ import annotations

import copy
from typing import Any, Mapping


def deep_merge(base: Mapping[str, Any], override: Mapping[str, Any]) -> dict[str, Any]:
    """``base`` with ``override`` merged in: mappings recursively, everything else (lists too) replaced.

    Neither argument is modified; the result shares no mutable value with them."""
    out = copy.deepcopy(dict(base))
    for key, value in override.items():
        if isinstance(value, Mapping) and isinstance(out.get(key), Mapping):
            out[key] = deep_merge(out[key], value)
        else:
            out[key] = copy.deepcopy(value)
    return out


def flatten(data: Mapping[str, Any] | list[Any], prefix: str = "", lists: bool = False) -> dict[str, Any]:
    """Nested mappings as dotted keys (``{"a": {"b": 1}}`` -> ``{"a.b": 1}``); an empty mapping stays a value.

    With ``lists``, non-empty lists are entered too, their indices as keys (``trainer.callbacks.2.init_args``)."""
    out: dict[str, Any] = {}
    items = enumerate(data) if isinstance(data, list) else data.items()
    for key, value in items:
        name = f"{prefix}{key}"
        nested = (isinstance(value, Mapping) or (lists and isinstance(value, list))) and bool(value)
        out.update(flatten(value, name + ".", lists) if nested else {name: value})
    return out
