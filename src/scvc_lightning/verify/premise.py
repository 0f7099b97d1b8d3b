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
to the nominal branch) and the gap ratio against 1 / (1 + 4 lambda). With ``by``, the same per quantile group of
the pairs' perturbation along one camera parameter: where (for which cameras) the premise holds better.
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
    group: str = "all"  # the pairs measured: all, or a range of one camera parameter's perturbation (``by``)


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


def camera_deviation(batch: Mapping[str, Any], field: str) -> torch.Tensor:
    """|perturbed - nominal| of one LIBERO-Plus camera parameter (``schema.CAMERA_FIELDS``) per pair row."""
    from scvc_lightning.data import schema

    if field not in schema.CAMERA_FIELDS:
        raise ValueError(f"--by {field!r}: not a camera parameter; choose one of {', '.join(schema.CAMERA_FIELDS)}")
    index = schema.CAMERA_FIELDS.index(field)
    cameras = batch[schema.CAMERA]
    return (cameras[:, 1, index] - cameras[:, 0, index]).abs().float()


def perturbation_groups(deviation: torch.Tensor, by: str, bins: int) -> list[tuple[str, torch.Tensor]]:
    """Up to ``bins`` groups of pairs of about equal size by their perturbation ``deviation``: (label, mask).

    Cut at the quantiles of ``deviation``; where values tie (many pairs leave a parameter at nominal), equal cuts
    merge, so fewer groups come back, each labelled with the range its pairs actually span."""
    if bins < 1:
        raise ValueError(f"--bins must be >= 1, got {bins}")
    values = deviation.double()
    cuts = torch.unique(torch.quantile(values, torch.linspace(0, 1, bins + 1, dtype=torch.float64))[1:-1])
    member = torch.bucketize(values, cuts)  # group k: cuts[k - 1] < d <= cuts[k] (ties at nominal: group 0)
    groups = []
    for k in range(len(cuts) + 1):
        mask = member == k
        if bool(mask.any()):
            low, high = float(values[mask].min()), float(values[mask].max())
            span = f"{low:.3g}" if low == high else f"{low:.3g}-{high:.3g}"
            groups.append((f"|{by}| {span}", mask))
    return groups


def measure(control: str | Path, shards: str | Path, *, methods: Mapping[float, str | Path] | None = None,
            split: str = "train", num_pairs: int = 128, sigmas: Sequence[float] | None = None,
            seed: int = 0, by: str | None = None, bins: int = 4) -> list[PremiseRow]:
    """The premise and Lemma 1's prediction at each noise level (module docstring).

    With ``by`` (a camera parameter), each level also gets one row per quantile group of the pairs' perturbation
    along that parameter (``group`` names its range), from the same pairs and noise draws as the level's ``all``
    row: where the premise holds better, the gap / error ratio of that group is lower."""
    from scvc_lightning.module import SCVCModule

    control_module = SCVCModule.load_for_inference(str(control))
    method_modules = {float(lam): SCVCModule.load_for_inference(str(path)) for lam, path in (methods or {}).items()}
    if sigmas is None:
        sigmas = control_module.noise_schedule.quantile_grid(8, num_frames=control_module.block_spec.num_frames)
    batches = pair_batches(shards, split, num_pairs)
    groups: list[tuple[str, torch.Tensor]] = []
    if by is not None:
        groups = perturbation_groups(torch.cat([camera_deviation(b, by) for b in batches]), by, bins)
    rows = []
    for level, sigma in enumerate(sigmas):
        stats: dict[str, list[torch.Tensor]] = {"e0": [], "ep": [], "gap": []}
        for lam in method_modules:
            stats.update({f"xy{lam}": [], f"xx{lam}": [], f"gap{lam}": []})
        for index, batch in enumerate(batches):
            frame = control_module.assembler(batch).assemble(
                batch, torch.zeros(batch["is_pair"].shape[0], dtype=torch.long),
                torch.arange(batch["is_pair"].shape[0]))
            generator = torch.Generator().manual_seed(derive_seed(seed, "premise", level, index))
            noise = torch.randn(frame.shape, generator=generator)
            d0, dp, truth = _actions(control_module, batch, float(sigma), noise)
            stats["e0"].append((d0 - truth).abs().mean(dim=(1, 2)))
            stats["ep"].append((dp - truth).abs().mean(dim=(1, 2)))
            stats["gap"].append((d0 - dp).abs().mean(dim=(1, 2)))
            predicted = -(d0 - dp)  # the direction Lemma 1 moves the nominal branch, per unit of 2l / (1 + 4l)
            for lam, module in method_modules.items():
                m0, mp, _ = _actions(module, batch, float(sigma), noise)
                stats[f"xy{lam}"].append(((m0 - d0) * predicted).sum(dim=(1, 2)))
                stats[f"xx{lam}"].append((predicted * predicted).sum(dim=(1, 2)))
                stats[f"gap{lam}"].append((m0 - mp).abs().mean(dim=(1, 2)))
        per_pair = {k: torch.cat(v).double() for k, v in stats.items()}
        everyone = torch.ones_like(per_pair["e0"], dtype=torch.bool)
        for name, mask in [("all", everyone)] + groups:
            rows.append(_row(float(sigma), name, {k: v[mask] for k, v in per_pair.items()}, method_modules))
    return rows


def _row(sigma: float, group: str, pairs: Mapping[str, torch.Tensor], methods: Mapping[float, Any]) -> PremiseRow:
    n = int(pairs["e0"].numel())
    e0, ep, gap = (float(pairs[k].sum()) / n for k in ("e0", "ep", "gap"))
    row = PremiseRow(sigma, n, e0, ep, gap, gap / max(e0, 1e-12), group=group)
    for lam in methods:
        measured = float(pairs[f"xy{lam}"].sum()) / max(float(pairs[f"xx{lam}"].sum()), 1e-24)  # regression slope
        row.methods[f"{lam:g}"] = {"shift_measured": measured, "shift_predicted": lemma_shift(lam),
                                   "gap_ratio_measured": (float(pairs[f"gap{lam}"].sum()) / n) / max(gap, 1e-12),
                                   "gap_ratio_predicted": 1.0 / (1.0 + 4.0 * lam)}
    return row


def table(rows: Sequence[PremiseRow]) -> str:
    lams = sorted({lam for r in rows for lam in r.methods}, key=float)
    grouped = any(r.group != "all" for r in rows)
    head = ("| sigma |" + (" pairs measured |" if grouped else "")
            + " pairs | control error, nominal | perturbed | cross-view gap | gap / error |"
            + "".join(f" lambda {lam}: shift measured (predicted) | gap ratio measured (predicted) |" for lam in lams))
    lines = [head, "|" + "---:|" * (6 + grouped + 2 * len(lams))]
    for r in rows:
        cells = [f"{r.sigma:g}", *([r.group] if grouped else []), str(r.num_pairs), f"{r.error_nominal:.4f}",
                 f"{r.error_perturbed:.4f}", f"{r.gap:.4f}", f"{r.premise_ratio:.2f}"]
        for lam in lams:
            m = r.methods[lam]
            cells += [f"{m['shift_measured']:.3f} ({m['shift_predicted']:.3f})",
                      f"{m['gap_ratio_measured']:.3f} ({m['gap_ratio_predicted']:.3f})"]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def as_json(rows: Sequence[PremiseRow]) -> list[dict[str, Any]]:
    return [asdict(r) for r in rows]
