"""GalilAI's verdicts: the paper's rule (is the test env alone in its own cluster?) and the
detection a verdict gives from an examination.

``verdict="paper"`` flags the test env when the second search's best bipartition leaves it alone
(:func:`is_alone`); ``verdict="calibrated"`` flags it when the calibration's
:meth:`~galilai_detect.conformal.Calibration.is_ootd` says so of its statistic.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from galilai_detect.detection import Detection

if TYPE_CHECKING:
    from galilai_detect.conformal import Calibration
    from galilai_detect.galilai.search import Experiment
    from galilai_detect.galilai.statistics import Examination

__all__ = ["is_alone", "galilai_detection"]


def is_alone(labels: np.ndarray, index: int) -> bool:
    """True when env ``index`` has one label and every other env the other (the paper's Is_OOTD)."""
    labels = np.asarray(labels)
    others = np.delete(labels, index)
    return bool(others.size > 0 and np.all(others == others[0]) and labels[index] != others[0])


def galilai_detection(ex: Examination, statistics: dict[str, float], name: str, verdict: str,
                      calibration: Calibration | None, experiment: Experiment, detect_iterations: int) -> Detection:
    """The detection of an examination ``ex`` whose statistics are ``statistics``.

    ``name``: the statistic that is the detection's score (the calibration's, or ``"isolation"``
    for the paper's verdict); ``experiment``: the fit's; ``detect_iterations``: the second search's.
    """
    search_info: dict[str, Any] = {"paper_verdict": None}
    if ex.searched:  # the second search ran: the paper's verdict and its experiment
        best = ex.best
        labels = ex.labels[best]
        search_info = {
            "paper_verdict": is_alone(labels, len(labels) - 1),
            "labels": labels.tolist(),
            "reward": float(ex.rewards[best]),
            "rewards_per_iteration": ex.rewards.reshape(detect_iterations, -1).max(axis=1).tolist(),
            "experiment": ex.plans[best].tolist(),
            "hold": experiment.hold,
        }
    p = calibration.p_value(statistics[calibration.statistic]) if calibration is not None else None
    if verdict == "paper":
        is_ootd = bool(search_info["paper_verdict"])
    else:
        is_ootd = calibration is not None and calibration.is_ootd(statistics[calibration.statistic])
    to_test = ex.distances[-1, :-1]
    info = {
        "verdict": verdict,
        "p_value": p,
        "alpha": calibration.alpha if calibration is not None else None,
        "statistic": name,
        "statistics": statistics,
        "belief_set": ex.belief.tolist(),
        "belief_distances": to_test[ex.belief].tolist(),
        "distances_to_train": to_test.tolist(),
        "fit_rewards_per_iteration": experiment.search.best_rewards,
        **search_info,
        "unstable": False,
    }
    return Detection(bool(is_ootd), float(statistics[name]), info)
