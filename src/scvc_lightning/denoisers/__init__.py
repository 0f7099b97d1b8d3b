"""Denoisers: the protocol any Cosmos-style network implements, a small reference network, and Cosmos-Predict2's
transformer through diffusers (the ``cosmos`` extra, imported only when one is built)."""

from scvc_lightning.denoisers.base import Conditioning, Denoiser
from scvc_lightning.denoisers.cosmos import CosmosPredict2Denoiser
from scvc_lightning.denoisers.reference import ReferenceDenoiser

__all__ = ["Conditioning", "CosmosPredict2Denoiser", "Denoiser", "ReferenceDenoiser"]
