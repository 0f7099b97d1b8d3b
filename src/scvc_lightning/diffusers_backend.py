"""The one module that imports diffusers (the ``cosmos`` extra): Cosmos-Predict2's transformer, the Wan VAE, and
Cosmos3's omni transformer with the position helpers and text tokenizer its pipeline uses.

Everything Cosmos in the package (:class:`~scvc_lightning.denoisers.cosmos.CosmosPredict2Denoiser`,
:class:`~scvc_lightning.denoisers.cosmos3.Cosmos3Denoiser`, :class:`~scvc_lightning.wan.WanVAECodec`) gets its
diffusers classes here, at construction time, so importing
scvc_lightning never imports diffusers and a missing extra gives one message naming the install command.

Models come either from a config (random initialisation from a seed, nothing read or downloaded: the tiny CI
models) or from ``pretrained``, a local directory or a hub id the user names, through diffusers' own
``from_pretrained`` (a hub id downloads on the user's machine, as diffusers does; ``local_files_only`` forbids it).

diffusers' Cosmos transformer resizes its padding mask with torchvision when torchvision is installed. No build of
torchvision matches every torch (none loads against the CPU torch 2.13 of these machines), so where torchvision is
absent this module hands that module the one call it makes, a nearest-neighbour resize, done with torch's own
``interpolate`` (what torchvision's tensor resize runs for NEAREST).
"""

from __future__ import annotations

import contextlib
from types import ModuleType, SimpleNamespace
from typing import Any, Mapping

import torch

from scvc_lightning.errors import SCVCError

INSTALL_COMMAND = 'pip install "scvc-lightning[cosmos]"'
EDITABLE_INSTALL_COMMAND = 'pip install -e ".[cosmos]"'


class CosmosExtraMissing(SCVCError, ImportError):
    """diffusers (the ``cosmos`` extra) is not installed; the message names the install command."""


def require_diffusers(what: str) -> ModuleType:
    """The diffusers module, or :class:`CosmosExtraMissing` naming ``what`` needed it and how to install it."""
    try:
        import diffusers
    except ImportError as exc:
        raise CosmosExtraMissing(
            f"{what} needs the cosmos extra (diffusers 0.42 with Cosmos-Predict2's transformer and the Wan VAE), "
            f"which is not installed: {INSTALL_COMMAND} (from a source checkout: {EDITABLE_INSTALL_COMMAND})"
        ) from exc
    return diffusers


def _nearest_resize(image: torch.Tensor, size: list[int], interpolation: Any = None, **_: Any) -> torch.Tensor:
    """torchvision.transforms.functional.resize for NEAREST on a (..., H, W) tensor."""
    lead = image.shape[:-2]
    flat = image.reshape(-1, 1, *image.shape[-2:])
    out = torch.nn.functional.interpolate(flat, size=list(size), mode="nearest")
    return out.reshape(*lead, *out.shape[-2:])


_RESIZE_SHIM = SimpleNamespace(functional=SimpleNamespace(resize=_nearest_resize),
                               InterpolationMode=SimpleNamespace(NEAREST="nearest"))


def transformer_class() -> type:
    """diffusers' ``CosmosTransformer3DModel`` (Cosmos-Predict2's DiT), ready to run without torchvision."""
    diffusers = require_diffusers("CosmosPredict2Denoiser")
    from diffusers.models.transformers import transformer_cosmos

    if not hasattr(transformer_cosmos, "transforms"):  # torchvision absent: supply its nearest resize
        transformer_cosmos.transforms = _RESIZE_SHIM
    return diffusers.CosmosTransformer3DModel


def vae_class() -> type:
    """diffusers' ``AutoencoderKLWan`` (the Wan 2.1 VAE)."""
    return require_diffusers("WanVAECodec").AutoencoderKLWan


@contextlib.contextmanager
def _seeded(seed: int):
    """Draw a model's random initial weights from ``seed`` without touching the global RNG's stream."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        yield


def build_model(cls: type, config: Mapping[str, Any], seed: int) -> torch.nn.Module:
    """A randomly initialised diffusers model of ``config`` (its constructor arguments), weights drawn from ``seed``."""
    with _seeded(seed):
        return cls(**dict(config))


def load_pretrained(cls: type, pretrained: str, subfolder: str | None, local_files_only: bool) -> torch.nn.Module:
    """``cls.from_pretrained(pretrained, subfolder=...)`` in float32 (Lightning's precision plugin casts)."""
    kwargs: dict[str, Any] = {"torch_dtype": torch.float32, "local_files_only": local_files_only}
    if subfolder:
        kwargs["subfolder"] = subfolder
    try:
        return cls.from_pretrained(pretrained, **kwargs)
    except (OSError, ValueError) as exc:
        where = f"{pretrained}/{subfolder}" if subfolder else pretrained
        raise FileNotFoundError(
            f"cannot load {cls.__name__} from {where!r} ({type(exc).__name__}: {str(exc).splitlines()[0][:300]}); "
            "point `pretrained` at a diffusers model directory (the one holding config.json and the weights, or "
            "its parent with `subfolder`), e.g. a local copy of nvidia/Cosmos-Predict2-2B-Video2World"
        ) from exc


def cosmos3_transformer_class() -> type:
    """diffusers' ``Cosmos3OmniTransformer`` (Cosmos3's joint text / vision / action transformer)."""
    return require_diffusers("Cosmos3Denoiser").Cosmos3OmniTransformer


def cosmos3_position_ids() -> tuple[Any, Any]:
    """The 3D mRoPE position-id builders of diffusers' ``Cosmos3OmniPipeline``: (text tokens, VAE-grid tokens),
    ``get_3d_mrope_ids_text_tokens`` and ``get_3d_mrope_ids_vae_tokens``, the functions the pipeline lays its joint
    sequence out with."""
    require_diffusers("Cosmos3Denoiser")
    from diffusers.pipelines.cosmos import pipeline_cosmos3_omni as pipeline

    return pipeline.get_3d_mrope_ids_text_tokens, pipeline.get_3d_mrope_ids_vae_tokens


def load_tokenizer(path: str, local_files_only: bool = True) -> Any:
    """The pipeline's text tokenizer (``transformers.AutoTokenizer``) from a local directory, e.g. the
    ``text_tokenizer`` folder of a Cosmos3 pipeline; nothing downloads unless ``local_files_only`` is False."""
    require_diffusers("Cosmos3Denoiser")
    from transformers import AutoTokenizer

    try:
        return AutoTokenizer.from_pretrained(path, local_files_only=local_files_only)
    except (OSError, ValueError) as exc:
        raise FileNotFoundError(
            f"cannot load the Cosmos3 text tokenizer from {path!r} ({type(exc).__name__}: "
            f"{str(exc).splitlines()[0][:300]}); point `tokenizer` at the pipeline's text_tokenizer directory "
            "(e.g. a local copy of nvidia/Cosmos3-Nano/text_tokenizer)") from exc
