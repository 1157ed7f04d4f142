"""The results store and the driver: resume, errors, crashes, split invariance."""

from __future__ import annotations

import dataclasses
import math
import sqlite3
import threading

import numpy as np
import pytest
from bench_fakes import FAKE, keyed, tiny_sweep

from galilai_detect.bench import DetectorSpec, ResultRow, ResultStore, RowStatus, run_sweep
from galilai_detect.bench.runner import DB_NAME
from galilai_detect.bench.store import RESULT_COLUMNS, SCHEMA_VERSION
from galilai_detect.jsonable import to_jsonable


def _rows(out, sweep):
    with ResultStore(out / DB_NAME) as store:
        return store.rows(sweep)


def test_run_resume_and_row_contents(tmp_path):
    sweep = tiny_sweep()
    first = run_sweep(sweep, tmp_path, executor="inline", progress=False)
    assert (first.planned, first.ok, first.errors) == (8, 8, 0)
    again = run_sweep(sweep, tmp_path, executor="inline", progress=False)
    assert (again.planned, again.already_done, again.units) == (0, 8, 0)
    rows = _rows(tmp_path, sweep)
    assert len(rows) == 8
    row = next(r for r in rows if r["unseen_value"] == 5.0)
    assert row["status"] == "ok" and row["is_ootd"] is True and row["in_distribution"] is False
    assert row["params"] == {"flag_factor": "gravity_x", "nominal": 0.0, "sleep": 0.0}  # get_params()
    assert {"python", "numpy", "gymnasium", "mujoco", "galilai"} <= set(row["versions"])
    assert row["wall_time"] > 0 and row["fit_time"] >= 0 and row["started_at"] <= row["finished_at"]
    assert row["info"]["seed"] == row["cell_seed"]  # the cell seed reaches detect(seed=...)
    # more seeds later: only the new seeds are computed, the old rows are shared
    more = run_sweep(sweep.select(n_seeds=3), tmp_path, executor="inline", progress=False)
    assert (more.planned, more.already_done) == (4, 8)
    with ResultStore(tmp_path / DB_NAME) as store:
        assert store.count() == 12 and len(store.sweeps()) == 2
        assert store._conn.execute("PRAGMA journal_mode").fetchone()[0] == "wal"


def test_rows_computed_under_another_default_are_not_resumed(tmp_path):
    """A row's id hashes the params the sweep names; a library default that changed since must not
    let a rerun mix old rows with new ones in one pane."""
    sweep = tiny_sweep(seeds=1)
    run_sweep(sweep, tmp_path, executor="inline", progress=False)
    with ResultStore(tmp_path / DB_NAME) as store:  # as if the rows were computed when sleep defaulted to 0.5
        store._conn.execute("""UPDATE results SET params = json_set(params, '$.sleep', 0.5)""")
    with pytest.raises(ValueError, match=r"other parameters than its entry gives now \(sleep: 0.5 -> 0.0\)"):
        run_sweep(sweep.select(n_seeds=2), tmp_path, executor="inline", progress=False)
    assert len(_rows(tmp_path, sweep.select(n_seeds=2))) == 4  # nothing was added
    elsewhere = run_sweep(sweep, tmp_path / "new", executor="inline", progress=False)
    assert elsewhere.ok == 4


def test_errors_recorded_retried_or_kept(tmp_path):
    failing = tiny_sweep(detectors=[DetectorSpec(FAKE, {"fail_at": 1.4})])
    summary = run_sweep(failing, tmp_path, executor="inline", progress=False)
    assert (summary.ok, summary.errors) == (4, 4)  # the mass-1.4 row of every seed and unseen value
    errors = [r for r in _rows(tmp_path, failing) if r["status"] == "error"]
    assert len(errors) == 4 and all(r["seen_value"] == 1.4 for r in errors)
    assert "fake failure at mass 1.4" in errors[0]["traceback"] and errors[0]["is_ootd"] is None
    kept = run_sweep(failing, tmp_path, executor="inline", keep_errors=True, progress=False)
    assert kept.planned == 0
    retried = run_sweep(failing, tmp_path, executor="inline", progress=False)
    assert (retried.planned, retried.errors) == (4, 4)
    assert {r["attempts"] for r in _rows(tmp_path, failing) if r["status"] == "error"} == {2}
    assert len(_rows(tmp_path, failing)) == 8  # replaced in place, not duplicated


def test_fit_failure_marks_the_units_cells(tmp_path):
    sweep = tiny_sweep(detectors=[DetectorSpec(FAKE, {"fail_fit": True})], seeds=1)
    summary = run_sweep(sweep, tmp_path, executor="inline", progress=False)
    assert summary.errors == 4
    assert all("fit failed: RuntimeError: fake fit failure" in r["error"] for r in _rows(tmp_path, sweep))


def test_unavailable_detector_skipped_or_refused(tmp_path):
    sweep = tiny_sweep(detectors=[DetectorSpec(FAKE), DetectorSpec("no_such_module_xyz:Det", label="ghost")], seeds=1)
    with pytest.raises(ValueError, match="cannot be imported here.*'ghost'.*skip_unavailable=True"):
        run_sweep(sweep, tmp_path, executor="inline", progress=False)
    assert not (tmp_path / DB_NAME).exists()
    with pytest.warns(UserWarning, match="skipping detector 'ghost'"):
        summary = run_sweep(sweep, tmp_path, executor="inline", progress=False, skip_unavailable=True)
    assert summary.ok == 4 and "ghost" in summary.skipped_detectors
    with pytest.raises(ValueError, match="not available"):
        run_sweep(sweep, tmp_path, detectors=["ghost"], executor="inline", progress=False)


def test_unknown_env_or_factor_fails_before_any_work(tmp_path):
    import dataclasses

    with pytest.raises(ValueError, match="cannot load env"):
        run_sweep(dataclasses.replace(tiny_sweep(), env_id="GalilAI/NoSuchEnv-v0"), tmp_path, progress=False)
    with pytest.raises(ValueError, match="not one of"):
        run_sweep(dataclasses.replace(tiny_sweep(), seen_factor="mas"), tmp_path, progress=False)
    assert not (tmp_path / DB_NAME).exists()


def test_store_keeps_ok_rows_and_infinite_scores(tmp_path):
    sweep = tiny_sweep(seeds=1)
    run_sweep(sweep, tmp_path, executor="inline", progress=False)
    with ResultStore(tmp_path / DB_NAME) as store:
        row = dict(store.rows(sweep)[0])
        row.pop("id")
        assert not store.write(dict(row, score=123.0))  # ok rows are never overwritten
        assert store.rows(sweep)[0]["score"] == row["score"]
        stored_as = ((math.inf, math.inf), (-math.inf, -math.inf), (math.nan, None))  # NaN reads back as NULL
        for score, _ in stored_as:
            assert store.write(dict(row, detector=f"x{score}", score=score))
        got = {r["detector"]: r["score"] for r in store.rows()}
        assert all(got[f"x{score}"] == back for score, back in stored_as) and got["xnan"] is None
        with pytest.raises(ValueError, match="needs a verdict"):
            store.write(dict(row, detector="y", is_ootd=None))
        with pytest.raises(ValueError, match="no fields"):
            store.write(dict(row, detector="y", colour="red"))
        with pytest.raises(sqlite3.IntegrityError):  # the table checks too, whoever writes to it
            store._conn.execute("UPDATE results SET is_ootd = NULL WHERE detector = 'xinf'")


def test_results_do_not_depend_on_the_split(tmp_path):
    dets = [DetectorSpec(FAKE), DetectorSpec("bench_fakes:GlobalRNGDetector", label="global-rng")]
    sweep = tiny_sweep(detectors=dets, unseen=(0.0, 2.0, 5.0))
    whole = run_sweep(sweep, tmp_path / "a", executor="inline", progress=False)
    single = run_sweep(sweep, tmp_path / "b", executor="inline", cells_per_unit=1, progress=False)
    assert (whole.units, single.units) == (4, 24)
    a, b = keyed(_rows(tmp_path / "a", sweep)), keyed(_rows(tmp_path / "b", sweep))
    assert a == b and len(a) == 24
    # FakeDetector counts its detections: without a fresh copy per cell, scores would grow with the unit
    assert all(v[2] < 6.0 for v in a.values())


def test_crashing_worker_costs_one_cell_per_crash(tmp_path):
    sweep = tiny_sweep(detectors=[DetectorSpec(FAKE, {"crash_at": 0.4})], seeds=1)
    summary = run_sweep(sweep, tmp_path, executor="local", workers=1, progress=False)
    assert (summary.ok, summary.errors) == (2, 2)
    rows = _rows(tmp_path, sweep)
    crashed = [r for r in rows if r["status"] == "error"]
    assert {r["seen_value"] for r in crashed} == {0.4}
    assert all("exited with code 3" in r["traceback"] for r in crashed)
    assert {r["seen_value"] for r in rows if r["status"] == "ok"} == {1.4}


def _ok_row(**change):
    fields = dict(task_id="t", sweep_id="s", detector="d", detector_config="c", detector_name="n", seed=0,
                  unseen_value=5.0, seen_value=1.0, in_distribution=False, cell_seed=7, status="ok", is_ootd=True,
                  score=1.5, wall_time=0.1, params={}, versions={}, started_at="a", finished_at="b")
    return ResultRow(**{**fields, **change})


def test_result_row_is_the_schema(tmp_path):
    row = _ok_row(info={"belief": np.arange(3), "labels": ("a", "b")})
    assert row.status is RowStatus.OK and row.status == "ok" and row.key == ("t", "d", "c", 0, 5.0, 1.0)
    assert RESULT_COLUMNS == tuple(f.name for f in dataclasses.fields(ResultRow))
    with pytest.raises(ValueError, match="'ok' or 'error'"):
        _ok_row(status="done")
    with pytest.raises(ValueError, match="needs a traceback"):
        _ok_row(status=RowStatus.ERROR)
    with pytest.raises(ValueError, match="lacks"):
        ResultRow.from_dict({"task_id": "t"})
    with ResultStore(tmp_path / DB_NAME) as store:
        assert store.write(row) and not store.write(row)
        (back,) = store.rows(status="ok")
    assert back["info"] == {"belief": [0, 1, 2], "labels": ["a", "b"]}  # JSON: arrays and tuples as lists
    assert ResultRow.from_dict(back) == dataclasses.replace(row, info=back["info"])


def test_older_stores_read_but_not_extended_newer_refused(tmp_path):
    sweep = tiny_sweep(seeds=1)
    run_sweep(sweep, tmp_path, executor="inline", progress=False)
    db = tmp_path / DB_NAME
    conn = sqlite3.connect(db)
    with conn:  # a version 2 store: no calibration_time column
        conn.execute("UPDATE meta SET value = ? WHERE key = 'schema_version'", ("2",))
        conn.execute("ALTER TABLE results DROP COLUMN calibration_time")
    conn.close()
    with ResultStore(db) as store:
        rows = store.rows(sweep)  # report still reads it
        assert len(rows) == 4 and all(r["calibration_time"] is None and r["status"] == "ok" for r in rows)
        with pytest.raises(ValueError, match="cannot be resumed or extended"):
            store.write(_ok_row())
    with pytest.raises(ValueError, match="cannot be resumed"):
        run_sweep(sweep.select(n_seeds=2), tmp_path, executor="inline", progress=False)
    conn = sqlite3.connect(db)
    with conn:
        conn.execute("UPDATE meta SET value = ? WHERE key = 'schema_version'", (str(SCHEMA_VERSION + 1),))
    conn.close()
    with pytest.raises(ValueError, match="reads up to"):
        ResultStore(db)


def test_to_jsonable_makes_plain_data():
    @dataclasses.dataclass
    class Config:
        sizes: tuple = (1, 2)

    value = {1: RowStatus.OK, "x": np.float64(0.5), "a": np.arange(2), "c": Config(), "s": {"b", "a"},
             "inf": math.inf}
    plain = to_jsonable(value)
    assert plain == {"1": "ok", "x": 0.5, "a": [0, 1], "c": {"sizes": [1, 2]}, "s": ["a", "b"], "inf": math.inf}
    assert type(plain["1"]) is str and type(plain["x"]) is float
    with pytest.raises(ValueError, match="plain data"):
        to_jsonable({"f": object()})
    assert to_jsonable({"f": len}, default=repr) == {"f": "<built-in function len>"}


# -- claims: several drivers on one store ----------------------------------------------------------
def _keys(sweep):
    spec = sweep.detectors[0]
    return [(sweep.task_identity(), spec.key, spec.config_id(), seed, u, s) for seed in sweep.seeds
            for u, s in sweep.cells]


def _gone_pid():
    import subprocess
    import sys

    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


def test_claims_are_exclusive_until_released_or_expired(tmp_path):
    import time

    from galilai_detect.bench.lease import LeaseOwner, machine_id

    sweep = tiny_sweep()
    keys = _keys(sweep)
    here = LeaseOwner.this_process()
    far = LeaseOwner("other-host", _gone_pid(), "t0", "another-machine")  # its pid means nothing here
    with ResultStore(tmp_path / DB_NAME) as store:
        assert store.claim(here, keys[:4], 60).granted == keys[:4]
        got = store.claim(far, keys, 0.3)
        assert (got.granted, got.elsewhere, got.done) == (keys[4:], keys[:4], [])
        assert store.claim(here, keys[4:], 60).elsewhere == keys[4:]  # far's lease runs
        with pytest.raises(ValueError, match="positive number of seconds"):
            store.claim(here, keys[4:], 0)
        time.sleep(0.4)
        assert store.claim(here, keys[4:], 60).granted == keys[4:]  # expired: taken over
        assert {c["owner"] for c in store.claims()} == {here.id}
        # a finished row releases its claim with it, and its cell is done for everyone
        row = dataclasses.replace(_ok_row(), task_id=keys[0][0], detector=keys[0][1], detector_config=keys[0][2],
                                  seed=keys[0][3], unseen_value=keys[0][4], seen_value=keys[0][5])
        assert store.write(row, owner=here)
        assert len(store.claims()) == 7 and store.claim(far, keys[:1], 60).done == keys[:1]
        # an error row is to do once, for a run that planned it with its attempts; then done
        error = dataclasses.replace(row, status=RowStatus.ERROR, is_ootd=None, traceback="tb", seed=9)
        assert store.write(error)
        assert store.claim(far, [error.key], 60, retry={error.key: 1}).granted == [error.key]
        assert store.claim(far, [error.key], 60, retry={error.key: 1}).granted == [error.key]  # its own claim
        assert store.claim(here, [error.key], 60).done == [error.key]
        assert store.renew(here, 60) == 7 and store.release(here) == 7
        # a driver of this machine whose process is gone loses its claims at once; another
        # machine's only when its lease runs out
        dead_here = LeaseOwner("h", _gone_pid(), "t1", machine_id())
        store.claim(dead_here, keys[1:3], 60)
        store.claim(far, keys[3:5], 60)
        got = store.claim(here, keys[1:5], 60)  # (keys[0] has its row)
        assert (got.granted, got.elsewhere) == ((keys[1:3], keys[3:5]) if machine_id() else ([], keys[1:5]))


def test_a_driver_takes_over_expired_claims_or_leaves_them(tmp_path):
    from galilai_detect.bench.lease import LeaseOwner

    sweep = tiny_sweep()
    seed0 = [k for k in _keys(sweep) if k[3] == 0]
    far = LeaseOwner("other-host", 1, "t0", "another-machine")
    with ResultStore(tmp_path / DB_NAME) as store:
        store.claim(far, seed0, 1.0)
    left = run_sweep(sweep, tmp_path, executor="inline", progress=False, wait_for_others=False, lease_seconds=1.0)
    assert (left.planned, left.ok, left.in_progress_elsewhere) == (8, 4, 4)
    assert "4 still running in other drivers" in str(left)
    with ResultStore(tmp_path / DB_NAME) as store:
        store.claim(far, seed0, 1.0)
    waited = run_sweep(sweep, tmp_path, executor="inline", progress=False, lease_seconds=1.0)
    assert (waited.planned, waited.ok, waited.in_progress_elsewhere) == (4, 4, 0)  # after far's lease ran out
    assert waited.seconds > 0.9 and len(_rows(tmp_path, sweep)) == 8
    with ResultStore(tmp_path / DB_NAME) as store:
        assert store.claims() == []
    with pytest.raises(ValueError, match="lease"):
        run_sweep(sweep, tmp_path, executor="inline", progress=False, lease_seconds=float("nan"))


def test_rollback_journal_for_a_shared_file_system(tmp_path):
    sweep = tiny_sweep(seeds=1)
    summary = run_sweep(sweep, tmp_path, executor="inline", progress=False, journal_mode="delete")
    assert summary.ok == 4
    with ResultStore(tmp_path / DB_NAME) as store:  # the store keeps its mode
        assert store._conn.execute("PRAGMA journal_mode").fetchone()[0] == "delete" == store.journal_mode
        # a driver that forgot the mode is refused, rather than turning the file to WAL under the others
        with pytest.raises(ValueError, match="uses journal mode 'delete', not 'wal'"):
            run_sweep(sweep.select(n_seeds=2), tmp_path, executor="inline", progress=False, journal_mode="wal")
        assert store.count() == 4
    with pytest.raises(ValueError, match="unknown journal mode"):
        run_sweep(sweep, tmp_path / "x", executor="inline", progress=False, journal_mode="memory")
    assert not (tmp_path / "x").exists()


def test_drivers_opening_one_new_store_at_once_share_it(tmp_path):
    # Drivers starting on the same new store: each makes it whole beside the path and links it into
    # place, so none ever sees it part-made or empty (an empty file is refused as no store), and
    # those that lose the race use the winner's.
    path = tmp_path / DB_NAME
    barrier = threading.Barrier(4)
    modes, errors = [], []

    def open_store() -> None:
        barrier.wait()
        try:
            with ResultStore(path) as store:
                modes.append(store.journal_mode)
        except Exception as e:  # reported below
            errors.append(e)

    threads = [threading.Thread(target=open_store) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors and modes == ["wal"] * 4
    assert [p.name for p in tmp_path.iterdir()] == [DB_NAME]  # no part-made file left beside it


def test_a_store_opens_while_another_connection_is_mid_write(tmp_path):
    path = tmp_path / DB_NAME
    ResultStore(path).close()
    writer = sqlite3.connect(path, isolation_level=None, check_same_thread=False)
    writer.execute("BEGIN IMMEDIATE")
    writer.execute("INSERT INTO meta VALUES ('other', 'x')")
    release = threading.Timer(0.3, writer.execute, ("COMMIT",))
    release.start()
    try:
        with ResultStore(path) as store:  # it waits for the writer instead of failing
            assert store.journal_mode == "wal" == store._conn.execute("PRAGMA journal_mode").fetchone()[0]
    finally:
        release.join()
        writer.close()