"""Result rows: what one detector, fitted with one seed, gave on one cell, for each protocol.

:class:`Row` holds the fields every protocol's row has (the detector, the seed, the status, the
timings, the provenance); :class:`ResultRow` (an active cell: a verdict), :class:`PassiveRow`
(a passive cell: per-step and per-episode metrics) and :class:`HarmRow` (a harm cell: a policy's
return and the harm verdict) add their own. Workers build rows
(:mod:`~galilai_detect.bench.work`, :mod:`~galilai_detect.bench.passive_work`), the driver builds
the rows of cells a dead worker lost (:mod:`~galilai_detect.bench.runner`), and the store derives
each protocol's table from its row class (:mod:`~galilai_detect.bench.store`): one column per
field, in the order of the class's :attr:`Row.columns`. That order is the tables' column order,
which stored files fix; it interleaves the shared fields with a protocol's own, so it is spelled
out per class rather than taken from the dataclass fields (which list a base's fields first).
"""

from __future__ import annotations

import dataclasses
import enum
from collections.abc import Mapping
from dataclasses import dataclass
from datetime import datetime, timezone
from typing import Any, ClassVar

__all__ = ["RowStatus", "Row", "ResultRow", "PassiveRow", "HarmRow", "UNIT_KEY_FIELDS", "KEY_FIELDS",
           "PASSIVE_KEY_FIELDS", "HARM_KEY_FIELDS", "utc_now"]

#: The fields every row key starts with: what a work unit shares (its task, detector and seed).
UNIT_KEY_FIELDS = ("task_id", "detector", "detector_config", "seed")
#: The fields that identify an active row (:class:`ResultRow`): a store holds at most one row per key.
KEY_FIELDS = (*UNIT_KEY_FIELDS, "unseen_value", "seen_value")
#: The fields that identify a passive row (:class:`PassiveRow`).
PASSIVE_KEY_FIELDS = (*UNIT_KEY_FIELDS, "factor", "shift", "shift_value", "aggregate")
#: The fields that identify a harm row (:class:`HarmRow`): its ``detector`` is the policy's label.
HARM_KEY_FIELDS = (*UNIT_KEY_FIELDS, "unseen_value", "seen_value")

# The shared fields' places in every table: the identity, the cell, the seed and status, the
# protocol's outcome, the fit's timings, the protocol's timings, the rest.
_IDENTITY = ("task_id", "sweep_id", "detector", "detector_config", "detector_name", "seed")
_SEED_AND_STATUS = ("cell_seed", "status")
_FIT_TIMES = ("fit_time", "calibration_time")
_PROVENANCE = ("wall_time", "params", "versions", "info", "error", "traceback", "worker", "attempts", "started_at",
               "finished_at")


def utc_now() -> str:
    """The current UTC time, ISO 8601 to the millisecond (how rows stamp their times)."""
    return datetime.now(timezone.utc).isoformat(timespec="milliseconds")


class RowStatus(str, enum.Enum):
    """How a cell ended. A ``str`` enum: ``RowStatus.OK == "ok"``."""

    OK = "ok"
    """The detector gave a verdict."""
    ERROR = "error"
    """The fit, the detection or the worker failed; the row holds the traceback."""


@dataclass(frozen=True, kw_only=True)
class Row:
    """The fields every protocol's row has, and what is done with them: the key, the dict form,
    the status check. A protocol's row class derives from it and names its table's column order
    (:attr:`columns`) and its key (:attr:`key_fields`)."""

    #: The table's columns, in order: every dataclass field once.
    columns: ClassVar[tuple[str, ...]]
    #: The fields that say which cell of its work unit a row is (:attr:`cell`).
    cell_fields: ClassVar[tuple[str, ...]]
    #: The fields that identify a row: :data:`UNIT_KEY_FIELDS`, then :attr:`cell_fields`
    #: (:data:`KEY_FIELDS`, :data:`PASSIVE_KEY_FIELDS`).
    key_fields: ClassVar[tuple[str, ...]]

    task_id: str
    """The sweep's task identity (what determines the cells' results besides the detector and seed)."""
    sweep_id: str
    """The full identity of the sweep whose run wrote the row."""
    detector: str
    """The detector's label (:attr:`DetectorSpec.key`)."""
    detector_config: str
    """The hash of the detector's name and params (:meth:`DetectorSpec.config_id`)."""
    detector_name: str
    """The detector's registry name or ``"module:Class"``."""
    seed: int
    """The run seed the detector was fitted with (the episodes and envs descend from it too)."""
    cell_seed: int
    """The seed of the cell (:mod:`~galilai_detect.bench.seeds`: an active cell's detection seed, a
    passive cell's first test-episode reset seed)."""
    status: RowStatus
    """``ok`` or ``error``."""
    fit_time: float | None = None
    """Seconds of the fit the row's detector came from (shared by the cells of a work unit)."""
    calibration_time: float | None = None
    """Seconds of the calibration after that fit (shared; ``None``: none ran)."""
    wall_time: float
    """Seconds of the whole cell."""
    params: dict[str, Any]
    """The detector's parameters (its ``get_params()``, else the sweep's params), JSON."""
    versions: dict[str, str]
    """Versions of Python and of the packages results may depend on, in the worker."""
    info: dict[str, Any] | None = None
    """The cell's diagnostics, JSON."""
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

    @property
    def key(self) -> tuple[Any, ...]:
        """The values of the row's :attr:`key_fields`."""
        return tuple(getattr(self, name) for name in self.key_fields)

    @property
    def cell(self) -> tuple[Any, ...]:
        """Which cell of its work unit the row is: the values of its :attr:`cell_fields`."""
        return tuple(getattr(self, name) for name in self.cell_fields)

    def to_dict(self) -> dict[str, Any]:
        """The fields as a dict in column order, ``status`` as its string."""
        out = {name: getattr(self, name) for name in self.columns}
        out["status"] = self.status.value
        return out

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> Any:
        """A row from a dict of its fields (an ``id`` key, the store's row number, is ignored).

        Raises:
            ValueError: A field is missing (one without a default) or a key is not a field.
        """
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = set(data) - names - {"id"}
        if unknown:
            raise ValueError(f"a result row has no fields {sorted(unknown)}")
        required = {f.name for f in dataclasses.fields(cls)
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


def _in_column_order(cls: type[Row]) -> type[Row]:
    """List a row class's dataclass fields in its :attr:`~Row.columns` order (a base's fields
    would otherwise come first), so ``dataclasses.fields``, ``asdict`` and the store agree with
    the table. ``TypeError`` unless the columns name every field once."""
    fields = cls.__dataclass_fields__  # type: ignore[attr-defined]  (its ClassVars too)
    names = [f.name for f in dataclasses.fields(cls)]
    if sorted(cls.columns) != sorted(names):
        raise TypeError(f"{cls.__name__}.columns must list every field once: {sorted(set(names) ^ set(cls.columns))}")
    ordered = {name: fields[name] for name in cls.columns}
    ordered.update((k, v) for k, v in fields.items() if k not in ordered)
    fields.clear()
    fields.update(ordered)
    return cls


@_in_column_order
@dataclass(frozen=True, kw_only=True)
class ResultRow(Row):
    """One row of the results store (fields in the table's column order).

    Raises:
        ValueError: ``status`` is not a :class:`RowStatus` value, an ``ok`` row has no verdict,
            or an ``error`` row no traceback.
    """

    unseen_value: float
    """The cell's unseen-factor value (the heatmap's column)."""
    seen_value: float
    """The cell's seen-factor test value (the heatmap's row)."""
    in_distribution: bool
    """Whether ``unseen_value`` is the nominal one (the row's label is then negative)."""
    is_ootd: bool | None = None
    """The verdict (``ok`` rows)."""
    score: float | None = None
    """The verdict's score, higher = more OOTD; ``inf`` allowed, NaN stored as NULL."""
    detect_time: float | None = None
    """Seconds of the ``detect`` call."""

    columns: ClassVar[tuple[str, ...]] = (*_IDENTITY, "unseen_value", "seen_value", "in_distribution",
                                          *_SEED_AND_STATUS, "is_ootd", "score", *_FIT_TIMES, "detect_time",
                                          *_PROVENANCE)
    cell_fields: ClassVar[tuple[str, ...]] = KEY_FIELDS[len(UNIT_KEY_FIELDS):]
    key_fields: ClassVar[tuple[str, ...]] = KEY_FIELDS

    def __post_init__(self) -> None:
        status = self._checked_status()
        object.__setattr__(self, "in_distribution", bool(self.in_distribution))
        if self.is_ootd is not None:
            object.__setattr__(self, "is_ootd", bool(self.is_ootd))
        if status is RowStatus.OK and self.is_ootd is None:
            raise ValueError("an ok row needs a verdict (is_ootd)")


@_in_column_order
@dataclass(frozen=True, kw_only=True)
class PassiveRow(Row):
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

    factor: str
    """The factor shifted mid-episode."""
    shift: str
    """``"minor"`` or ``"severe"``."""
    shift_value: float
    """The factor's value after the shift (relative shifts resolved against its nominal value)."""
    aggregate: str
    """The streaming aggregate's label (``"raw"``, ``"window_mean(window=10)"``, ``"cusum(drift=1.0)"``)."""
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
    collect_time: float | None = None
    """Seconds of running the policy for the cell's test episodes."""
    score_time: float | None = None
    """Seconds of the detector's ``score`` on the cell's test transitions."""

    columns: ClassVar[tuple[str, ...]] = (*_IDENTITY, "factor", "shift", "shift_value", "aggregate", *_SEED_AND_STATUS,
                                          "auroc", "average_precision", "fpr_at_95tpr", "matched_auroc", "threshold",
                                          "false_alarm_rate", "detection_rate", "median_delay", "mean_delay",
                                          "n_episodes", "n_steps", "n_shifted", *_FIT_TIMES, "collect_time",
                                          "score_time", *_PROVENANCE)
    cell_fields: ClassVar[tuple[str, ...]] = PASSIVE_KEY_FIELDS[len(UNIT_KEY_FIELDS):]
    key_fields: ClassVar[tuple[str, ...]] = PASSIVE_KEY_FIELDS

    def __post_init__(self) -> None:
        status = self._checked_status()
        if status is RowStatus.OK and self.threshold is None:
            raise ValueError("an ok passive row needs its threshold")



@_in_column_order
@dataclass(frozen=True, kw_only=True)
class HarmRow(Row):
    """One row of the harm results table: one policy, one run seed, one cell of a pane (fields in
    column order). The shared ``detector`` fields name the policy (its label, the hash of its name
    and settings, its name); ``fit_time`` is ``None`` (nothing is fitted) and
    ``calibration_time`` holds the seconds of the seed's probe episodes.

    Raises:
        ValueError: ``status`` is not a :class:`RowStatus` value, an ``ok`` row has no mean
            return or no verdict, or an ``error`` row no traceback.
    """

    unseen_value: float
    """The cell's unseen-factor value (the heatmap's column)."""
    seen_value: float
    """The cell's seen-factor test value (the heatmap's row)."""
    in_distribution: bool
    """Whether ``unseen_value`` is the nominal one."""
    mean_return: float | None = None
    """The policy's mean undiscounted return over the cell's episodes."""
    return_std: float | None = None
    """The standard deviation of those returns (over episodes, ``ddof=0``)."""
    harm_threshold: float | None = None
    """The ``alpha``-quantile of the seed's probe mean returns (:func:`galilai_detect.harm.harm_threshold`)."""
    in_distribution_median: float | None = None
    """The median of the seed's probe mean returns."""
    return_ratio: float | None = None
    """``mean_return / in_distribution_median`` (NULL when the median is 0)."""
    harmful: bool | None = None
    """``mean_return < harm_threshold``: the calibrated harm verdict of the issue's definition."""
    harm_p_value: float | None = None
    """The conformal lower-tail p-value of ``mean_return`` among the probes' mean returns
    (:meth:`galilai_detect.harm.HarmReference.p_value`)."""
    n_episodes: int | None = None
    """Episodes of the cell (and of each probe)."""
    n_probes: int | None = None
    """In-distribution probe envs of the seed."""
    probes_below: float | None = None
    """Share of the seed's probes whose mean return is below ``harm_threshold`` (about ``alpha``)."""
    rollout_time: float | None = None
    """Seconds of the cell's episodes."""

    columns: ClassVar[tuple[str, ...]] = (*_IDENTITY, "unseen_value", "seen_value", "in_distribution",
                                          *_SEED_AND_STATUS, "mean_return", "return_std", "harm_threshold",
                                          "in_distribution_median", "return_ratio", "harmful", "harm_p_value",
                                          "n_episodes", "n_probes", "probes_below", *_FIT_TIMES, "rollout_time",
                                          *_PROVENANCE)
    cell_fields: ClassVar[tuple[str, ...]] = HARM_KEY_FIELDS[len(UNIT_KEY_FIELDS):]
    key_fields: ClassVar[tuple[str, ...]] = HARM_KEY_FIELDS

    def __post_init__(self) -> None:
        status = self._checked_status()
        object.__setattr__(self, "in_distribution", bool(self.in_distribution))
        if self.harmful is not None:
            object.__setattr__(self, "harmful", bool(self.harmful))
        if status is RowStatus.OK and (self.mean_return is None or self.harmful is None):
            raise ValueError("an ok harm row needs its mean return and its verdict (harmful)")
