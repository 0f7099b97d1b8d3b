"""The evaluation suites of an experiment: the ``scvc eval`` settings of ``nominal`` and ``buckets``.

Every evaluation of every arm and checkpoint runs one suite's settings: ``eval.base`` with ``eval.settings``
merged over it, the experiment's ``eval.seed`` (the same cells and initial states in every arm) and one process
per job (the executor runs jobs side by side). ``nominal`` is the nominal camera with ``eval.nominal_trials``
trials; ``buckets`` the listed carve buckets (``all``: every bucket of the carve spec) without the nominal one.
The base config decides the benchmark (robosuite's carve cells, or the official LIBERO-Plus camera tasks with
``benchmark: liberoplus``); the evaluation driver validates each suite's settings when the experiment loads.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import yaml

from scvc_lightning.cameras import NOMINAL_BUCKET
from scvc_lightning.errors import SCVCError
from scvc_lightning.evaluation import driver
from scvc_lightning.experiment.config import ExperimentConfig, ExperimentError
from scvc_lightning.protocol import CarveSpec


def _carve(data: dict[str, Any]) -> CarveSpec:
    return CarveSpec.from_yaml(data["carve"]) if data.get("carve") else CarveSpec.default()


def suite_settings(config: ExperimentConfig, suite: str) -> dict[str, Any]:
    """The ``scvc eval`` settings of ``suite`` (``nominal`` or ``buckets``), validated by the evaluation driver;
    raises :class:`~scvc_lightning.experiment.config.ExperimentError` naming the suite and the driver's reason."""
    base = yaml.safe_load(Path(config.eval.base).read_text()) or {}
    if not isinstance(base, dict):
        raise ExperimentError(f"eval.base {config.eval.base}: an eval config is a YAML mapping")
    data = {**base, **dict(config.eval.settings), "seed": config.eval.seed, "workers": 1}
    try:
        if suite == "nominal":
            data.update({"buckets": [NOMINAL_BUCKET], "trials": config.eval.nominal_trials})
        elif suite == "buckets":
            listed = data.get("buckets")
            data["buckets"] = (list(_carve(data).bucket_names) if listed in (None, "all") else
                               [b for b in listed if b != NOMINAL_BUCKET])
        else:
            raise ExperimentError(f"eval.suites: unknown suite {suite!r}")
        driver.load_eval_config(data, f"eval ({suite}) of {config.path}")
    except ExperimentError:
        raise
    except (SCVCError, ValueError) as exc:  # the driver's config errors name the key; say which suite they are of
        raise ExperimentError(f"eval.base {config.eval.base} with eval.settings, suite {suite}: {exc}") from exc
    return data


def known_buckets(config: ExperimentConfig) -> set[str]:
    """The nominal bucket and every bucket of the evaluation's carve spec."""
    base = yaml.safe_load(Path(config.eval.base).read_text()) or {}
    return {NOMINAL_BUCKET, *_carve({**base, **dict(config.eval.settings)}).bucket_names}
