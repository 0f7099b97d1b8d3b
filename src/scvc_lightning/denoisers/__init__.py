"""Denoisers: the protocol any Cosmos-style network implements, and a small reference network."""

from scvc_lightning.denoisers.base import Conditioning, Denoiser
from scvc_lightning.denoisers.reference import ReferenceDenoiser

__all__ = ["Conditioning", "Denoiser", "ReferenceDenoiser"]
