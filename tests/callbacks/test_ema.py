"""WarmupEMA against its recursion written out, and the guard measuring the averaged weights in any callback order."""

import csv

import lightning as L
import pytest
import torch
from lightning.pytorch.callbacks import Callback
from lightning.pytorch.loggers import CSVLogger

from scvc_testing import write_synthetic_shards
from scvc_lightning.callbacks import CovariantGuard, WarmupEMA
from scvc_lightning.data.datamodule import PairDataModule
from scvc_lightning.denoisers import ReferenceDenoiser
from scvc_lightning.latents import SpaceToDepthCodec
from scvc_lightning.module import SCVCModule


def test_decay_follows_the_warm_up_law():
    ema = WarmupEMA(decay=0.99, warmup=10)
    assert ema.decay_at(0) == pytest.approx(0.1) and ema.decay_at(10) == pytest.approx(0.55)
    assert ema.decay_at(10_000) == 0.99  # capped at decay once (1 + n) / (10 + n) exceeds it (n > 890)
    with pytest.raises(ValueError, match="decay"):
        WarmupEMA(decay=1.0)


class Line(L.LightningModule):
    def __init__(self):
        super().__init__()
        self.w = torch.nn.Parameter(torch.zeros(3))

    def training_step(self, batch, batch_idx):
        return ((self.w - batch[0]) ** 2).sum()

    def configure_optimizers(self):
        return torch.optim.SGD(self.parameters(), lr=0.3)

    def train_dataloader(self):
        data = torch.arange(24, dtype=torch.float32).reshape(8, 3)
        return torch.utils.data.DataLoader(torch.utils.data.TensorDataset(data), batch_size=1)


class Snapshots(Callback):
    def __init__(self):
        self.weights = []

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx):
        self.weights.append(pl_module.w.detach().clone())


def test_average_equals_the_recursion_over_the_raw_weights(tmp_path):
    snapshots, ema = Snapshots(), WarmupEMA(decay=0.8, warmup=3)
    trainer = L.Trainer(max_steps=8, logger=False, enable_checkpointing=False, enable_progress_bar=False,
                        callbacks=[snapshots, ema], default_root_dir=tmp_path, enable_model_summary=False)
    module = Line()
    trainer.fit(module)
    average = snapshots.weights[0]  # the first update copies the weights
    for n, w in enumerate(snapshots.weights[1:], start=1):
        decay = min(0.8, (1 + n) / (3 + n))
        average = decay * average + (1 - decay) * w
    torch.testing.assert_close(module.w.detach(), average)  # fit ends with the average in the module


@pytest.fixture(scope="module")
def shards(tmp_path_factory):
    return write_synthetic_shards(tmp_path_factory.mktemp("shards"), num_heldout=8)


def fit_with(shards, tmp_path, order):
    torch.manual_seed(0)
    denoiser = ReferenceDenoiser(frame_channels=12, frame_height=8, frame_width=8, patch_size=4, dim=16, depth=1,
                                 num_heads=2)
    module = SCVCModule(denoiser=denoiser, codec=SpaceToDepthCodec(2), val_action_batches=0,
                        optimizer=lambda params: torch.optim.Adam(params, lr=0.01))
    guard = CovariantGuard(sigmas=[0.5, 2.0])
    ema = WarmupEMA(decay=0.9, warmup=1.0)  # no warm-up: the average lags the raw weights clearly
    raw = RawWeights()
    callbacks = [raw] + ([ema, guard] if order == "ema_first" else [guard, ema])
    trainer = L.Trainer(max_steps=3, val_check_interval=3, limit_val_batches=2, num_sanity_val_steps=0,
                        logger=CSVLogger(tmp_path, order), callbacks=callbacks, enable_checkpointing=False,
                        enable_progress_bar=False, enable_model_summary=False)
    trainer.fit(module, PairDataModule(shards=str(shards), batch_size=4, num_workers=0, shuffle_buffer=0))
    with open(tmp_path / order / "version_0" / "metrics.csv") as f:
        rows = [r for r in csv.DictReader(f) if r.get("guard/covariant_ratio")]
    return float(rows[-1]["guard/covariant_ratio"]), module, guard, raw.state


class RawWeights(Callback):
    """The module's raw weights after the last optimizer step (before validation swaps anything in)."""

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx):
        self.state = {k: v.detach().clone() for k, v in pl_module.state_dict().items()}


def test_guard_measures_the_averaged_weights_whatever_the_callback_order(shards, tmp_path):
    first, module, guard, raw = fit_with(shards, tmp_path, "ema_first")
    second, _, _, _ = fit_with(shards, tmp_path, "guard_first")
    assert first == second
    # fit ended with the average copied into the module: measured directly, it gives the logged value
    dm = PairDataModule(shards=str(shards), batch_size=4, num_workers=0)
    dm.setup("validate")
    loader = [b for _, b in zip(range(2), dm.val_dataloader())]
    assert guard.evaluate(module, loader)["guard/covariant_ratio"] == pytest.approx(first, rel=1e-6)
    # the raw weights give another value, so measuring the wrong ones would not pass
    module.load_state_dict(raw)
    assert guard.evaluate(module, loader)["guard/covariant_ratio"] != pytest.approx(first, rel=1e-4)
