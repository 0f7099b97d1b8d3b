"""``scvc report ghosting``: decoded future-scene predictions of two checkpoints under both views (paper Fig. 4).

For a few held-out pairs (split by episode), each row shows

    GT view A | ckpt A view A | ckpt B view A || GT view B | ckpt A view B | ckpt B view B

where view A is the pair's nominal camera (batch view 0) and view B its perturbed camera (view 1). Wrong-coordinate
consistency pulls the two views' future scenes toward their average (Proposition 2: the view difference shrinks to
1/(1+4 lambda)), so its predictions look ghosted, most visibly on the view far from nominal; a selective run keeps
view-specific futures.

Two ways to predict, both with one fixed noise draw shared by both views and both checkpoints:
- ``one-step`` (default): the x0 prediction ``denoise_pairs(batch, sigma, noise)`` at one ``sigma`` and one seeded
  noise tensor, exactly what the covariant guard measures at that grid point (deterministic, one forward);
- ``sampler``: the full deterministic sampler ``predict_latents(batch, view)`` with the initial noise drawn from a
  generator seeded the same for each view and checkpoint (the model's ``num_sample_steps`` unless ``--num-steps``).
The future-scene frame is decoded with the checkpoint's own codec (``codec.decode``).

Pair choice: ``largest`` (default) takes the held-out pairs whose two true future scenes differ most (where
ghosting is visible), ``first`` the first ones in index order.

Pixel layout of the PNG (so its size is known in advance): each image of H x W pixels is enlarged ``scale`` times
(nearest neighbour) to a tile of h = scale H by w = scale W; tiles are TILE_GAP pixels apart within a view group
and GROUP_GAP apart between the two groups, under a HEADER-pixel header, so the PNG is
``(HEADER + N h + (N - 1) TILE_GAP)`` tall and ``(6 w + 4 TILE_GAP + GROUP_GAP)`` wide for N pairs.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, Mapping, Sequence

import numpy as np
import torch

from scvc_lightning.data import schema

TILE_GAP = 4
GROUP_GAP = 16
HEADER = 54
DPI = 100
Mode = Literal["one-step", "sampler"]


@dataclass(frozen=True)
class GhostingPredictions:
    """uint8 images (N, V=2, 3, H, W): ground truth and each checkpoint's decoded future scene, with labels."""

    truth: np.ndarray
    predictions: list[np.ndarray]
    labels: list[str]
    keys: list[str]
    description: str


def future_scene_index(module) -> int:
    frames = [f.index for f in module.block_spec.frames if f.source == "future_scene"]
    if len(frames) != 1:
        raise ValueError(f"the BlockSpec has {len(frames)} future_scene frames; the ghosting figure needs exactly one")
    return frames[0]


def take_rows(batch: Mapping[str, Any], rows: Sequence[int]) -> dict[str, Any]:
    """The rows of a collated batch (tensors indexed on dim 0, lists picked)."""
    index = torch.as_tensor(list(rows), dtype=torch.long)
    return {k: v[index] if isinstance(v, torch.Tensor) else [v[i] for i in rows] if isinstance(v, list) else v
            for k, v in batch.items()}


def concat_batches(batches: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    first = batches[0]
    return {k: torch.cat([b[k] for b in batches]) if isinstance(first[k], torch.Tensor)
            else sum((list(b[k]) for b in batches), []) for k in first}


def heldout_pairs(shards: str | Path, num_pairs: int, select: Literal["largest", "first"] = "largest",
                  split: Literal["heldout", "train"] = "heldout") -> dict[str, Any]:
    """``num_pairs`` pair rows (``is_pair``) of the held-out stream as one batch, chosen by ``select``."""
    from scvc_lightning.data.datamodule import PairDataModule

    if num_pairs < 1:
        raise ValueError(f"num_pairs must be >= 1, got {num_pairs}")
    dm = PairDataModule(shards=str(shards), batch_size=16, heldout_batch_size=16, num_workers=0, shuffle_buffer=0)
    if split == "heldout":
        dm.setup("validate")
        loader = dm.val_dataloader()
        if isinstance(loader, list):
            raise ValueError(f"{shards} has no held-out shards; render held-out episodes (configs/render.yaml, "
                             "episodes.num_heldout) or pass --split train")
    else:
        dm.setup("fit")
        loader = dm.train_dataloader()
    pairs = [take_rows(b, b[schema.IS_PAIR].nonzero().flatten().tolist()) for b in loader]
    pairs = [p for p in pairs if p[schema.IS_PAIR].numel()]
    if not pairs:
        raise ValueError(f"no {split} pairs (rows with a perturbed view) in {shards}")
    batch = concat_batches(pairs)
    available = int(batch[schema.IS_PAIR].shape[0])
    if available < num_pairs:
        raise ValueError(f"{shards} has only {available} {split} pairs, fewer than --num-pairs {num_pairs}")
    if select == "first":
        rows = list(range(num_pairs))
    elif select == "largest":
        future = batch[schema.IMAGE_FUTURE].float()  # (B, V, 3, H, W)
        difference = (future[:, 0] - future[:, 1]).pow(2).flatten(1).sum(-1)  # (B,)
        rows = sorted(torch.argsort(difference, descending=True)[:num_pairs].tolist())
    else:
        raise ValueError(f"select must be 'largest' or 'first', got {select!r}")
    return take_rows(batch, rows)


def describe(module) -> str:
    """A short name of a checkpoint's arm: which frames carry consistency, and lambda."""
    objective = module.objective
    return f"{objective.frames}, lambda {objective.lambda_cv:g}"


@torch.no_grad()
def predict_future_scenes(module, batch: Mapping[str, Any], mode: Mode = "one-step", sigma: float = 1.0,
                          seed: int = 0, num_steps: int | None = None) -> np.ndarray:
    """Decoded future-scene predictions (N, 2, 3, H, W) uint8 of view 0 and view 1 under a fixed noise draw.

    The noise depends only on ``seed`` and the latent shape, so two checkpoints with the same layout get the
    same draw, and both views share it."""
    index = future_scene_index(module)
    batch = module.transfer_batch_to_device(dict(batch), module.device, 0)
    num_rows = int(batch[schema.IS_PAIR].shape[0])
    if mode == "one-step":
        if not sigma > 0:
            raise ValueError(f"sigma must be > 0, got {sigma}")
        shape = (num_rows, module.block_spec.num_frames, *module.assembler(batch).frame_shape)  # (N, T, C, h, w)
        noise = torch.randn(shape, generator=torch.Generator().manual_seed(seed)).to(module.device)
        out = module.denoise_pairs(batch, torch.full((num_rows,), float(sigma), device=module.device), noise)
        views = [out["denoised_0"][:, index], out["denoised_p"][:, index]]
    elif mode == "sampler":
        views = []
        for view in (0, 1):
            generator = torch.Generator(device=module.device).manual_seed(seed)  # same start for both views
            views.append(module.predict_latents(batch, view=view, generator=generator, num_steps=num_steps)[:, index])
    else:
        raise ValueError(f"mode must be 'one-step' or 'sampler', got {mode!r}")
    decoded = [module.codec.decode(v).cpu().numpy() for v in views]  # each (N, 3, H, W) uint8
    return np.stack(decoded, 1)


def ghosting_predictions(modules: Sequence[Any], batch: Mapping[str, Any], labels: Sequence[str] | None = None,
                         mode: Mode = "one-step", sigma: float = 1.0, seed: int = 0,
                         num_steps: int | None = None) -> GhostingPredictions:
    """Ground truth and each module's future-scene predictions for the same pairs and the same noise."""
    specs = {repr(m.block_spec.to_dict()) for m in modules}
    shapes = {tuple(m.assembler(batch).frame_shape) for m in modules}
    if len(specs) > 1 or len(shapes) > 1:
        raise ValueError("the checkpoints differ in BlockSpec or latent frame shape; a shared noise draw needs the "
                         "same layout (train both arms with the same block_spec and codec)")
    predictions = [predict_future_scenes(m, batch, mode, sigma, seed, num_steps) for m in modules]
    truth = batch[schema.IMAGE_FUTURE].cpu().numpy()  # (N, V, 3, H, W) uint8
    how = (f"one-step x0 at sigma={sigma:g}" if mode == "one-step"
           else f"sampler, {num_steps or modules[0].num_sample_steps} steps")
    return GhostingPredictions(truth=truth, predictions=predictions,
                               labels=list(labels) if labels else [describe(m) for m in modules],
                               keys=list(batch.get(schema.KEY, [])), description=f"{how}, shared noise seed {seed}")


def figure_size(num_pairs: int, image_height: int, image_width: int, scale: int) -> tuple[int, int]:
    """(height, width) in pixels of the PNG (module docstring)."""
    h, w = scale * image_height, scale * image_width
    return HEADER + num_pairs * h + (num_pairs - 1) * TILE_GAP, 6 * w + 4 * TILE_GAP + GROUP_GAP


def _column_offsets(w: int) -> list[int]:
    offsets, x = [], 0
    for col in range(6):
        offsets.append(x)
        x += w + (GROUP_GAP if col == 2 else TILE_GAP)
    return offsets


def ghosting_canvas(preds: GhostingPredictions, scale: int) -> np.ndarray:
    """The tiles on a white (height, width, 3) uint8 canvas, header rows left blank."""
    if len(preds.predictions) != 2:
        raise ValueError(f"the figure compares two checkpoints, got {len(preds.predictions)}")
    if scale < 1:
        raise ValueError(f"scale must be >= 1, got {scale}")
    num_pairs, _, _, height, width = preds.truth.shape
    canvas = np.full((*figure_size(num_pairs, height, width, scale), 3), 255, dtype=np.uint8)
    h, w = scale * height, scale * width
    xs = _column_offsets(w)
    for row in range(num_pairs):
        y = HEADER + row * (h + TILE_GAP)
        for view in (0, 1):
            images = [preds.truth[row, view], preds.predictions[0][row, view], preds.predictions[1][row, view]]
            for j, image in enumerate(images):
                tile = image.transpose(1, 2, 0).repeat(scale, 0).repeat(scale, 1)  # (h, w, 3)
                x = xs[3 * view + j]
                canvas[y:y + h, x:x + w] = tile
    return canvas


def write_ghosting_figure(preds: GhostingPredictions, out: Path | str, scale: int = 3) -> Path:
    """Write the PNG (exact size :func:`figure_size`) with column headers naming the checkpoints."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    out = Path(out)
    if out.suffix.lower() != ".png":
        raise ValueError(f"--out must end in .png, got {out.name!r}")
    canvas = ghosting_canvas(preds, scale)
    height, width = canvas.shape[:2]
    w = scale * preds.truth.shape[-1]
    fig = Figure(figsize=(width / DPI, height / DPI), dpi=DPI)
    FigureCanvasAgg(fig)
    fig.figimage(canvas, xo=0, yo=0, origin="upper")
    xs = _column_offsets(w)

    def text(x: float, y_from_top: float, s: str, **kw) -> None:
        fig.text(x / width, 1.0 - y_from_top / height, s, ha="center", va="center", fontsize=7, **kw)

    text(width / 2, 8, f"A = {preds.labels[0]}   |   B = {preds.labels[1]}   ({preds.description})")
    for view, name in ((0, "view A (nominal camera)"), (1, "view B (perturbed camera)")):
        text((xs[3 * view] + xs[3 * view + 2] + w) / 2, 25, name, weight="bold")
        for j, col in enumerate(("ground truth", "ckpt A", "ckpt B")):
            text(xs[3 * view + j] + w / 2, 42, col)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=DPI)
    return out
