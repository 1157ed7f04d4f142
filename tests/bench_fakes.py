"""Fake detectors for the benchmark tests, loaded by the harness as ``bench_fakes:Class``.

They read the test env's causal factors, which a real detector must never do: they are fakes.
"""

from __future__ import annotations

import os
import time

import numpy as np

from galilai_detect.detection import Detection


class FakeDetector:
    """Flags envs whose ``flag_factor`` is off ``nominal``; a seeded random score on top.

    ``sleep`` seconds per detect; ``fail_fit``: raise in ``fit``; ``fail_at``: raise for that seen value; ``crash_at``: kill the
    process (``os._exit``) for that seen value, as a segfaulting simulator would; ``log``: a file
    to which each detection appends ``pid fitted_seed cell_seed`` as it starts (one line per
    computation, so tests can count cells computed twice).
    """

    def __init__(self, flag_factor: str = "gravity_x", nominal: float = 0.0, sleep: float = 0.0,
                 fail_at: float | None = None, crash_at: float | None = None, log: str | None = None,
                 fail_fit: bool = False) -> None:
        self.flag_factor, self.nominal, self.sleep = flag_factor, nominal, sleep
        self.fail_at, self.crash_at, self.log, self.fail_fit = fail_at, crash_at, log, fail_fit
        self.fitted_seed = None
        self.detections = 0

    def fit(self, train_envs, seed=None):
        if self.fail_fit:
            raise RuntimeError("fake fit failure")
        self.fitted_seed = seed
        self.n_train = len(train_envs)
        return self

    def detect(self, test_env, seed=None):
        factors = test_env.unwrapped.causal_factors
        if self.log is not None:
            # one short O_APPEND write per line: lines of concurrent processes do not interleave
            fd = os.open(self.log, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
            try:
                os.write(fd, f"{os.getpid()} {self.fitted_seed} {seed}\n".encode())
            finally:
                os.close(fd)
        if self.crash_at is not None and factors["mass"] == self.crash_at:
            os._exit(3)
        if self.fail_at is not None and factors["mass"] == self.fail_at:
            raise RuntimeError(f"fake failure at mass {self.fail_at}")
        if self.sleep:
            time.sleep(self.sleep)
        self.detections += 1  # state a deep copy per cell keeps from leaking across cells
        off = abs(factors[self.flag_factor] - self.nominal)
        noise = np.random.default_rng([self.fitted_seed, seed]).uniform()
        return Detection(bool(off > 1e-9), float(off + noise + self.detections - 1), {"seed": seed})

    def get_params(self):
        return {"flag_factor": self.flag_factor, "nominal": self.nominal, "sleep": self.sleep}


class ThreadsFakeDetector(FakeDetector):
    """A FakeDetector whose ``info["threads"]`` holds the thread-count variables of the process
    that ran the cell."""

    VARIABLES = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")

    def detect(self, test_env, seed=None):
        d = super().detect(test_env, seed)
        return Detection(d.is_ootd, d.score, {**d.info, "threads": {k: os.environ.get(k) for k in self.VARIABLES}})


class GlobalRNGDetector(FakeDetector):
    """Ignores ``detect``'s seed and draws from the global numpy generator the harness seeds."""

    def detect(self, test_env, seed=None):
        off = abs(test_env.unwrapped.causal_factors[self.flag_factor] - self.nominal)
        return Detection(bool(off > 1e-9), float(off + np.random.uniform()))


class CalibratedFakeDetector(FakeDetector):
    """A FakeDetector with ``calibrate``, which it needs before ``detect`` (as GalilAI's default
    verdict does). It keeps each probe's causal factors and simulator state, reads them through
    ``env.unwrapped`` (only a test double may), returns them in ``info`` and subtracts the mean
    probe mass from its scores, so the probes reach the results. ``fail_calibrate``: raise there.
    ``uses_calibration=False``: a verdict that reads no calibration (as GalilAI's paper verdict),
    which detects uncalibrated.
    """

    def __init__(self, *args, fail_calibrate: bool = False, uses_calibration: bool = True, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.fail_calibrate = fail_calibrate
        self.uses_calibration = uses_calibration
        self.probes = None

    def calibrate(self, envs):
        if self.fail_calibrate:
            raise RuntimeError("fake calibration failure")
        self.probes = [{"factors": dict(env.unwrapped.causal_factors), "state": env.unwrapped.state_vector().tolist()}
                       for env in envs]
        return self

    def detect(self, test_env, seed=None):
        if self.probes is None:
            if self.uses_calibration:
                raise RuntimeError("not calibrated")
            return super().detect(test_env, seed)
        d = super().detect(test_env, seed)
        shift = float(np.mean([p["factors"]["mass"] for p in self.probes]))
        return Detection(d.is_ootd, d.score - shift, {**d.info, "probes": self.probes})


class VirtualClock:
    """A clock that only moves when told: ``perf_counter`` for code whose timings a test checks, so
    the figures do not depend on the machine's load."""

    def __init__(self) -> None:
        self.now = 0.0

    def perf_counter(self) -> float:
        return self.now

    def advance(self, seconds: float) -> None:
        self.now += seconds


class BudgetFakeDetector(FakeDetector):
    """A FakeDetector whose seconds follow the PNN's cost form: a fit takes
    ``per_iteration * I + per_epoch * I * E`` (``I``: the search's iterations, ``E``: the epochs),
    a detection ``detect_per_epoch * I * E`` (``E``: ``test_epochs`` when given, as the PNN's test
    models). It sleeps them, or advances :attr:`clock` by them when a test sets one."""

    clock: VirtualClock | None = None

    def __init__(self, search=None, epochs: int = 8, per_iteration: float = 0.02, per_epoch: float = 0.01,
                 detect_per_epoch: float = 0.002, test_epochs: int | None = None, **kwargs) -> None:
        from galilai_detect import CEMConfig

        super().__init__(**kwargs)
        self.search = CEMConfig(**(search or {}))
        self.train_params = {"epochs": int(epochs)}
        self.test_epochs = test_epochs
        self.per_iteration, self.per_epoch, self.detect_per_epoch = per_iteration, per_epoch, detect_per_epoch

    def full_fit_seconds(self) -> float:
        i, e = self.search.n_iterations, self.train_params["epochs"]
        return self.per_iteration * i + self.per_epoch * i * e

    def _spend(self, seconds: float) -> None:
        if self.clock is not None:
            self.clock.advance(seconds)
        else:
            time.sleep(seconds)

    def fit(self, train_envs, seed=None):
        self._spend(self.full_fit_seconds())
        return super().fit(train_envs, seed)

    def detect(self, test_env, seed=None):
        self._spend(self.detect_per_epoch * self.search.n_iterations * (self.test_epochs or self.train_params["epochs"]))
        return super().detect(test_env, seed)


class CalibratedBudgetFakeDetector(BudgetFakeDetector):
    """A BudgetFakeDetector with ``calibrate``, which spends ``per_probe`` seconds per probe env
    and, as a conformal verdict, refuses fewer than ``min_probes(alpha)`` of them; ``verdict``:
    ``"paper"`` reads no calibration (as GalilAI's)."""

    def __init__(self, alpha: float = 0.05, guarantee: str = "marginal", per_probe: float = 0.05,
                 verdict: str = "calibrated", **kwargs) -> None:
        super().__init__(**kwargs)
        self.alpha, self.guarantee, self.per_probe, self.verdict = alpha, guarantee, per_probe, verdict

    @property
    def uses_calibration(self) -> bool:
        return self.verdict == "calibrated"

    def calibrate(self, envs):
        from galilai_detect.conformal import min_probes

        if len(envs) < min_probes(self.alpha):
            raise ValueError(f"alpha={self.alpha} needs {min_probes(self.alpha)} probes, got {len(envs)}")
        self._spend(self.per_probe * len(envs))
        return self


# -- tiny sweeps -----------------------------------------------------------------------------------
FAKE = "bench_fakes:FakeDetector"
THREADS = "bench_fakes:ThreadsFakeDetector"
CALIBRATED = "bench_fakes:CalibratedFakeDetector"
BUDGET = "bench_fakes:BudgetFakeDetector"
CALIBRATED_BUDGET = "bench_fakes:CalibratedBudgetFakeDetector"


def tiny_sweep(name="tiny", detectors=None, seeds=2, unseen=(0.0, 5.0), seen=(0.4, 1.4), **kw):
    """Hopper, gravity_x unseen (nominal 0), mass seen: a grid of len(seen) x len(unseen)."""
    from galilai_detect.bench import DetectorSpec, Sweep

    detectors = detectors or [DetectorSpec(FAKE)]
    return Sweep(name=name, env_id="GalilAI/Hopper-v0", seen_factor="mass", train_values=kw.pop("train", (0.5, 1.5)),
                 seen_test_values=seen, unseen_factor="gravity_x", unseen_values=unseen, nominal=0.0,
                 detectors=detectors, seeds=seeds, **kw)


def ok_rows(out, sweep, n=None):
    """The rows of ``sweep`` in run directory ``out``, checked to be all ``ok`` (and ``n``, if given)."""
    from galilai_detect.bench import ResultStore
    from galilai_detect.bench.runner import DB_NAME

    with ResultStore(out / DB_NAME) as store:
        rows = store.rows(sweep)
    assert rows and n in (None, len(rows)) and all(r["status"] == "ok" for r in rows), [r["error"] for r in rows]
    return rows


def keyed(rows):
    """Rows as {(detector, seed, unseen, seen): (status, is_ootd, score)}."""
    return {(r["detector"], r["seed"], r["unseen_value"], r["seen_value"]): (r["status"], r["is_ootd"], r["score"])
            for r in rows}


def failing_policy(env, *, fail_at_mass=None, seed=None):
    """A harm-sweep policy factory (``bench_fakes:failing_policy``): the standing PD controller,
    except that it raises in an env whose mass is ``fail_at_mass`` (a cell's error)."""
    from galilai_detect.passive.policies import standing_policy

    if fail_at_mass is not None and env.unwrapped.causal_factors["mass"] == fail_at_mass:
        raise RuntimeError(f"fake policy failure at mass {fail_at_mass}")
    return standing_policy(env, seed=seed)
