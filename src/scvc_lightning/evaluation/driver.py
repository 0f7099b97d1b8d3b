"""The one evaluation driver: ``evaluate`` / ``merge`` over the benchmark a config names (``BENCHMARKS``).

Transitional interface (being filled in): the experiment, ``scvc eval`` and ``BucketedEval`` call only these names.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping

BENCHMARKS = ("robosuite", "liberoplus")


def _module(name: str):
    if name == "liberoplus":
        from scvc_lightning.evaluation import liberoplus

        return liberoplus
    from scvc_lightning.evaluation import bucketed

    return bucketed


def config_class(data: Mapping[str, Any]) -> type:
    """The config class of the benchmark ``data`` names (``benchmark``, default robosuite)."""
    name = data.get("benchmark", "robosuite")
    return _module(name).LiberoEvalConfig if name == "liberoplus" else _module(name).EvalConfig


def load_eval_config(data: Mapping[str, Any], source: str = "<dict>") -> Any:
    """The validated eval config of ``data``, of the class of the benchmark it names."""
    return config_class(data).from_dict(dict(data), source)


def evaluate(config: Any, ckpt: str | Path, out: str | Path, *, shard_index: int | None = None,
             num_shards: int | None = None, show_progress: bool = True) -> dict[str, Any]:
    """Run (or resume) the evaluation of ``ckpt`` into ``out`` (or one job-array part); returns the summary dict."""
    return _module(getattr(config, "benchmark", "robosuite")).evaluate(
        config, ckpt, out, shard_index=shard_index, num_shards=num_shards, show_progress=show_progress)


def merge(config: Any, ckpt: str | Path, out: str | Path, num_shards: int) -> dict[str, Any]:
    """Join the ``num_shards`` parts of an evaluation into ``out``; returns the summary dict."""
    return _module(getattr(config, "benchmark", "robosuite")).merge(config, ckpt, out, num_shards)


def part_dir(out: str | Path, shard_index: int, num_shards: int) -> Path:
    """The run directory of part ``shard_index`` of a ``num_shards``-part evaluation."""
    return Path(out) / f"part-{shard_index:04d}-of-{num_shards:04d}"
