"""Runnable checks of the paper's claims (``scvc verify``).

- :mod:`~scvc_lightning.verify.shrinkage`: tier 1, exact minimisers of the package objective (Proposition 2).
- :mod:`~scvc_lightning.verify.tier2`: tier 2, a trained own-view network against 1 / (1 + 2 lambda (1 - rho)).
- :mod:`~scvc_lightning.verify.noise_pairing`: Proposition 3, independent vs shared noise draws.
- :mod:`~scvc_lightning.verify.action_frame`: Assumption 1, actions as base-frame end-effector deltas.
- :mod:`~scvc_lightning.verify.laws`: the laws and the measured-vs-predicted cell.
"""
