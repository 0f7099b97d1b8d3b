"""Denoisers: the protocol any Cosmos-style network implements, a small reference network, and Cosmos-Predict2's and
Cosmos3's transformers through diffusers (the ``cosmos`` extra, imported only when one is built)."""

from scvc_lightning.denoisers.base import Conditioning, Denoiser
from scvc_lightning.denoisers.cosmos import CosmosPredict2Denoiser
from scvc_lightning.denoisers.cosmos3 import Cosmos3Denoiser
from scvc_lightning.denoisers.reference import ReferenceDenoiser

__all__ = ["Conditioning", "Cosmos3Denoiser", "CosmosPredict2Denoiser", "Denoiser", "ReferenceDenoiser"]
