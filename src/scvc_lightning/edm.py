"""EDM preconditioning, training noise schedules and loss weight (Karras et al., 2022, Table 1).

Pure functions of ``sigma`` that broadcast against latents (B, T, C, H, W): ``sigma`` is either one level per
sample (B,) or one level per frame (B, T). Per-frame levels are how clean conditioning frames enter a network
(their own, near-zero level, as Cosmos-Predict2 feeds them), while the generated frames of a sample share one.

Two training schedules (:class:`LogNormalSchedule`, EDM's; :class:`HybridSchedule`, Cosmos Policy's) draw the
per-sample level, and each says which range a sampler should cover (:meth:`NoiseSchedule.sampling_range`).
"""

from __future__ import annotations

import math
import torch


def expand_like(sigma: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    """(B,) -> (B, 1, 1, ...) or (B, T) -> (B, T, 1, ...) to broadcast against ``like``: the one per-sample
    (or per-frame) noise-level reshape."""
    return sigma.reshape(*sigma.shape, *([1] * (like.dim() - sigma.dim())))


def frame_sigma(sigma: torch.Tensor, conditioning_mask: torch.Tensor, sigma_conditioning: float) -> torch.Tensor:
    """Per-frame noise levels (B, T): ``sigma`` (B,) on generated frames, ``sigma_conditioning`` on the clean ones.

    ``conditioning_mask`` is (T,) or, when the clean frames differ per row (rollout rows whose actions are
    conditioning), (B, T)."""
    mask = conditioning_mask.to(sigma.device)
    if mask.dim() == 1:
        mask = mask.expand(sigma.shape[0], -1)
    return torch.where(mask, torch.full_like(sigma[:, None].expand(mask.shape), float(sigma_conditioning)),
                       sigma[:, None].expand(mask.shape))


def c_skip(sigma: torch.Tensor, sigma_data: float) -> torch.Tensor:
    return sigma_data**2 / (sigma**2 + sigma_data**2)


def c_out(sigma: torch.Tensor, sigma_data: float) -> torch.Tensor:
    return sigma * sigma_data / (sigma**2 + sigma_data**2).sqrt()


def c_in(sigma: torch.Tensor, sigma_data: float) -> torch.Tensor:
    return 1.0 / (sigma**2 + sigma_data**2).sqrt()


def c_noise(sigma: torch.Tensor) -> torch.Tensor:
    return sigma.log() / 4.0


def loss_weight(sigma: torch.Tensor, sigma_data: float) -> torch.Tensor:
    """w(sigma) = (sigma^2 + sigma_data^2) / (sigma sigma_data)^2, which makes the effective target unit-variance."""
    return (sigma**2 + sigma_data**2) / (sigma * sigma_data) ** 2


def sample_sigma(
    num: int, p_mean: float = -1.2, p_std: float = 1.2, generator: torch.Generator | None = None,
    device: torch.device | None = None,
) -> torch.Tensor:
    """Log-normal training noise levels: ln(sigma) ~ N(P_mean, P_std^2). Returns (num,)."""
    z = torch.randn(num, generator=generator, device=device)
    return (p_mean + p_std * z).exp()


def precondition(network, x_sigma: torch.Tensor, sigma: torch.Tensor, sigma_data: float, **kwargs) -> torch.Tensor:
    """D(x; sigma) = c_skip x + c_out F(c_in x, c_noise) for a raw network F(x_in, c_noise, **kwargs).

    ``sigma`` (B,) or per frame (B, T); ``c_noise`` reaches the network in the same shape. A clean frame at its
    own small level enters as ``c_in(sigma_conditioning) x``, the same at every noise level of the sample."""
    s = expand_like(sigma, x_sigma)
    raw = network(c_in(s, sigma_data) * x_sigma, c_noise(sigma), **kwargs)
    return c_skip(s, sigma_data) * x_sigma + c_out(s, sigma_data) * raw


def karras_sigmas(num_steps: int, sigma_min: float = 0.002, sigma_max: float = 80.0, rho: float = 7.0,
                  device: torch.device | None = None) -> torch.Tensor:
    """The EDM time discretisation (Eq. 5) with a trailing zero: (num_steps + 1,)."""
    if num_steps < 1:
        raise ValueError(f"num_steps must be >= 1, got {num_steps}")
    ramp = torch.linspace(0, 1, num_steps, device=device, dtype=torch.float64)
    inv = sigma_max ** (1 / rho) + ramp * (sigma_min ** (1 / rho) - sigma_max ** (1 / rho))
    sigmas = inv**rho
    return torch.cat([sigmas, sigmas.new_zeros(1)]).float()


# ---- training noise schedules ---------------------------------------------------------------------------------


class NoiseSchedule:
    """Draws the per-sample training noise level and says which levels a sampler should cover.

    Subclasses implement :meth:`sample` and :meth:`_unscaled_cdf`; ``frame_scaling`` multiplies every draw by
    sqrt(number of latent frames) (Cosmos Policy). ``sampling_range`` gives the ``sampler_quantiles`` (low, high)
    of the training draw: a sampler starts at a level training still drew (where the noise swamps the data) and
    stops at one it drew often enough to be trained well. Stopping lower buys nothing: the last step returns the
    denoiser's output there, and a level training hardly ever drew is where it is least accurate (measured on Lift:
    stopping at the 0.1 % quantile instead of the 5 % one pushed 10 % of sampled action values out of range)."""

    frame_scaling: bool = False
    sampler_quantiles: tuple[float, float] = (0.05, 0.999)

    def sample(self, num: int, *, num_frames: int, generator: torch.Generator | None = None,
               device: torch.device | None = None) -> torch.Tensor:  # (num,)
        raise NotImplementedError

    def _unscaled_cdf(self, sigma: float) -> float:
        raise NotImplementedError

    def scale(self, num_frames: int) -> float:
        return math.sqrt(num_frames) if self.frame_scaling else 1.0

    def cdf(self, sigma: float, *, num_frames: int) -> float:
        """P(training sigma <= ``sigma``)."""
        return self._unscaled_cdf(sigma / self.scale(num_frames)) if sigma > 0 else 0.0

    def quantile(self, q: float, *, num_frames: int) -> float:
        """The ``q`` quantile of the training draw (bisection on the log scale; the CDF is continuous)."""
        if not 0.0 < q < 1.0:
            raise ValueError(f"quantile q must lie in (0, 1), got {q}")
        low, high = -30.0, 30.0
        for _ in range(200):
            mid = 0.5 * (low + high)
            low, high = (mid, high) if self.cdf(math.exp(mid), num_frames=num_frames) < q else (low, mid)
        return math.exp(0.5 * (low + high))

    def sampling_range(self, num_frames: int) -> tuple[float, float]:
        low, high = self.sampler_quantiles
        return self.quantile(low, num_frames=num_frames), self.quantile(high, num_frames=num_frames)

    def quantile_grid(self, num: int, *, num_frames: int) -> tuple[float, ...]:
        """``num`` noise levels at evenly spaced quantiles of the training draw over the sampler's range (its
        ``sampler_quantiles``, ends included), rounded to 3 significant digits: where sampling works, weighted as
        training saw it."""
        if num < 2:
            raise ValueError(f"quantile_grid needs num >= 2 levels, got {num}")
        low, high = self.sampler_quantiles
        levels = [low + (high - low) * i / (num - 1) for i in range(num)]
        return tuple(float(f"{self.quantile(q, num_frames=num_frames):.3g}") for q in levels)

    def _check(self) -> None:
        low, high = self.sampler_quantiles
        if not 0.0 < low < high < 1.0:
            raise ValueError(f"{type(self).__name__}: sampler_quantiles must satisfy 0 < low < high < 1, got "
                             f"{self.sampler_quantiles}")


def _normal_cdf(z: float) -> float:
    return 0.5 * (1.0 + math.erf(z / math.sqrt(2.0)))


class LogNormalSchedule(NoiseSchedule):
    """EDM's training levels: ln(sigma) ~ N(p_mean, p_std^2) (Karras et al. 2022, Table 1: -1.2, 1.2).

    Args:
        p_mean, p_std: mean and std of ln(sigma).
        frame_scaling: multiply every draw by sqrt(number of latent frames) (off in EDM).
        sampler_quantiles: the (low, high) quantiles of the training draw a sampler runs between
            (:meth:`sampling_range`).
    """

    def __init__(self, p_mean: float = -1.2, p_std: float = 1.2, frame_scaling: bool = False,
                 sampler_quantiles: tuple[float, float] = (0.05, 0.999)) -> None:
        if not p_std > 0:
            raise ValueError(f"LogNormalSchedule: p_std must be > 0, got {p_std}")
        self.p_mean, self.p_std, self.frame_scaling = float(p_mean), float(p_std), frame_scaling
        self.sampler_quantiles = tuple(float(q) for q in sampler_quantiles)
        self._check()

    def sample(self, num: int, *, num_frames: int, generator: torch.Generator | None = None,
               device: torch.device | None = None) -> torch.Tensor:
        return sample_sigma(num, self.p_mean, self.p_std, generator=generator, device=device) * self.scale(num_frames)

    def _unscaled_cdf(self, sigma: float) -> float:
        return _normal_cdf((math.log(sigma) - self.p_mean) / self.p_std)

    def __repr__(self) -> str:
        return (f"LogNormalSchedule(p_mean={self.p_mean}, p_std={self.p_std}, frame_scaling={self.frame_scaling}, "
                f"sampler_quantiles={self.sampler_quantiles})")


class HybridSchedule(NoiseSchedule):
    """Cosmos Policy's training levels: with probability ``1 - uniform_fraction`` ln(sigma) ~ N(p_mean, p_std^2),
    otherwise sigma ~ U(uniform_min, uniform_max); then times sqrt(number of latent frames).

    Defaults are Cosmos Policy's (``HybridEDMSDE``: 70 % exp(N(ln 4, 1.2^2)), 30 % U(1, 85), frame scaling on).
    The uniform branch keeps training mass at the high levels where the action must be predicted from the
    observation rather than read back from its noisy copies. ``sampler_quantiles`` as in :class:`NoiseSchedule`.
    """

    def __init__(self, p_mean: float = math.log(4.0), p_std: float = 1.2, uniform_fraction: float = 0.3,
                 uniform_min: float = 1.0, uniform_max: float = 85.0, frame_scaling: bool = True,
                 sampler_quantiles: tuple[float, float] = (0.05, 0.999)) -> None:
        if not p_std > 0:
            raise ValueError(f"HybridSchedule: p_std must be > 0, got {p_std}")
        if not 0.0 <= uniform_fraction <= 1.0:
            raise ValueError(f"HybridSchedule: uniform_fraction must lie in [0, 1], got {uniform_fraction}")
        if not 0.0 < uniform_min < uniform_max:
            raise ValueError(f"HybridSchedule: need 0 < uniform_min < uniform_max, got {uniform_min}, {uniform_max}")
        self.p_mean, self.p_std = float(p_mean), float(p_std)
        self.uniform_fraction = float(uniform_fraction)
        self.uniform_min, self.uniform_max = float(uniform_min), float(uniform_max)
        self.frame_scaling = frame_scaling
        self.sampler_quantiles = tuple(float(q) for q in sampler_quantiles)
        self._check()

    def sample(self, num: int, *, num_frames: int, generator: torch.Generator | None = None,
               device: torch.device | None = None) -> torch.Tensor:
        log_normal = sample_sigma(num, self.p_mean, self.p_std, generator=generator, device=device)
        u = torch.rand(num, generator=generator, device=device)
        uniform = self.uniform_min + (self.uniform_max - self.uniform_min) * u
        pick = torch.rand(num, generator=generator, device=device) < self.uniform_fraction
        return torch.where(pick, uniform, log_normal) * self.scale(num_frames)

    def _unscaled_cdf(self, sigma: float) -> float:
        uniform = min(max((sigma - self.uniform_min) / (self.uniform_max - self.uniform_min), 0.0), 1.0)
        log_normal = _normal_cdf((math.log(sigma) - self.p_mean) / self.p_std)
        return (1.0 - self.uniform_fraction) * log_normal + self.uniform_fraction * uniform

    def __repr__(self) -> str:
        return (f"HybridSchedule(p_mean={self.p_mean:.4f}, p_std={self.p_std}, uniform_fraction="
                f"{self.uniform_fraction}, uniform=[{self.uniform_min}, {self.uniform_max}], frame_scaling="
                f"{self.frame_scaling}, sampler_quantiles={self.sampler_quantiles})")
