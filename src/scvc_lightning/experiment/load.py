"""Load an experiment YAML: every section validated (:mod:`~scvc_lightning.experiment.config`), then what needs
several of them: the fits of a variant differ in lambda and seed only, each evaluation suite is a valid ``scvc
eval`` config, and the endpoints name buckets the evaluation knows. Nothing is run."""

from __future__ import annotations

from pathlib import Path

from scvc_lightning.experiment.config import ExperimentConfig, ExperimentError, parse_experiment
from scvc_lightning.experiment.fits import check_fits_differ_in_lambda_and_seed
from scvc_lightning.experiment.layout import Layout
from scvc_lightning.experiment.suites import known_buckets, suite_settings


def check_experiment(config: ExperimentConfig) -> None:
    """The checks across sections (module docstring); raises :class:`ExperimentError` naming the key."""
    check_fits_differ_in_lambda_and_seed(config, list(Layout.of(config).arms))
    for suite in config.eval.suites:
        suite_settings(config, suite)
    unknown = sorted(config.endpoints.buckets() - known_buckets(config))
    if unknown:
        raise ExperimentError(f"endpoints: {unknown} are not buckets of the evaluation's carve spec; the buckets are "
                              f"{sorted(known_buckets(config))}")


def load_experiment(path: str | Path) -> ExperimentConfig:
    """Parse and validate an experiment YAML (``configs/experiment/grid_lift.yaml`` documents every key)."""
    config = parse_experiment(path)
    check_experiment(config)
    return config
