"""Torch's thread count: ours while our detectors train and score, torch's own setting afterwards."""

from __future__ import annotations

import threading

import numpy as np
import pytest
import torch

from galilai_detect.passive import KNNDetector, PEDMDetector, Transitions
from galilai_detect.pnn.ensemble import ProbabilisticEnsemble
from galilai_detect.torch_threads import DEFAULT_TORCH_THREADS, torch_threads


@pytest.fixture
def two_threads():
    """Torch set to 2 threads (what a user's two-core machine starts with) for the test."""
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    yield
    torch.set_num_threads(before)


def _transitions(n=64, seed=0):
    rng = np.random.default_rng(seed)
    obs, actions = rng.normal(size=(n, 3)), rng.normal(size=(n, 2))
    return Transitions(obs, actions, obs + 0.1 * rng.normal(size=(n, 3)))


def test_the_block_sets_and_restores_the_count(two_threads):
    with torch_threads(1):
        assert torch.get_num_threads() == 1
        with torch_threads(3):  # nested: the inner count, then the outer block's again
            assert torch.get_num_threads() == 3
        assert torch.get_num_threads() == 1
    assert torch.get_num_threads() == 2
    with pytest.raises(RuntimeError), torch_threads(1):
        raise RuntimeError("restored all the same")
    assert torch.get_num_threads() == 2
    with torch_threads(None):
        assert torch.get_num_threads() == 2
    for bad in (0, -1, 1.5, True, "1"):
        with pytest.raises(ValueError, match="torch_threads"), torch_threads(bad):
            pass
    assert torch.get_num_threads() == 2 and DEFAULT_TORCH_THREADS == 1


def test_concurrent_blocks_restore_the_count_before_the_first(two_threads):
    """The first block to end leaves the other's count in force; the last restores torch's."""
    inside, first_left, second_may_leave = threading.Barrier(3), threading.Event(), threading.Event()
    during = []

    def first():
        with torch_threads(1):
            inside.wait()
        first_left.set()

    def second():
        with torch_threads(1):
            inside.wait()
            first_left.wait()
            during.append(torch.get_num_threads())
            second_may_leave.wait()

    threads = [threading.Thread(target=first), threading.Thread(target=second)]
    for t in threads:
        t.start()
    inside.wait()
    first_left.wait()
    second_may_leave.set()
    for t in threads:
        t.join()
    assert during == [1] and torch.get_num_threads() == 2


def _record_fit_threads(monkeypatch):
    seen = []
    fit = ProbabilisticEnsemble.fit

    def recording(self, *args, **kwargs):
        seen.append(torch.get_num_threads())
        return fit(self, *args, **kwargs)

    monkeypatch.setattr(ProbabilisticEnsemble, "fit", recording)
    return seen


def test_pedm_trains_and_scores_on_one_thread_by_default(two_threads, monkeypatch):
    seen = _record_fit_threads(monkeypatch)
    det = PEDMDetector(ensemble_size=2, hidden_sizes=(8,), epochs=1).fit(_transitions())
    assert seen == [1] and torch.get_num_threads() == 2
    assert det.get_params()["torch_threads"] == 1
    scored = []
    forward = det._forward
    monkeypatch.setattr(det, "_forward", lambda *a: (scored.append(torch.get_num_threads()), forward(*a))[1])
    det.score(_transitions(seed=1))
    assert scored == [1] and torch.get_num_threads() == 2
    PEDMDetector(ensemble_size=2, hidden_sizes=(8,), epochs=1, torch_threads=None).fit(_transitions())
    PEDMDetector(ensemble_size=2, hidden_sizes=(8,), epochs=1, torch_threads=3).fit(_transitions())
    assert seen == [1, 2, 3] and torch.get_num_threads() == 2
    with pytest.raises(ValueError, match="torch_threads"):
        PEDMDetector(torch_threads=0)


def test_pnn_models_train_on_one_thread_by_default(two_threads, monkeypatch):
    from galilai_detect import PNNDetector

    seen = _record_fit_threads(monkeypatch)
    t = _transitions()
    data = (t.obs.astype(np.float32), t.actions.astype(np.float32), t.next_obs.astype(np.float32))
    for threads in (1, None, 3):
        det = PNNDetector(ensemble_size=2, hidden_sizes=(8,), epochs=1, torch_threads=threads)
        det._fit_model(data, seed=0)
    assert seen == [1, 2, 3] and torch.get_num_threads() == 2
    assert PNNDetector().get_params()["torch_threads"] == 1
    with pytest.raises(ValueError, match="torch_threads"):
        PNNDetector(torch_threads=0)


def test_knn_scores_on_one_thread_by_default(two_threads, monkeypatch):
    det = KNNDetector(k=2).fit(_transitions())
    seen = []
    topk = torch.topk
    monkeypatch.setattr(torch, "topk", lambda *a, **k: (seen.append(torch.get_num_threads()), topk(*a, **k))[1])
    det.score(_transitions(seed=1))
    assert seen == [1] and torch.get_num_threads() == 2
