"""The harness's protocol seam: what stored files fix stays fixed, and what both protocols share works once."""

from __future__ import annotations

import threading

import pytest

from galilai_detect.bench.lease import Heartbeat, LeaseOwner
from galilai_detect.bench.passive_sweep import PolicySpec
from galilai_detect.bench.passive_work import make_policy
from galilai_detect.bench.protocols import PROTOCOLS, protocol_named, protocol_of
from galilai_detect.bench.row import PassiveRow, ResultRow
from galilai_detect.bench.seeds import (
    calibration_seed,
    cell_seed,
    detector_seed,
    globals_seed,
    probe_env_seed,
    shift_seed,
    train_env_seed,
    train_seed,
)
from galilai_detect.bench.sweep import shipped_sweeps
from galilai_detect.bench.work import probe_values
from galilai_detect.passive.policies import POLICIES


def test_every_seed_keeps_the_value_stored_rows_were_computed_with():
    # values of the schemes as they were before both protocols' seeds moved into one module
    assert (train_seed(0), calibration_seed(3), detector_seed(2)) == (1518520685, 764435961, 1360627516)
    assert (shift_seed(1, "mass", 1.5), shift_seed(4, "gravity_x", -2.0)) == (1352950950, 3085027887)
    assert (cell_seed(0, -19.6, 0.6), probe_env_seed(3, 2), train_env_seed(1, 4), globals_seed(7)) == (
        3164513189, 1603254573, 3055465740, 1370054118)
    assert probe_values((0.24, 0.64, 1.04, 1.44, 1.84), 5, 3) == (
        1.7486431722641962, 1.622075565550484, 0.694722222049238, 1.302805055954937, 0.5634594016086595)


def test_claims_name_cells_as_stored_files_do():
    assert PROTOCOLS["active"].cell_key(("t", "galilai", "c", 1, -9.81, 0.6)) == '["t", "galilai", "c", 1, -9.81, 0.6]'
    assert PROTOCOLS["passive"].cell_key(("t", "pedm", "c", 2, "mass", "minor", 1.5, "raw")) == (
        '["passive", "t", "pedm", "c", 2, "mass", "minor", 1.5, "raw"]')


def test_each_shipped_sweep_and_its_rows_find_their_protocol():
    sweeps = shipped_sweeps()
    assert {protocol_of(s).name for s in sweeps.values()} == set(PROTOCOLS)
    for sweep in sweeps.values():
        assert isinstance(sweep, protocol_of(sweep).sweep_class)
    assert protocol_named("passive").row_class is PassiveRow
    assert [p.table for p in PROTOCOLS.values()] == ["results", "passive_results", "harm_results"]
    assert ResultRow.key_fields[-2:] == ResultRow.cell_fields == ("unseen_value", "seen_value")
    with pytest.raises(ValueError, match="unknown protocol 'other'"):
        protocol_named("other")


def test_a_passive_policy_may_be_named_as_passive_policies_names_it():
    spec = PolicySpec("standing", params={"noise": 0.2})
    assert spec.kind == "factory"
    policy = make_policy(spec)
    assert policy.factory is POLICIES["standing"] and policy.takes_seed
    assert dict(policy.params) == {"noise": 0.2}
    with pytest.raises(ValueError, match="galilai_detect.passive.policies"):
        PolicySpec("no-such-policy")


class _Renewer:
    def __init__(self) -> None:
        self.renewed = threading.Event()
        self.closed = False

    def renew(self, owner: LeaseOwner, lease: float) -> int:
        self.renewed.set()
        return 0

    def close(self) -> None:
        self.closed = True


def test_the_heartbeat_renews_through_whatever_store_it_is_given():
    renewer = _Renewer()
    beat = Heartbeat(lambda: renewer, LeaseOwner.this_process(), lease=0.06)
    beat.start()
    try:
        assert renewer.renewed.wait(5)
    finally:
        beat.stop()
    assert renewer.closed
