"""The names under which the held-out guard is logged, for the callback that logs them and the reports that read them.

    guard/covariant_ratio              pooled over the sigma grid (:class:`~scvc_lightning.metrics.CovariantGuardRatio`)
    guard/covariant_ratio/sigma_<s>    at one sigma of the grid
    guard/reference                    1 / (1 + 4 lambda), the level wrong-coordinate consistency drives the ratio toward
    guard/invariant_disagreement/<f>   RMS cross-view disagreement of invariant frame or block <f> (Cosmos3: action)

and the validation action metric that ``SCVCModule`` logs beside it (sampled action chunks on held-out rows, the
eval sampler, a fixed seed), which the guard dashboard draws in its own panel:

    val/action_mae                     MAE of the sampled chunk, nominal view
    val/action_mae_vs_mean             its ratio to the MAE of predicting the training-mean action (< 1: it learned)

Plain strings and nothing else, so that a report can read logs without importing torch.
"""

GUARD_KEY = "guard/covariant_ratio"
SIGMA_PREFIX = f"{GUARD_KEY}/sigma_"
REFERENCE_KEY = "guard/reference"
INVARIANT_PREFIX = "guard/invariant_disagreement/"
ACTION_MAE_KEY = "val/action_mae"
ACTION_MAE_PERTURBED_KEY = "val/action_mae_perturbed"
VS_MEAN_SUFFIX = "_vs_mean"
ACTION_VS_MEAN_KEY = ACTION_MAE_KEY + VS_MEAN_SUFFIX
