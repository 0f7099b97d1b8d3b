"""Drop SelectiveConsistency into an existing LightningModule.

Your project already has latents for the two views of a same-state pair and a denoiser; SCVC adds one module and
four lines to the training step. Run: python examples/drop_in.py
"""

import lightning as L
import torch
from torch import nn

from scvc_lightning import SelectiveConsistency


class MyWorldActionModel(L.LightningModule):
    def __init__(self, channels: int = 4):
        super().__init__()
        self.net = nn.Conv3d(channels, channels, 3, padding=1)  # stands in for your video denoiser
        self.scvc = SelectiveConsistency("cosmos_scene_only", lambda_cv=2.0, ramp_fraction=0.02)

    def denoise(self, x_sigma, sigma):  # your network's x0 prediction, (B, T, C, H, W)
        return self.net(x_sigma.transpose(1, 2)).transpose(1, 2)

    def training_step(self, batch, batch_idx):
        x0, xp, is_pair = batch  # latents of the nominal and the perturbed view (B, T, C, H, W); (B,) bool
        draw = self.scvc.draw_noise(x0)  # one (sigma, n) per pair, shared by both branches
        s0, sp = draw.sigma_0.view(-1, 1, 1, 1, 1), draw.sigma_p.view(-1, 1, 1, 1, 1)
        denoised = self.denoise(torch.cat([x0 + s0 * draw.noise_0, xp + sp * draw.noise_p]),
                                torch.cat([draw.sigma_0, draw.sigma_p]))  # both branches in one forward
        d0, dp = denoised.chunk(2)
        terms = self.scvc(d0, x0, dp, xp, draw.sigma_0, draw.sigma_p, is_pair,
                          step=self.global_step, total_steps=self.trainer.estimated_stepping_batches)
        loss = terms.loss.mean()
        self.log_dict({"train/loss_supervised": terms.supervised.mean(),
                       "train/loss_consistency": terms.consistency.mean(), "train/lambda_cv": terms.lambda_cv})
        return loss

    def configure_optimizers(self):
        return torch.optim.AdamW(self.parameters(), lr=1e-3)


def toy_pairs(num: int = 64, channels: int = 4):
    """Latent pairs that agree on the invariant frames {3, 4, 6} and differ on the scene frames {2, 5}."""
    g = torch.Generator().manual_seed(0)
    x0 = torch.randn(num, 7, channels, 4, 4, generator=g)
    xp = x0.clone()
    xp[:, [2, 5]] += 0.5 * torch.randn(num, 2, channels, 4, 4, generator=g)
    return torch.utils.data.TensorDataset(x0, xp, torch.ones(num, dtype=torch.bool))


if __name__ == "__main__":
    trainer = L.Trainer(max_steps=20, logger=False, enable_checkpointing=False, enable_progress_bar=False)
    trainer.fit(MyWorldActionModel(), torch.utils.data.DataLoader(toy_pairs(), batch_size=16))
    metrics = trainer.callback_metrics
    print(f"final supervised loss: {float(metrics['train/loss_supervised']):.4f}, "
          f"consistency: {float(metrics['train/loss_consistency']):.4f}, lambda: {float(metrics['train/lambda_cv'])}")
