"""Write ``step_reference.json``: the losses and gradients of three training steps of a small SCVCModule, as the
package computed them before the step was made faster (issue 27). ``tests/test_step_equivalence.py`` checks that
today's code gives the same numbers up to float rounding.

Regenerate (from the repository root) with the source tree of the version whose step is the reference:

    git worktree add /tmp/scvc-plain 115efea
    PYTHONPATH=/tmp/scvc-plain/src:tests python tests/reference_data/fit_step/make_step_reference.py

The file in the repository was written from commit 115efea (the last commit before the faster step).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import torch

CASES = {  # name -> SCVCModule options; every case draws its noise from torch.Generator().manual_seed(7)
    "reference, single view": {"single_view": True, "lambda_cv": 0.0},
    "method, lambda 2, rollout rows": {"lambda_cv": 2.0},
    "wrong coordinate, independent noise, derangement": {"lambda_cv": 0.5, "frames": "invariant_and_covariant",
                                                         "noise": "independent", "pairing": "derangement"},
}
NUM_HEAD = 8  # leading gradient values stored per parameter, beside its sum and sum of squares


def small_module(**options):
    from scvc_testing import make_stats

    from scvc_lightning.denoisers import ReferenceDenoiser
    from scvc_lightning.latents import SpaceToDepthCodec
    from scvc_lightning.module import SCVCModule

    torch.manual_seed(0)
    denoiser = ReferenceDenoiser(num_frames=7, frame_channels=12, frame_height=8, frame_width=8, patch_size=4,
                                 dim=32, depth=2, num_heads=2)
    for parameter in denoiser.parameters():  # the zero-initialised output heads would leave most gradients zero
        torch.nn.init.normal_(parameter, std=0.05)
    module = SCVCModule(denoiser=denoiser, codec=SpaceToDepthCodec(2), **options)
    module.set_normalization(make_stats())
    return module


def step(options: dict) -> dict:
    """One pair_forward and backward of the case; returns its per-sample terms and gradient statistics."""
    from scvc_testing import make_batch

    module = small_module(**options)
    batch = make_batch(batch_size=8, num_rollout=3, seed=1)
    out = module.pair_forward(batch, generator=torch.Generator().manual_seed(7), total_steps=None,
                              perm_generator=torch.Generator().manual_seed(3))
    terms = out["terms"]
    terms.loss.mean().backward()
    grads = {name: p.grad.detach().double().flatten() for name, p in module.named_parameters() if p.grad is not None}
    return {"supervised": terms.supervised.tolist(), "consistency": terms.consistency.tolist(),
            "grads": {name: {"sum": float(g.sum()), "sum_sq": float((g ** 2).sum()), "head": g[:NUM_HEAD].tolist()}
                      for name, g in grads.items()}}


def main() -> None:
    out = {"cases": {}}
    for name, options in CASES.items():
        out["cases"][name] = {"options": options, **step(options)}
    path = Path(__file__).with_name("step_reference.json")
    path.write_text(json.dumps(out, indent=1) + "\n")
    print(f"wrote {path}", file=sys.stderr)


if __name__ == "__main__":
    main()
