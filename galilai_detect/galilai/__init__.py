"""GalilAI, the paper's method: causal curiosity learns an experiment, belief verification detects.

One module per stage of the data flow:

| module | stage |
|---|---|
| `planner` | the cross-entropy method over piecewise-constant action sequences |
| `distances` | pairwise distances between the envs' observation trajectories |
| `curiosity` | the curiosity reward of the best bipartition of those trajectories |
| `belief` | the belief set: the training envs near the test env under the experiment |
| `verdict` | the paper's rule: is the test env alone in its own cluster? |
| `statistics` | test statistics of a detection, for the calibrated verdict (:mod:`galilai_detect.conformal`) |
| `detector` | `GalilAIDetector`, a thin composition of the above |
"""

from galilai_detect.galilai.detector import Experiment, FittedGalilAI, GalilAIDetector
from galilai_detect.galilai.planner import CEMConfig, CEMResult

__all__ = ["GalilAIDetector", "Experiment", "FittedGalilAI", "CEMConfig", "CEMResult"]
