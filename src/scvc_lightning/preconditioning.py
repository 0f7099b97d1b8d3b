"""Denoiser parameterisations: EDM's preconditioning and Cosmos-Predict2's rectified flow, as one choice.

Both write the x0 prediction of a network F as ``D(x; sigma) = c_skip x + c_out F(c_in x, c_noise)`` over the
same noisy latents ``x = x0 + sigma n`` (sigma per sample (B,) or per frame (B, T)), so the objective, the
samplers and the guard work in sigma for both; only the four coefficients, the loss weight and the defaults
differ:

- :class:`EDMPreconditioning` (Karras et al. 2022, Table 1): ``c_skip = sd^2 / (sigma^2 + sd^2)``,
  ``c_out = sigma sd / sqrt(sigma^2 + sd^2)``, ``c_in = 1 / sqrt(sigma^2 + sd^2)``, ``c_noise = ln(sigma) / 4``,
  ``w = (sigma^2 + sd^2) / (sigma sd)^2``; the package's default, exactly :mod:`scvc_lightning.edm`.
- :class:`RectifiedFlowPreconditioning` (Cosmos-Predict2, as diffusers' ``Cosmos2VideoToWorldPipeline`` runs it):
  with ``t = sigma / (sigma + 1)``, ``c_in = 1 - t`` (so ``c_in x = (1 - t) x0 + t n``, the straight path),
  ``c_skip = 1 - t``, ``c_out = -t`` (F predicts the velocity ``n - x0``), ``c_noise = t`` and sigma_data 1.
  The loss weight is Predict2's training weight, EDM's form at sigma_data 1: ``w = (sigma^2 + 1) / sigma^2``.

The consistency objective multiplies its supervised and consistency sums by the same ``w(sigma)`` of a pair, so
Lemma 1 and its exact normalisation hold under either (``scvc verify shrinkage --tier 1 --preconditioning ...``).
"""

from __future__ import annotations

import torch

from scvc_lightning import edm


class Preconditioning:
    """The coefficients of ``D = c_skip x + c_out F(c_in x, c_noise)``, the loss weight and the defaults that go
    with them. Subclasses implement the five functions of ``sigma`` (any shape; they broadcast elementwise)."""

    name: str = ""
    sigma_data: float = 1.0
    default_sampler: str = "heun"  # SCVCModule's sampler when the config does not name one

    def c_skip(self, sigma: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def c_out(self, sigma: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def c_in(self, sigma: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def c_noise(self, sigma: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def loss_weight(self, sigma: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def default_schedule(self) -> edm.NoiseSchedule:
        """The training noise levels this parameterisation was published with (SelectiveConsistency's default)."""
        raise NotImplementedError

    def with_sigma_data(self, sigma_data: float) -> "Preconditioning":
        """The same parameterisation for data of another spread (the reference network's vector frames)."""
        raise NotImplementedError

    def precondition(self, network, x_sigma: torch.Tensor, sigma: torch.Tensor, **kwargs) -> torch.Tensor:
        """``c_skip x + c_out F(c_in x, c_noise)`` for a raw network ``F(x_in, c_noise, **kwargs)``; ``sigma`` (B,)
        or (B, T), expanded against ``x_sigma`` (B, T, ...)."""
        s = edm.expand_like(sigma, x_sigma)
        raw = network(self.c_in(s) * x_sigma, self.c_noise(sigma), **kwargs)
        return self.c_skip(s) * x_sigma + self.c_out(s) * raw

    def __eq__(self, other: object) -> bool:
        return type(self) is type(other) and self.sigma_data == other.sigma_data  # type: ignore[attr-defined]

    def __hash__(self) -> int:
        return hash((type(self).__name__, self.sigma_data))


class EDMPreconditioning(Preconditioning):
    """EDM's preconditioning (Karras et al. 2022, Table 1), through the functions of :mod:`scvc_lightning.edm`.

    Args:
        sigma_data: the data standard deviation (the package's default 0.5).
    """

    name = "edm"
    # EDM's Algorithm 1 is Heun; Euler measured better here (SCVCModule's sampler docstring, docs/results.md)
    default_sampler = "euler"

    def __init__(self, sigma_data: float = 0.5) -> None:
        if not sigma_data > 0:
            raise ValueError(f"EDMPreconditioning: sigma_data must be > 0, got {sigma_data}")
        self.sigma_data = float(sigma_data)

    def c_skip(self, sigma: torch.Tensor) -> torch.Tensor:
        return edm.c_skip(sigma, self.sigma_data)

    def c_out(self, sigma: torch.Tensor) -> torch.Tensor:
        return edm.c_out(sigma, self.sigma_data)

    def c_in(self, sigma: torch.Tensor) -> torch.Tensor:
        return edm.c_in(sigma, self.sigma_data)

    def c_noise(self, sigma: torch.Tensor) -> torch.Tensor:
        return edm.c_noise(sigma)

    def loss_weight(self, sigma: torch.Tensor) -> torch.Tensor:
        return edm.loss_weight(sigma, self.sigma_data)

    def default_schedule(self) -> edm.NoiseSchedule:
        return edm.LogNormalSchedule()  # ln(sigma) ~ N(-1.2, 1.2^2)

    def with_sigma_data(self, sigma_data: float) -> "EDMPreconditioning":
        return EDMPreconditioning(sigma_data)

    def __repr__(self) -> str:
        return f"EDMPreconditioning(sigma_data={self.sigma_data})"


class RectifiedFlowPreconditioning(Preconditioning):
    """Cosmos-Predict2's rectified-flow parameterisation in sigma (module docstring); sigma_data is 1 by
    construction. Its defaults are Predict2's: training levels ln(sigma) ~ N(0, 1) times sqrt(number of latent
    frames), and the Euler sampler of ``Cosmos2VideoToWorldPipeline``."""

    name = "rectified_flow"
    default_sampler = "euler"

    def __init__(self) -> None:
        self.sigma_data = 1.0

    @staticmethod
    def t(sigma: torch.Tensor) -> torch.Tensor:
        """The flow time ``t = sigma / (sigma + 1)`` in [0, 1)."""
        return sigma / (sigma + 1)

    def c_skip(self, sigma: torch.Tensor) -> torch.Tensor:
        return 1 - self.t(sigma)

    def c_out(self, sigma: torch.Tensor) -> torch.Tensor:
        return -self.t(sigma)

    def c_in(self, sigma: torch.Tensor) -> torch.Tensor:
        return 1 - self.t(sigma)

    def c_noise(self, sigma: torch.Tensor) -> torch.Tensor:
        return self.t(sigma)

    def loss_weight(self, sigma: torch.Tensor) -> torch.Tensor:
        return edm.loss_weight(sigma, 1.0)

    def default_schedule(self) -> edm.NoiseSchedule:
        return edm.LogNormalSchedule(p_mean=0.0, p_std=1.0, frame_scaling=True)

    def with_sigma_data(self, sigma_data: float) -> "RectifiedFlowPreconditioning":
        if float(sigma_data) != 1.0:
            raise ValueError(f"the rectified-flow parameterisation has sigma_data 1 by construction, got "
                             f"{sigma_data}; leave vector_sigma_data / sigma_data unset (null) under it")
        return self

    def __repr__(self) -> str:
        return "RectifiedFlowPreconditioning()"


# Names for command-line choices (``scvc verify shrinkage --preconditioning``); configs name the classes.
PARAMETERISATIONS: dict[str, type[Preconditioning]] = {"edm": EDMPreconditioning,
                                                       "rectified_flow": RectifiedFlowPreconditioning}


def by_name(name: str) -> Preconditioning:
    """The default instance of a parameterisation named in :data:`PARAMETERISATIONS`."""
    if name not in PARAMETERISATIONS:
        raise ValueError(f"unknown parameterisation {name!r}; choose from {sorted(PARAMETERISATIONS)}")
    return PARAMETERISATIONS[name]()
