"""The result row: what one detector, fitted with one seed, said about one cell.

:class:`ResultRow` is the one definition of a row. Workers build them
(:mod:`~galilai_detect.bench.work`), the driver builds the rows of cells a dead worker lost
(:mod:`~galilai_detect.bench.runner`), and the store derives its ``results`` table from the
fields (:mod:`~galilai_detect.bench.store`).
"""

from __future__ import annotations

import dataclasses
import enum
from collections.abc import Mapping
from dataclasses import dataclass
from datetime import datetime, timezone
from typing import Any, ClassVar

__all__ = ["RowStatus", "ResultRow", "PassiveRow", "KEY_FIELDS", "PASSIVE_KEY_FIELDS", "utc_now"]

#: The fields that identify a row: a store holds at most one row per key.
KEY_FIELDS = ("task_id", "detector", "detector_config", "seed", "unseen_value", "seen_value")


def utc_now() -> str:
    """The current UTC time, ISO 8601 to the millisecond (how rows stamp their times)."""
    return datetime.now(timezone.utc).isoformat(timespec="milliseconds")


class RowStatus(str, enum.Enum):
    """How a cell ended. A ``str`` enum: ``RowStatus.OK == "ok"``."""

    OK = "ok"
    """The detector gave a verdict."""
    ERROR = "error"
    """The fit, the detection or the worker failed; the row holds the traceback."""


class _Row:
    """What both row classes do with their fields: the key, the dict form, the status check.

    A plain base, not a dataclass, so each row class keeps its own fields in its own column order.
    """

    _key_fields: ClassVar[tuple[str, ...]]
    # for the type checker only: the subclasses' dataclass fields (a plain base adds no fields)
    status: RowStatus
    traceback: str | None

    @property
    def key(self) -> tuple[Any, ...]:
        """The values of the row's key fields (:data:`KEY_FIELDS`, :data:`PASSIVE_KEY_FIELDS`)."""
        return tuple(getattr(self, name) for name in self._key_fields)

    def to_dict(self) -> dict[str, Any]:
        """The fields as a dict, ``status`` as its string."""
        out = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}  # type: ignore[arg-type]
        out["status"] = self.status.value
        return out

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> Any:
        """A row from a dict of its fields (an ``id`` key, the store's row number, is ignored).

        Raises:
            ValueError: A field is missing (one without a default) or a key is not a field.
        """
        names = {f.name for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
        unknown = set(data) - names - {"id"}
        if unknown:
            raise ValueError(f"a result row has no fields {sorted(unknown)}")
        required = {f.name for f in dataclasses.fields(cls)  # type: ignore[arg-type]
                    if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING}
        missing = required - set(data)
        if missing:
            raise ValueError(f"result row lacks {sorted(missing)}")
        return cls(**{k: v for k, v in data.items() if k in names})

    def _checked_status(self) -> RowStatus:
        """Coerce ``status`` to a :class:`RowStatus` (``ValueError`` otherwise); an ``error`` row
        must carry its traceback."""
        try:
            status = RowStatus(self.status)
        except ValueError:
            raise ValueError(f"a row's status is 'ok' or 'error', got {self.status!r}") from None
        object.__setattr__(self, "status", status)
        if status is RowStatus.ERROR and self.traceback is None:
            raise ValueError("an error row needs a traceback")
        return status


@dataclass(frozen=True, kw_only=True)
class ResultRow(_Row):
    """One row of the results store (fields in the table's column order).

    Raises:
        ValueError: ``status`` is not a :class:`RowStatus` value, an ``ok`` row has no verdict,
            or an ``error`` row no traceback.
    """

    task_id: str
    """The sweep's task identity (env, factors and values: :meth:`Sweep.task_identity`)."""
    sweep_id: str
    """The full identity of the sweep whose run wrote the row (:meth:`Sweep.identity`)."""
    detector: str
    """The detector's label (:attr:`DetectorSpec.key`)."""
    detector_config: str
    """The hash of the detector's name and params (:meth:`DetectorSpec.config_id`)."""
    detector_name: str
    """The detector's registry name or ``"module:Class"``."""
    seed: int
    """The run seed the detector was fitted with."""
    unseen_value: float
    """The cell's unseen-factor value (the heatmap's column)."""
    seen_value: float
    """The cell's seen-factor test value (the heatmap's row)."""
    in_distribution: bool
    """Whether ``unseen_value`` is the nominal one (the row's label is then negative)."""
    cell_seed: int
    """The seed the cell was detected with (:func:`~galilai_detect.bench.work.cell_seed`)."""
    status: RowStatus
    """``ok`` or ``error``."""
    is_ootd: bool | None = None
    """The verdict (``ok`` rows)."""
    score: float | None = None
    """The verdict's score, higher = more OOTD; ``inf`` allowed, NaN stored as NULL."""
    fit_time: float | None = None
    """Seconds of the fit the row's detector came from (shared by the cells of a work unit)."""
    calibration_time: float | None = None
    """Seconds of the calibration after that fit: building the probe envs and ``calibrate``
    (``None``: the sweep has no probes or the detector no ``calibrate``)."""
    detect_time: float | None = None
    """Seconds of the ``detect`` call."""
    wall_time: float
    """Seconds of the whole cell: env construction and detection."""
    params: dict[str, Any]
    """The detector's parameters (its ``get_params()``, else the sweep's params), JSON."""
    versions: dict[str, str]
    """Versions of Python and of the packages results may depend on, in the worker."""
    info: dict[str, Any] | None = None
    """The detection's diagnostics (:attr:`Detection.info`), JSON."""
    error: str | None = None
    """One line saying what failed (``error`` rows)."""
    traceback: str | None = None
    """The full traceback (``error`` rows)."""
    worker: str | None = None
    """Who computed the row, ``host:pid`` (``None`` for a cell its worker lost)."""
    attempts: int = 1
    """How many times the cell was computed; the store counts the retries of ``error`` rows."""
    started_at: str
    """When the cell (or, for a failed fit, the fit) started: UTC, ISO 8601."""
    finished_at: str
    """When the row was finished: UTC, ISO 8601."""

    _key_fields: ClassVar[tuple[str, ...]] = KEY_FIELDS

    def __post_init__(self) -> None:
        status = self._checked_status()
        object.__setattr__(self, "in_distribution", bool(self.in_distribution))
        if self.is_ootd is not None:
            object.__setattr__(self, "is_ootd", bool(self.is_ootd))
        if status is RowStatus.OK and self.is_ootd is None:
            raise ValueError("an ok row needs a verdict (is_ootd)")

    @property
    def cell(self) -> tuple[float, float]:
        """``(unseen_value, seen_value)``."""
        return (self.unseen_value, self.seen_value)


#: The fields that identify a passive row (:class:`PassiveRow`).
PASSIVE_KEY_FIELDS = ("task_id", "detector", "detector_config", "seed", "factor", "shift", "shift_value", "aggregate")


@dataclass(frozen=True, kw_only=True)
class PassiveRow(_Row):
    """One row of the passive results table: one passive detector, fitted with one seed, watching
    the test episodes of one (factor, shift size) through one aggregate (fields in column order).

    Per-step metrics pool every step of the cell's test episodes (label: the step's transition
    ran under the shifted factors). Alarm metrics are per episode, at the threshold calibrated on
    held-out nominal episodes: an alarm before the episode's shift step is a false alarm, one at or
    after it a detection, ``delay`` steps after the shift (0: on the first shifted transition).

    Raises:
        ValueError: ``status`` is not a :class:`RowStatus` value, an ``ok`` row has no
            threshold, or an ``error`` row no traceback.
    """

    task_id: str
    """The passive sweep's task identity (env, policy, episodes, alarm: :meth:`PassiveSweep.task_identity`)."""
    sweep_id: str
    """The full identity of the sweep whose run wrote the row."""
    detector: str
    """The detector's label."""
    detector_config: str
    """The hash of the detector's name and params (:meth:`DetectorSpec.config_id`)."""
    detector_name: str
    """The detector's passive registry name or ``"module:Class"``."""
    seed: int
    """The run seed (episodes and the detector's fit descend from it)."""
    factor: str
    """The factor shifted mid-episode."""
    shift: str
    """``"minor"`` or ``"severe"``."""
    shift_value: float
    """The factor's value after the shift (relative shifts resolved against its nominal value)."""
    aggregate: str
    """The streaming aggregate's label (``"raw"``, ``"window_mean(window=10)"``, ``"cusum(drift=1.0)"``)."""
    cell_seed: int
    """The reset seed of the cell's first test episode (:func:`~galilai_detect.bench.passive_work.shift_seed`)."""
    status: RowStatus
    """``ok`` or ``error``."""
    auroc: float | None = None
    """Per-step AUROC of the aggregated statistic (NaN, stored NULL, without both labels)."""
    average_precision: float | None = None
    """Per-step average precision, shifted steps positive."""
    fpr_at_95tpr: float | None = None
    """Per-step false-positive rate at the lowest threshold that flags 95% of the shifted steps."""
    matched_auroc: float | None = None
    """AUROC of the shifted steps against the same steps of the held-out nominal episodes (free of
    the time-in-episode confound that the per-step AUROC carries when scores drift along an episode)."""
    threshold: float | None = None
    """The alarm threshold, calibrated on the held-out nominal episodes."""
    false_alarm_rate: float | None = None
    """Share of test episodes that alarm before their shift (or, unshifted, at all)."""
    detection_rate: float | None = None
    """Share of the shifted test episodes whose first alarm comes at or after the shift."""
    median_delay: float | None = None
    """Median steps from the shift to the alarm over the detected episodes (NULL: none)."""
    mean_delay: float | None = None
    """Mean of the same delays."""
    n_episodes: int | None = None
    """Test episodes."""
    n_steps: int | None = None
    """Test steps scored."""
    n_shifted: int | None = None
    """Of those, steps after the shift."""
    fit_time: float | None = None
    """Seconds of the fit on the training episodes (shared by the cells of a unit)."""
    calibration_time: float | None = None
    """Seconds of scoring the calibration episodes and setting the thresholds (shared)."""
    collect_time: float | None = None
    """Seconds of running the policy for the cell's test episodes."""
    score_time: float | None = None
    """Seconds of the detector's ``score`` on the cell's test transitions."""
    wall_time: float
    """Seconds of the whole cell."""
    params: dict[str, Any]
    """The detector's parameters, JSON."""
    versions: dict[str, str]
    """Versions of Python and of the packages results may depend on, in the worker."""
    info: dict[str, Any] | None = None
    """Per-episode details, JSON: shift steps, first alarms, delays, a few score traces."""
    error: str | None = None
    """One line saying what failed (``error`` rows)."""
    traceback: str | None = None
    """The full traceback (``error`` rows)."""
    worker: str | None = None
    """Who computed the row, ``host:pid``."""
    attempts: int = 1
    """How many times the cell was computed."""
    started_at: str
    """When the cell (or, for a failed fit, the fit) started: UTC, ISO 8601."""
    finished_at: str
    """When the row was finished: UTC, ISO 8601."""

    _key_fields: ClassVar[tuple[str, ...]] = PASSIVE_KEY_FIELDS

    def __post_init__(self) -> None:
        status = self._checked_status()
        if status is RowStatus.OK and self.threshold is None:
            raise ValueError("an ok passive row needs its threshold")

    @property
    def cell(self) -> tuple[str, str, float, str]:
        """``(factor, shift, shift_value, aggregate)``."""
        return (self.factor, self.shift, self.shift_value, self.aggregate)
