"""A sensor that refreshes a fraction of the control steps: the observation hold of the envs' perception factor.

One arithmetic for the envs that hold their observations (both TriFinger engines) and for the
experiment backend that replays such an env (:class:`~galilai_detect.backends.MujocoBackend`), so
that an experiment shows exactly the frames the env would.
"""

from __future__ import annotations

import numpy as np

__all__ = ["refresh", "held_steps"]

#: A refresh is due once the accumulated fraction reaches 1 up to this (rates such as 1/3 sum to 0.999...).
_TOLERANCE = 1e-9


def refresh(phase: float, rate: float) -> tuple[bool, float]:
    """One control step of a sensor refreshing ``rate`` times per step on average.

    Args:
        phase: the fraction of a refresh accumulated since the last one (0 after a reset).
        rate: refreshes per step, in (0, 1].

    Returns:
        Whether the sensor refreshes at this step, and the phase to carry to the next one.
    """
    phase += rate
    if phase >= 1.0 - _TOLERANCE:
        return True, max(0.0, phase - 1.0)
    return False, phase


def held_steps(rate: float, steps: int) -> np.ndarray:
    """For each of ``steps`` control steps after a reset, the step whose state the observation shows.

    ``0`` is the state at the reset; ``t`` (1-based) the state after step ``t``. At ``rate`` 1 this
    is ``1, 2, ..., steps``; at 0.5 it is ``0, 2, 2, 4, 4, ...``.
    """
    if not 0.0 < rate <= 1.0:
        raise ValueError(f"a sensor refresh rate must be in (0, 1], got {rate!r}")
    out = np.empty(steps, dtype=np.intp)
    phase, last = 0.0, 0
    for t in range(1, steps + 1):
        fresh, phase = refresh(phase, rate)
        if fresh:
            last = t
        out[t - 1] = last
    return out
