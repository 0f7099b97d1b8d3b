"""The released Cosmos Policy as an ``scvc fit``-style checkpoint, so that ``scvc eval`` runs it as it is.

``scvc eval`` evaluates checkpoints written by ``scvc fit``: the weights, the hyper-parameters that rebuild the
network, and the ``scvc`` entry (block spec, normalisation statistics, latent frame shape, vector shapes, sampler
range, what it was trained on). The released checkpoint has none of that besides the DiT weights. This module
writes it without a training step: the model is built from a fit config exactly as ``scvc fit`` builds it
(LightningCLI over :class:`~scvc_lightning.module.SCVCModule`; the config names the converted transformer
directory, ``scvc convert cosmos-policy``), the normalisation comes from the release's statistics file
(``data.normalization``), the frame shape from the image size through the codec, the vector shapes from the
statistics (7 actions, 9-d proprio) and the chunk (16), and what it was trained on from the text cache: the
LIBERO-Plus base tasks whose instructions the cache holds (the release trained on all four suites).

    from scvc_lightning.convert.policy_checkpoint import write_policy_checkpoint
    write_policy_checkpoint(["--config", "configs/method.yaml", "--config", "configs/cosmos/policy_libero.yaml",
                             "--trainer.accelerator", "cpu", "--trainer.devices", "1", "--trainer.strategy", "auto"],
                            "models/cosmos_policy_libero.ckpt")

The checkpoint loads with ``weights_only=True`` (``SCVCModule.load_for_inference``, ``SCVCPolicy.from_checkpoint``);
its weights are the converted directory's, bit for bit.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Sequence

import torch

from scvc_lightning.errors import SCVCError

RELEASE_KEY = "scvc_release"  # top level: where the weights came from (the converted directory's provenance)


class PolicyCheckpointError(SCVCError, ValueError):
    """A fit config that cannot be written as a policy checkpoint; the message names the setting and the fix."""


def trained_on_release(text_cache: Any, image_size: int, layout: Sequence[str]) -> Any:
    """:class:`~scvc_lightning.checkpoints.TrainedOn` of the release: LIBERO scenes, the base tasks of the camera
    track whose instruction the cache holds (None: no cache, nothing recorded)."""
    from scvc_lightning.checkpoints import LIBERO, TrainedOn

    if text_cache is None:
        return None
    from scvc_lightning.sim.liberoplus.tasks import catalogue, instruction

    known = set(text_cache.instructions)
    tasks = {t.base_task: (instruction(t.base_task),) for t in catalogue().base_tasks()
             if instruction(t.base_task) in known}
    return TrainedOn(LIBERO, tasks, (int(image_size), int(image_size)), tuple(layout)) if tasks else None


def write_policy_checkpoint(fit_args: Sequence[str], out: str | Path, *, image_size: int = 224,
                            chunk_size: int = 16, overwrite: bool = False) -> dict[str, Any]:
    """Build the model of ``fit_args`` (``scvc fit`` arguments, without the subcommand) and write it to ``out``
    as a policy checkpoint; returns a summary (shapes, statistics file, parameter count, trained-on tasks)."""
    from scvc_lightning.data import schema
    from scvc_lightning.lightning_cli import lightning_cli

    out = Path(out)
    if out.exists() and not overwrite:
        raise PolicyCheckpointError(f"{out} exists; pass overwrite=True to replace it")
    cli = lightning_cli(list(fit_args), run=False)
    module, data = cli.model, cli.datamodule
    if getattr(data, "normalization", None) is None:
        raise PolicyCheckpointError("the fit config has no data.normalization: the released weights were trained in "
                                    "the units of the release's libero_dataset_statistics.json; set "
                                    "data.normalization to it")
    module.set_normalization(data.normalization_stats())
    normalizer = module.normalizer
    action_dim = int(normalizer.low[schema.ACTIONS].shape[0])
    proprio_dim = int(normalizer.low[schema.PROPRIO].shape[0])
    module.vector_shapes = {schema.PROPRIO: (proprio_dim,), schema.PROPRIO_FUTURE: (proprio_dim,),
                            schema.ACTIONS: (int(chunk_size), action_dim), schema.VALUE: (1,)}
    module.frame_shape = tuple(int(v) for v in module.codec.latent_shape(int(image_size), int(image_size)))
    check = getattr(module.denoiser, "check_latents", None)
    if check is not None:
        check(module.block_spec.num_frames, module.frame_shape)
    text = getattr(data, "text", None)
    module.trained_on = trained_on_release(None if text is None else text.cache, image_size,
                                           [f.name for f in module.block_spec.frames])
    import lightning

    checkpoint: dict[str, Any] = {"state_dict": module.state_dict(), "hyper_parameters": dict(module.hparams),
                                  "pytorch-lightning_version": lightning.__version__, "epoch": 0, "global_step": 0}
    module.on_save_checkpoint(checkpoint)
    pretrained = getattr(module.denoiser, "config", {}).get("_name_or_path")
    checkpoint[RELEASE_KEY] = {"fit_args": list(fit_args), "image_size": int(image_size),
                               "normalization": str(data.normalization), "denoiser": pretrained}
    out.parent.mkdir(parents=True, exist_ok=True)
    partial = out.with_name(out.name + ".partial")
    torch.save(checkpoint, partial)
    partial.replace(out)
    return {"path": str(out), "frame_shape": list(module.frame_shape), "layout": [f.name for f in
                                                                                 module.block_spec.frames],
            "vector_shapes": {k: list(v) for k, v in module.vector_shapes.items()},
            "normalization": str(data.normalization),
            "num_parameters": sum(p.numel() for p in module.denoiser.parameters()),
            "trained_on_tasks": sorted(module.trained_on.tasks) if module.trained_on is not None else []}
