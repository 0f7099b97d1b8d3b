"""The experiment passes Cosmos Policy's evaluation settings through to every evaluation it plans: the text cache
the policy looks instructions up in, the image convention and the proprio layout (eval.settings, as scvc eval)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

from scvc_lightning.evaluation.driver import load_eval_config
from scvc_lightning.experiment import load_experiment
from scvc_lightning.experiment.suites import suite_settings

REPO = Path(__file__).resolve().parents[2]


def test_eval_settings_reach_each_suites_eval_config():
    config = load_experiment(REPO / "configs" / "experiment" / "grid_libero.yaml")
    settings = {"text_cache": "text/libero_t5.safetensors", "image_orientation": "upright", "image_source_size": 256,
                "jpeg_quality": 95, "proprio_layout": "cosmos_policy"}
    config = dataclasses.replace(config, eval=dataclasses.replace(config.eval, settings={**config.eval.settings,
                                                                                         **settings}))
    for suite in ("nominal", "buckets"):
        evaluation = load_eval_config(suite_settings(config, suite))
        assert {k: getattr(evaluation, k) for k in settings} == settings
        assert evaluation.image_convention.source_size == 256
