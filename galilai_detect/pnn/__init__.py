"""The probabilistic-ensemble (PNN) baseline: an ensemble of probabilistic dynamics networks per
environment set, compared by the KL divergence of their predictions.

- :class:`PNNDetector` (in ``galilai_detect.pnn.detector``, also ``from galilai_detect import PNNDetector``):
  the detector, ``make_detector("pnn")``.
- :class:`ProbabilisticEnsemble`: M Gaussian dynamics models trained as one batched module.
- :func:`fit_ensembles`: several ensembles, each on its own data and seed, trained as one stack.
- :func:`moment_match`: a uniform mixture of Gaussians as one Gaussian (the paper's combination).
- :func:`gaussian_kl`, :func:`ensemble_kl`, :func:`kl_score`: ``KL(f_test || f_train)``.
- :func:`transitions_from_rollouts`: rollouts to transition rows.

:mod:`galilai_detect.pnn.training` holds the pieces any trainer of an ensemble uses (checks,
normalisation, initial weights, minibatch orders, loss); :mod:`galilai_detect.pnn.stacked` the
loop that trains stacked ensembles with them (a hand-written backward). The tests check the
batched ensemble against the same model written member by member and trained by autograd.
"""

from .data import transitions_from_rollouts
from .ensemble import ProbabilisticEnsemble, fit_ensembles, moment_match
from .kl import ensemble_kl, gaussian_kl, kl_score

__all__ = [
    "ProbabilisticEnsemble",
    "ensemble_kl",
    "fit_ensembles",
    "gaussian_kl",
    "kl_score",
    "moment_match",
    "transitions_from_rollouts",
]
