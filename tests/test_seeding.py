"""The package's one seeding scheme: SeedSequence spawn keys, stable and non-overlapping."""

from __future__ import annotations

import numpy as np
import pytest

from galilai_detect.seeding import Stream, derive_seed, float_key, make_rng, resolve_seed, seed_sequence


def test_a_key_is_the_path_spawn_takes():
    by_key = seed_sequence(7, Stream.TRAIN_ENV, 2).generate_state(4)
    by_spawning = np.random.SeedSequence(7).spawn(Stream.TRAIN_ENV + 1)[Stream.TRAIN_ENV].spawn(3)[2]
    np.testing.assert_array_equal(by_key, by_spawning.generate_state(4))


def test_streams_and_items_do_not_overlap_and_repeat_exactly():
    seeds = {derive_seed(s, stream, *key) for s in (0, 1) for stream in Stream for key in ((), (0,), (1,), (0, 1))}
    assert len(seeds) == 2 * len(Stream) * 4
    assert derive_seed(3, Stream.CELL, 5) == derive_seed(3, Stream.CELL, 5)
    assert make_rng(3, Stream.FIT).integers(1 << 62) == make_rng(3, Stream.FIT).integers(1 << 62)


def test_float_keys_identify_values():
    assert float_key(0.0) == float_key(-0.0) and float_key(1.0) != float_key(1.0 + 1e-16 * 3)
    assert derive_seed(0, Stream.CELL, *float_key(-19.6)) != derive_seed(0, Stream.CELL, *float_key(19.6))


def test_bad_seeds_are_refused_and_none_draws_entropy():
    for bad in (-1, 1.5, "3", True):
        with pytest.raises(ValueError, match="non-negative int"):
            derive_seed(bad, Stream.FIT)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="spawn keys"):
        derive_seed(0, Stream.FIT, -2)
    assert resolve_seed(5) == 5 and resolve_seed(None) != resolve_seed(None)
