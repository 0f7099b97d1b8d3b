"""The method's premise, measured: is the invariant block's conditional mean the same from both views?

SCVC assumes that the action chunk (future proprio, value) a state calls for does not depend on the camera. A
network that sees one view predicts, at best, the conditional mean of the target given that view: m0 from the
nominal camera, mp from the perturbed one. When the perturbed view tells less (a 64 px image from 60 degrees away
shows the cube less clearly), m0 != mp although the target is the same, and Lemma 1 / Proposition 2 with m_v in
place of the targets says what the consistency term then does to the pointwise optimum of each branch:

    D0* - Dp* = (m0 - mp) / (1 + 4 lambda)          the cross-view gap shrinks
    D0* - m0  = -2 lambda / (1 + 4 lambda) (m0 - mp)  the nominal branch moves toward the perturbed view's mean

(0.44 of the gap at lambda 2, 0.14 at lambda 0.1): the nominal policy inherits the perturbed view's uncertainty.

:func:`measure` evaluates a control checkpoint (lambda 0, the estimate of m0 and mp) and, optionally, method
checkpoints trained from the same reference, on same-state pairs at the sampler's noise levels (the training
schedule's quantiles over the sampling range, as the guard), one seeded noise draw per pair and level shared by the
views and the checkpoints. Per level it reports, for the action chunk in raw units: each view's error of the
control, the control's cross-view gap, the premise ratio gap / error (0 when the premise holds; about 1 or more
when the views disagree as much as they err), and per method checkpoint the measured shift of the nominal branch
regressed on the predicted one (slope 1 when Lemma 1's pointwise optimum is reached, 0 when the term did nothing
to the nominal branch) and the gap ratio against 1 / (1 + 4 lambda).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence

import torch

from scvc_lightning.seeding import derive_seed


@dataclass
class PremiseRow:
    sigma: float
    num_pairs: int
    error_nominal: float  # mean |D0 - a| of the control, raw action units
    error_perturbed: float  # mean |Dp - a|
    gap: float  # mean |D0 - Dp| of the control
    premise_ratio: float  # gap / error_nominal
    methods: dict[str, dict[str, float]] = field(default_factory=dict)  # lambda -> measured vs predicted


def lemma_shift(lam: float) -> float:
    """The fraction of the control's cross-view gap by which Lemma 1 moves the nominal branch: 2l / (1 + 4l)."""
    return 2.0 * lam / (1.0 + 4.0 * lam)


def pair_batches(shards: str | Path, split: str, num_pairs: int, batch_size: int = 16) -> list[dict[str, Any]]:
    """Up to ``num_pairs`` pair rows of ``split`` (``train``: the pairs the consistency term acted on;
    ``heldout``: pairs under held-out cameras), in batches, in a fixed order."""
    from scvc_lightning.data import schema
    from scvc_lightning.data.datamodule import PairDataModule
    from scvc_lightning.report.ghosting import take_rows

    dm = PairDataModule(shards=str(shards), batch_size=batch_size, heldout_batch_size=batch_size, num_workers=0,
                        shuffle_buffer=64, seed=0)
    dm.setup("fit" if split == "train" else "validate")
    loader = dm.train_dataloader() if split == "train" else dm.val_dataloader()
    if isinstance(loader, list):
        raise ValueError(f"{shards} has no {split} shards")
    out, count = [], 0
    for batch in loader:
        rows = batch[schema.IS_PAIR].nonzero().flatten().tolist()[: num_pairs - count]
        if rows:
            out.append(take_rows(batch, rows))
            count += len(rows)
        if count >= num_pairs:
            break
    if not out:
        raise ValueError(f"no {split} pairs (rows with a perturbed view) in {shards}")
    return out


@torch.no_grad()
def _actions(module: Any, batch: Mapping[str, Any], sigma: float, noise: torch.Tensor) -> tuple[torch.Tensor, ...]:
    from scvc_lightning.data import schema

    out = module.denoise_pairs(batch, torch.full((noise.shape[0],), sigma), noise)
    asm = module.assembler(batch)
    shape = tuple(batch[schema.ACTIONS].shape[1:])
    return (asm.read_vector(out["denoised_0"], "action", shape), asm.read_vector(out["denoised_p"], "action", shape),
            batch[schema.ACTIONS].float())


def measure(control: str | Path, shards: str | Path, *, methods: Mapping[float, str | Path] | None = None,
            split: str = "train", num_pairs: int = 128, sigmas: Sequence[float] | None = None,
            seed: int = 0) -> list[PremiseRow]:
    """The premise and Lemma 1's prediction at each noise level (module docstring)."""
    from scvc_lightning.module import SCVCModule

    control_module = SCVCModule.load_for_inference(str(control))
    method_modules = {float(lam): SCVCModule.load_for_inference(str(path)) for lam, path in (methods or {}).items()}
    if sigmas is None:
        sigmas = control_module.noise_schedule.quantile_grid(8, num_frames=control_module.block_spec.num_frames)
    batches = pair_batches(shards, split, num_pairs)
    rows = []
    for level, sigma in enumerate(sigmas):
        sums = {"e0": 0.0, "ep": 0.0, "gap": 0.0, "n": 0}
        shift: dict[float, dict[str, float]] = {lam: {"xy": 0.0, "xx": 0.0, "gap": 0.0} for lam in method_modules}
        for index, batch in enumerate(batches):
            frame = control_module.assembler(batch).assemble(
                batch, torch.zeros(batch["is_pair"].shape[0], dtype=torch.long),
                torch.arange(batch["is_pair"].shape[0]))
            generator = torch.Generator().manual_seed(derive_seed(seed, "premise", level, index))
            noise = torch.randn(frame.shape, generator=generator)
            d0, dp, truth = _actions(control_module, batch, float(sigma), noise)
            sums["e0"] += float((d0 - truth).abs().mean(dim=(1, 2)).sum())
            sums["ep"] += float((dp - truth).abs().mean(dim=(1, 2)).sum())
            sums["gap"] += float((d0 - dp).abs().mean(dim=(1, 2)).sum())
            sums["n"] += int(d0.shape[0])
            predicted = -(d0 - dp)  # the direction Lemma 1 moves the nominal branch, per unit of 2l / (1 + 4l)
            for lam, module in method_modules.items():
                m0, mp, _ = _actions(module, batch, float(sigma), noise)
                shift[lam]["xy"] += float(((m0 - d0) * predicted).sum())
                shift[lam]["xx"] += float((predicted * predicted).sum())
                shift[lam]["gap"] += float((m0 - mp).abs().mean(dim=(1, 2)).sum())
        n = sums["n"]
        row = PremiseRow(float(sigma), n, sums["e0"] / n, sums["ep"] / n, sums["gap"] / n,
                         sums["gap"] / max(sums["e0"], 1e-12))
        for lam, s in shift.items():
            measured = s["xy"] / max(s["xx"], 1e-24)  # regression slope of the nominal branch's shift
            row.methods[f"{lam:g}"] = {"shift_measured": measured, "shift_predicted": lemma_shift(lam),
                                       "gap_ratio_measured": (s["gap"] / n) / max(row.gap, 1e-12),
                                       "gap_ratio_predicted": 1.0 / (1.0 + 4.0 * lam)}
        rows.append(row)
    return rows


def table(rows: Sequence[PremiseRow]) -> str:
    lams = sorted({lam for r in rows for lam in r.methods}, key=float)
    head = "| sigma | pairs | control error, nominal | perturbed | cross-view gap | gap / error |" + "".join(
        f" lambda {lam}: shift measured (predicted) | gap ratio measured (predicted) |" for lam in lams)
    lines = [head, "|" + "---:|" * (6 + 2 * len(lams))]
    for r in rows:
        cells = [f"{r.sigma:g}", str(r.num_pairs), f"{r.error_nominal:.4f}", f"{r.error_perturbed:.4f}",
                 f"{r.gap:.4f}", f"{r.premise_ratio:.2f}"]
        for lam in lams:
            m = r.methods[lam]
            cells += [f"{m['shift_measured']:.3f} ({m['shift_predicted']:.3f})",
                      f"{m['gap_ratio_measured']:.3f} ({m['gap_ratio_predicted']:.3f})"]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def as_json(rows: Sequence[PremiseRow]) -> list[dict[str, Any]]:
    return [asdict(r) for r in rows]
