"""The shrinkage laws the verification compares against, and one measured-vs-predicted cell.

Proposition 2 (pointwise minimisers that see both views): R(lambda) / R(0) = 1 / (1 + 4 lambda).
Own-view shared network (derivation in ``docs/shrinkage.md``), view-specific content of equal variance and
correlation rho: R(lambda) / R(0) = 1 / (1 + 2 lambda (1 - rho)); rho = -1 recovers Proposition 2.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any


def pointwise_shrinkage(lambda_cv: float) -> float:
    """Proposition 2: (D0 - Dp)* = (u0 - up) / (1 + 4 lambda)."""
    return 1.0 / (1.0 + 4.0 * lambda_cv)


def own_view_shrinkage(lambda_cv: float, rho: float) -> float:
    """Best ratio a network that sees only its own view can reach: 1 / (1 + 2 lambda (1 - rho))."""
    if not -1.0 <= rho <= 1.0:
        raise ValueError(f"rho is a correlation and must lie in [-1, 1], got {rho!r}")
    return 1.0 / (1.0 + 2.0 * lambda_cv * (1.0 - rho))


@dataclass(frozen=True)
class ShrinkageCell:
    """One measured ratio R(lambda)/R(0) against its law; ``tolerance`` is relative to ``predicted``."""

    tier: int
    rho: float
    lambda_cv: float
    measured: float
    predicted: float
    tolerance: float
    setting: str = ""

    @property
    def relative_error(self) -> float:
        return abs(self.measured - self.predicted) / abs(self.predicted)

    @property
    def passed(self) -> bool:
        return math.isfinite(self.measured) and self.relative_error <= self.tolerance

    def to_json(self) -> dict[str, Any]:
        out = {"tier": self.tier, "rho": self.rho, "lambda": self.lambda_cv, "measured": self.measured,
               "predicted": self.predicted, "tolerance": self.tolerance, "setting": self.setting}
        out["relative_error"] = self.relative_error
        out["passed"] = self.passed
        return out


def format_table(cells: list[ShrinkageCell]) -> str:
    """A plain-text table, one cell per line."""
    header = f"{'tier':<6} {'setting':<24} {'rho':>5} {'lambda':>7} {'measured':>14} {'predicted':>14} " \
             f"{'rel.err':>10} {'tol':>8}  ok"
    lines = [header, "-" * len(header)]
    for c in cells:
        lines.append(f"{c.tier!s:<6} {c.setting:<24} {c.rho:>5.1f} {c.lambda_cv:>7.2f} {c.measured:>14.10f} "
                     f"{c.predicted:>14.10f} {c.relative_error:>10.2e} {c.tolerance:>8.0e}  "
                     f"{'yes' if c.passed else 'NO'}")
    return "\n".join(lines)
