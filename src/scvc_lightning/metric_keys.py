"""The names under which the held-out guard is logged, for the callback that logs them and the reports that read them.

    guard/covariant_ratio              pooled over the sigma grid (:class:`~scvc_lightning.metrics.CovariantGuardRatio`)
    guard/covariant_ratio/sigma_<s>    at one sigma of the grid
    guard/reference                    1 / (1 + 4 lambda), the level wrong-coordinate consistency drives the ratio toward
    guard/invariant_disagreement/<f>   RMS cross-view disagreement of invariant frame <f>

Plain strings and nothing else, so that a report can read logs without importing torch.
"""

GUARD_KEY = "guard/covariant_ratio"
SIGMA_PREFIX = f"{GUARD_KEY}/sigma_"
REFERENCE_KEY = "guard/reference"
INVARIANT_PREFIX = "guard/invariant_disagreement/"
