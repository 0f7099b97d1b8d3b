"""Two tiny real runs (2-step ``scvc fit`` through LightningCLI, CSV + TensorBoard loggers, CovariantGuard,
checkpoints) on small synthetic shards, shared by the dashboard and ghosting tests."""

from __future__ import annotations

from pathlib import Path

import pytest

from scvc_testing import write_synthetic_shards

ARMS = {"selective": ("invariant", 2.0), "wrong": ("invariant_and_covariant", 0.5)}

CONFIG = """\
seed_everything: 0
trainer:
  accelerator: cpu
  devices: 1
  max_steps: 2
  val_check_interval: 1
  check_val_every_n_epoch: null
  limit_val_batches: 1
  num_sanity_val_steps: 0
  enable_progress_bar: false
  enable_model_summary: false
  default_root_dir: {root}
  logger:
    - class_path: lightning.pytorch.loggers.CSVLogger
      init_args: {{save_dir: {root}, name: {name}}}
    - class_path: lightning.pytorch.loggers.TensorBoardLogger
      init_args: {{save_dir: {root}, name: {name}}}
  callbacks:
    - class_path: scvc_lightning.callbacks.CovariantGuard
      init_args: {{sigmas: [0.5, 2.0]}}
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args: {{save_last: true}}
model:
  frames: {frames}
  lambda_cv: {lam}
  noise_schedule:                  # EDM's levels: the 0.5-2 the guard and the ghosting figure probe get trained
    class_path: scvc_lightning.edm.LogNormalSchedule
  optimizer:
    class_path: torch.optim.AdamW
    init_args: {{lr: 0.001}}
  codec:
    class_path: scvc_lightning.latents.SpaceToDepthCodec
    init_args: {{factor: 2}}
  denoiser:
    class_path: scvc_lightning.denoisers.ReferenceDenoiser
    init_args: {{num_frames: 7, frame_channels: 12, frame_height: 8, frame_width: 8, patch_size: 4, dim: 16, depth: 1,
                num_heads: 2}}
data:
  shards: {shards}
  batch_size: 4
  num_workers: 0
  shuffle_buffer: 0
"""


@pytest.fixture(scope="package")
def tiny_runs(tmp_path_factory) -> dict:
    """{"shards": dir, "root": runs root, "<arm>": {"dir": run name dir, "ckpt": last.ckpt, "lambda": lam}}."""
    from scvc_lightning.cli import lightning_cli

    base = tmp_path_factory.mktemp("report_runs")
    shards = write_synthetic_shards(base / "shards", num_heldout=8)
    root = base / "runs"
    out: dict = {"shards": shards, "root": root}
    for name, (frames, lam) in ARMS.items():
        config = base / f"{name}.yaml"
        config.write_text(CONFIG.format(root=root, name=name, frames=frames, lam=lam, shards=shards))
        lightning_cli(["fit", "--config", str(config)])
        ckpts = sorted((root / name).glob("version_*/checkpoints/last.ckpt"))
        assert len(ckpts) == 1, f"expected one last.ckpt under {root / name}, found {ckpts}"
        out[name] = {"dir": root / name, "ckpt": Path(ckpts[0]), "lambda": lam}
    return out
