"""GalilAI, the paper's method: causal curiosity learns an experiment, belief verification detects.

One module per stage of the data flow, and one per responsibility of the detector:

| module | what it holds |
|---|---|
| `planner` | the cross-entropy method over piecewise-constant action sequences |
| `distances` | pairwise distances between the envs' observation trajectories |
| `curiosity` | the curiosity reward of the best bipartition of those trajectories |
| `search` | the search over a set of envs (CEM scored by curiosity); `learn_experiment`, the fit's first search (the PNN's too) |
| `placement` | where a fit of a distribution puts its training envs (evenly, or closer where the outcome moves fast) |
| `views` | the fit's views: its search's first 40 plans, rolled out again in the training envs |
| `belief` | the belief set: the training envs near the test env under the experiment |
| `examination` | `Examiner`: everything a detection computes before its verdict |
| `verification` | the calibrated active verification: a search at detection for the experiment under which the test env departs most |
| `statistics` | the catalogue of test statistics of an examination, each saying what it needs |
| `calibration` | the statistic on every in-distribution probe: the calibrated verdict's `Calibration` |
| `verdict` | the paper's rule (is the test env alone in its own cluster?) and the detection a verdict gives |
| `state` | `FittedGalilAI`, what a fit learns; its saved form and the replay that checks it |
| `detector` | `GalilAIDetector`: the constructor's checks and the order of the stages |
"""

from galilai_detect.galilai.detector import GalilAIDetector
from galilai_detect.galilai.planner import CEMConfig, CEMResult
from galilai_detect.galilai.search import Experiment, learn_experiment
from galilai_detect.galilai.state import FittedGalilAI
from galilai_detect.galilai.views import Views

__all__ = ["GalilAIDetector", "Experiment", "FittedGalilAI", "Views", "CEMConfig", "CEMResult", "learn_experiment"]
