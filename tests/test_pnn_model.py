"""The PNN baseline's model: KL, moment matching, training, batched-vs-loop, seeds, files, errors."""

from __future__ import annotations

import io
import math

import numpy as np
import pytest
import torch
from memberwise_ensemble import MemberwiseEnsemble
from torch.distributions import Independent, Normal, kl_divergence

from galilai_detect.pnn import (
    ProbabilisticEnsemble,
    ensemble_kl,
    fit_ensembles,
    gaussian_kl,
    kl_score,
    moment_match,
    transitions_from_rollouts,
)

SMALL = {"ensemble_size": 4, "hidden_sizes": (32, 32)}


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    """Tiny models run as fast on one thread, and a second OpenMP thread competing with other
    processes for the cores can make them 20x slower; restore the setting afterwards."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def toy_dynamics(n: int, noise: float, seed: int, state_dim: int = 2, action_dim: int = 2):
    """s' = s + 0.1 a + noise * eps, with states and actions ~ N(0, 1)."""
    rng = np.random.default_rng(seed)
    s = rng.normal(size=(n, state_dim)).astype(np.float32)
    a = rng.normal(size=(n, action_dim)).astype(np.float32)
    s2 = s + 0.1 * a[:, :state_dim] + noise * rng.normal(size=(n, state_dim)).astype(np.float32)
    return s, a, s2


@pytest.fixture(scope="module")
def data():
    return toy_dynamics(600, noise=0.02, seed=0)


@pytest.fixture(scope="module")
def fitted(data):
    model = ProbabilisticEnsemble(2, 2, **SMALL)
    model.fit(*data, epochs=3, batch_size=64, seed=0)
    return model


def random_gaussians(gen: torch.Generator, shape=(7, 5)):
    mu = torch.randn(shape, generator=gen, dtype=torch.float64)
    var = torch.rand(shape, generator=gen, dtype=torch.float64) * 2 + 0.05
    return mu, var


# -------------------------------------------------------------------------------------------- KL

def test_gaussian_kl_matches_torch_distributions():
    gen = torch.Generator().manual_seed(0)
    mu_p, var_p = random_gaussians(gen)
    mu_q, var_q = random_gaussians(gen)
    ours = gaussian_kl(mu_p, var_p, mu_q, var_q)
    p = Independent(Normal(mu_p, var_p.sqrt()), 1)
    q = Independent(Normal(mu_q, var_q.sqrt()), 1)
    assert ours.shape == (7,)
    torch.testing.assert_close(ours, kl_divergence(p, q), rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(gaussian_kl(mu_q, var_q, mu_p, var_p), kl_divergence(q, p),
                               rtol=1e-12, atol=1e-12)


def test_gaussian_kl_zero_for_identical_and_asymmetric():
    gen = torch.Generator().manual_seed(1)
    mu, var = random_gaussians(gen)
    assert torch.equal(gaussian_kl(mu, var, mu, var), torch.zeros(7, dtype=torch.float64))
    # N(0, 1) against N(0, 4) in one dimension: 0.5 (1/4 - 1 + ln 4) one way, 0.5 (4 - 1 - ln 4)
    # the other.
    zero, one, four = (torch.tensor([[v]], dtype=torch.float64) for v in (0.0, 1.0, 4.0))
    pq, qp = gaussian_kl(zero, one, zero, four).item(), gaussian_kl(zero, four, zero, one).item()
    assert pq == pytest.approx(0.5 * (0.25 - 1 + math.log(4)))
    assert qp == pytest.approx(0.5 * (4 - 1 - math.log(4)))
    assert pq < qp
    # Equal variances: only the mean term, symmetric.
    assert gaussian_kl(zero, one, one, one).item() == pytest.approx(0.5)
    assert gaussian_kl(one, one, zero, one).item() == pytest.approx(0.5)


def test_kl_score_is_test_model_first(data, fitted):
    other = ProbabilisticEnsemble(2, 2, **SMALL)
    s, a, s2 = toy_dynamics(600, noise=0.2, seed=1)
    other.fit(s, a, s2 + 0.05, epochs=3, batch_size=64, seed=1)
    states, actions = data[0][:50], data[1][:50]
    mu_p, var_p = other.predict(states, actions, delta=True)
    mu_q, var_q = fitted.predict(states, actions, delta=True)
    expected = gaussian_kl(mu_p.double(), var_p.double(), mu_q.double(), var_q.double())
    torch.testing.assert_close(ensemble_kl(other, fitted, states, actions), expected)
    score = kl_score(other, fitted, states, actions)
    assert score == pytest.approx(expected.mean().item(), rel=1e-6)
    assert score != pytest.approx(kl_score(fitted, other, states, actions), rel=1e-2)
    assert kl_score(fitted, fitted, states, actions) == 0.0


# ---------------------------------------------------------------------------- moment matching

def test_moment_match_matches_the_papers_formula():
    gen = torch.Generator().manual_seed(2)
    means = torch.randn(6, 4, 3, generator=gen, dtype=torch.float64) * 3
    variances = torch.rand(6, 4, 3, generator=gen, dtype=torch.float64)
    mu, var = moment_match(means, variances)
    m_count = means.shape[0]
    for i in range(4):
        for d in range(3):
            mu_star = sum(means[m, i, d].item() for m in range(m_count)) / m_count
            second = sum(variances[m, i, d].item() + means[m, i, d].item() ** 2
                         for m in range(m_count)) / m_count
            assert mu[i, d].item() == pytest.approx(mu_star, rel=1e-12)
            assert var[i, d].item() == pytest.approx(second - mu_star ** 2, rel=1e-10)


def test_predict_is_the_moment_matched_mixture(data, fitted):
    s, a = data[0][:40], data[1][:40]
    means, variances = fitted.predict_members(s, a)
    assert means.shape == variances.shape == (4, 40, 2)
    mu, var = fitted.predict(s, a)
    # Mixture of Gaussians, in float64 from the members: mean of means, law of total variance.
    m64, v64 = means.double(), variances.double()
    mu_ref = m64.mean(0)
    var_ref = v64.mean(0) + m64.var(0, correction=0)
    torch.testing.assert_close(mu.double(), mu_ref, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(var.double(), var_ref, rtol=1e-4, atol=1e-9)
    assert (var > 0).all()
    # Next states are the deltas shifted by s; the variances are the same.
    mu_d, var_d = fitted.predict(s, a, delta=True)
    torch.testing.assert_close(mu, mu_d + torch.as_tensor(s))
    assert torch.equal(var, var_d)
    # Chunking does not change the result.
    mu_c, var_c = fitted.predict(s, a, chunk_size=7)
    torch.testing.assert_close(mu_c, mu, rtol=0, atol=1e-6)
    torch.testing.assert_close(var_c, var, rtol=1e-6, atol=0)


# ------------------------------------------------------------------------------------- training

def test_training_learns_toy_dynamics_and_its_noise():
    quiet = toy_dynamics(2000, noise=0.01, seed=3)
    noisy = toy_dynamics(2000, noise=0.1, seed=3)
    models = {}
    for name, (s, a, s2) in {"quiet": quiet, "noisy": noisy}.items():
        model = ProbabilisticEnsemble(2, 2, ensemble_size=5, hidden_sizes=(64, 64))
        losses = model.fit(s, a, s2, epochs=15, batch_size=64, seed=0)
        assert len(losses) == 15 and all(math.isfinite(x) for x in losses)
        # The best achievable NLL: the noise's entropy in standardised delta units.
        noise = 0.01 if name == "quiet" else 0.1
        optimum = sum(0.5 * math.log(2 * math.pi * math.e * (noise / std) ** 2)
                      for std in model.delta_std.tolist())
        assert losses[-1] < losses[0] - 0.3, losses
        assert losses[-1] < optimum + 0.15, (losses, optimum)
        models[name] = model
    s, a, _ = toy_dynamics(500, noise=0.0, seed=4)
    true_delta = 0.1 * torch.as_tensor(a)
    mu_quiet, var_quiet = models["quiet"].predict(s, a, delta=True)
    mu_noisy, var_noisy = models["noisy"].predict(s, a, delta=True)
    # The true delta has std 0.1 per dimension; the quiet model gets it within a few percent.
    assert (mu_quiet - true_delta).abs().mean() < 0.01
    assert (mu_noisy - true_delta).abs().mean() < 0.03
    # Predicted spread tracks the noise (std 0.01 vs 0.1).
    std_quiet, std_noisy = var_quiet.sqrt().median().item(), var_noisy.sqrt().median().item()
    assert std_noisy > 4 * std_quiet
    assert 0.05 < std_noisy < 0.2


def test_batched_forward_equals_member_loop_with_the_same_weights(data, fitted):
    ref = MemberwiseEnsemble.from_ensemble(fitted)
    s, a = data[0][:100], data[1][:100]
    for delta in (False, True):
        mb, vb = fitted.predict_members(s, a, delta=delta)
        ml, vl = ref.predict_members(s, a, delta=delta)
        torch.testing.assert_close(mb, ml, rtol=1e-6, atol=1e-6)
        torch.testing.assert_close(vb, vl, rtol=1e-5, atol=0)
    torch.testing.assert_close(fitted.predict(s, a)[1], ref.predict(s, a)[1], rtol=1e-5, atol=0)


@pytest.mark.parametrize("bootstrap", [True, False])
def test_batched_training_follows_the_member_loop(data, bootstrap):
    """Same seed: same initial weights, bootstrap and minibatches, so the same optimisation path."""
    kwargs = {**SMALL, "bootstrap": bootstrap}
    batched = ProbabilisticEnsemble(2, 2, **kwargs)
    loop = MemberwiseEnsemble(2, 2, **kwargs)
    lb = batched.fit(*data, epochs=2, batch_size=50, seed=5)
    ll = loop.fit(*data, epochs=2, batch_size=50, seed=5)
    assert lb == pytest.approx(ll, rel=1e-5)
    s, a = data[0][:100], data[1][:100]
    mb, vb = batched.predict_members(s, a)
    ml, vl = loop.predict_members(s, a)
    torch.testing.assert_close(mb, ml, rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(vb, vl, rtol=1e-3, atol=1e-8)


@pytest.mark.parametrize("activation", ["relu", "tanh", "elu", "gelu"])
def test_hand_written_backward_follows_autograd_for_every_activation(data, activation):
    """The trainer's backward is written out per activation; the reference's is autograd's."""
    kwargs = {"ensemble_size": 2, "hidden_sizes": (16,), "activation": activation}
    batched, loop = ProbabilisticEnsemble(2, 2, **kwargs), MemberwiseEnsemble(2, 2, **kwargs)
    lb = batched.fit(*data, epochs=2, batch_size=100, seed=3)
    assert lb == pytest.approx(loop.fit(*data, epochs=2, batch_size=100, seed=3), rel=1e-5)
    torch.testing.assert_close(batched.predict_members(data[0][:50], data[1][:50])[0],
                               loop.predict_members(data[0][:50], data[1][:50])[0], rtol=1e-4, atol=1e-5)


def test_fit_ensembles_equals_fitting_each_model_alone(data):
    """Stacked training gives each model what its own fit gives, data of different lengths included."""
    sets = [data, toy_dynamics(600, noise=0.1, seed=4), toy_dynamics(350, noise=0.05, seed=5)]
    seeds = [11, 12, 13]
    alone = [ProbabilisticEnsemble(2, 2, **SMALL) for _ in sets]
    alone_losses = [m.fit(*d, epochs=2, batch_size=64, seed=k) for m, d, k in zip(alone, sets, seeds, strict=False)]
    together = [ProbabilisticEnsemble(2, 2, **SMALL) for _ in sets]
    losses = fit_ensembles(together, sets, epochs=2, batch_size=64, seeds=seeds)
    for m1, m2, l1, l2 in zip(alone, together, alone_losses, losses, strict=False):
        assert l2 == pytest.approx(l1, rel=1e-5) and m2.fit_info == {**m1.fit_info, "losses": l2}
        assert m2.is_fitted
        for k, v in m1.state_dict().items():
            torch.testing.assert_close(m2.state_dict()[k], v, rtol=1e-4, atol=1e-6)
    # The models differ from one another: each trained on its own data with its own seed.
    assert not torch.equal(together[0].weights[0], together[1].weights[0])


def test_fit_ensembles_rejects_bad_input_and_leaves_the_models_alone(data):
    s, a, s2 = data
    models = [ProbabilisticEnsemble(2, 2, **SMALL) for _ in range(2)]
    fit_ensembles(models, [data, data], epochs=1, seeds=[0, 1])
    before = [{k: v.clone() for k, v in m.state_dict().items()} for m in models]
    bad = s2.copy()
    bad[0, 0] = np.nan
    cases = [
        (([], [], []), "at least one model"),
        ((models, [data], [0, 1]), "one dataset and one seed per model"),
        ((models, [data, data], [0]), "one dataset and one seed per model"),
        ((models, [data, (s, a, bad)], [0, 1]), "model 1: next_states contains NaN"),
        ((models, [data, (s, a)], [0, 1]), "model 1"),
        (([models[0], ProbabilisticEnsemble(2, 2, ensemble_size=3, hidden_sizes=(32, 32))], [data, data], [0, 1]),
         "model 1 differs"),
        (([models[0], models[0]], [data, data], [0, 1]), "appears twice"),
        (([models[0], "model"], [data, data], [0, 1]), "ProbabilisticEnsemble"),
        ((models, [data, data], [0, -1]), "seed"),
    ]
    for (ms, ds, seeds), message in cases:
        with pytest.raises(ValueError, match=message):
            fit_ensembles(ms, ds, epochs=1, seeds=seeds)
    with pytest.raises(ValueError, match="epochs"):
        fit_ensembles(models, [data, data], epochs=0, seeds=[0, 1])
    for m, state in zip(models, before, strict=False):
        assert m.is_fitted and m.fit_info["epochs"] == 1
        assert all(torch.equal(v, state[k]) for k, v in m.state_dict().items())


def test_a_warm_start_begins_as_the_init_and_leaves_it_alone(data, fitted):
    s, a, s2 = data
    other = toy_dynamics(400, noise=0.1, seed=7)
    before = {k: v.clone() for k, v in fitted.state_dict().items()}
    warm = ProbabilisticEnsemble(2, 2, **SMALL)
    warm.fit(*other, epochs=1, lr=1e-30, seed=3, init=fitted)  # an update too small to move a weight
    # the init's function (weights, bounds and normalisation), not the new data's statistics
    for k, v in fitted.state_dict().items():
        assert torch.equal(warm.state_dict()[k], v), k
    assert all(torch.equal(v, before[k]) for k, v in fitted.state_dict().items())
    # trained on: it moves from the init; stacked warm starts equal the same fits alone
    alone = ProbabilisticEnsemble(2, 2, **SMALL)
    alone.fit(*other, epochs=2, seed=3, init=fitted)
    assert not torch.equal(alone.weights[0], fitted.weights[0])
    stacked = [ProbabilisticEnsemble(2, 2, **SMALL) for _ in range(2)]
    fit_ensembles(stacked, [other, data], epochs=2, seeds=[3, 4], inits=[fitted, None])
    cold = ProbabilisticEnsemble(2, 2, **SMALL)
    cold.fit(*data, epochs=2, seed=4)
    for one, other in ((stacked[0], alone), (stacked[1], cold)):
        for k, v in other.state_dict().items():
            torch.testing.assert_close(one.state_dict()[k], v, rtol=1e-4, atol=1e-6)
    model = ProbabilisticEnsemble(2, 2, **SMALL)
    for inits, message in (([fitted, fitted], "one init"), ([ProbabilisticEnsemble(2, 2, **SMALL)], "init 0 must be"),
                           ([ProbabilisticEnsemble(2, 2, ensemble_size=3)], "init 0 must be"), ([model], "is one of")):
        with pytest.raises(ValueError, match=message):
            fit_ensembles([model], [data], epochs=1, seeds=[0], inits=inits)
    assert not model.is_fitted


def test_bootstrap_gives_members_different_data(data):
    """Without bootstrap members differ by initial weights only; with it also by their data."""
    preds = {}
    for bootstrap in (True, False):
        model = ProbabilisticEnsemble(2, 2, **SMALL, bootstrap=bootstrap)
        model.fit(*data, epochs=2, batch_size=64, seed=0)
        preds[bootstrap] = model.predict_members(data[0][:50], data[1][:50])[0]
    assert not torch.equal(preds[True], preds[False])


# --------------------------------------------------------------------------- reproducibility

def test_same_seed_is_bit_identical_and_leaves_global_rng_alone(data):
    rng_before = torch.get_rng_state()
    runs = []
    for seed in (7, 7, 8):
        model = ProbabilisticEnsemble(2, 2, **SMALL)
        losses = model.fit(*data, epochs=2, batch_size=64, seed=seed)
        runs.append((losses, model.state_dict(), model.predict(data[0], data[1])))
    assert torch.equal(torch.get_rng_state(), rng_before)
    (l1, sd1, p1), (l2, sd2, p2), (l3, sd3, p3) = runs
    assert l1 == l2
    assert sd1.keys() == sd2.keys()
    assert all(torch.equal(sd1[k], sd2[k]) for k in sd1)
    assert torch.equal(p1[0], p2[0]) and torch.equal(p1[1], p2[1])
    assert l1 != l3
    assert not torch.equal(p1[0], p3[0])


def test_seed_none_draws_and_records_a_seed(data):
    model = ProbabilisticEnsemble(2, 2, ensemble_size=2, hidden_sizes=(8,))
    model.fit(*data, epochs=1, batch_size=128)
    again = ProbabilisticEnsemble(2, 2, ensemble_size=2, hidden_sizes=(8,))
    again.fit(*data, epochs=1, batch_size=128, seed=model.fit_info["seed"], progress=True)
    assert torch.equal(model.predict(data[0], data[1])[0], again.predict(data[0], data[1])[0])


# -------------------------------------------------------------------------------- save, load

def test_save_load_round_trips_with_weights_only(tmp_path, data, fitted):
    path = tmp_path / "pnn.pt"
    fitted.save(path)
    payload = torch.load(path, weights_only=True)
    assert payload["hyperparameters"] == fitted.hyperparameters()
    loaded = ProbabilisticEnsemble.load(path)
    assert loaded.is_fitted and loaded.fit_info == fitted.fit_info
    s, a = data[0], data[1]
    for ours, theirs in zip(fitted.predict(s, a), loaded.predict(s, a), strict=False):
        assert torch.equal(ours, theirs)
    buffer = io.BytesIO()
    loaded.save(buffer)
    buffer.seek(0)
    assert torch.equal(ProbabilisticEnsemble.load(buffer).predict(s, a)[0], fitted.predict(s, a)[0])


def test_load_rejects_other_files(tmp_path):
    path = tmp_path / "other.pt"
    torch.save({"weights": torch.zeros(3)}, path)
    with pytest.raises(ValueError, match="not a saved ProbabilisticEnsemble"):
        ProbabilisticEnsemble.load(path)


# ---------------------------------------------------------------------------------- bad input

def test_bad_training_data_raises(data):
    s, a, s2 = data
    model = ProbabilisticEnsemble(2, 2, **SMALL)
    bad_nan = s2.copy()
    bad_nan[3, 1] = np.nan
    bad_inf = a.copy()
    bad_inf[0, 0] = np.inf
    cases = [
        ((s, a[:-1], s2), "same length"),
        ((s, a, s2[:-1]), "same length"),
        ((s[:, :1], a, s2), r"shape \(N, 2\)"),
        ((s, a[:, :1], s2), r"shape \(N, 2\)"),
        ((s[0], a[0], s2[0]), r"shape \(N, 2\)"),
        ((s, a, bad_nan), "NaN or infinite"),
        ((s, bad_inf, s2), "NaN or infinite"),
        ((s[:1], a[:1], s2[:1]), "at least 2"),
        ((s.astype(str), a, s2), "numeric"),
    ]
    for args, message in cases:
        with pytest.raises(ValueError, match=message):
            model.fit(*args, epochs=1, seed=0)
    for kwargs in ({"epochs": 0}, {"epochs": 2.5}, {"batch_size": 0}, {"lr": -1.0},
                   {"lr": float("nan")}, {"seed": -1}, {"seed": "x"}):
        with pytest.raises(ValueError):
            model.fit(s, a, s2, **{"epochs": 1, **kwargs})
    assert not model.is_fitted


def test_predict_before_fit_and_bad_predict_input_raise(data, fitted):
    s, a, _ = data
    with pytest.raises(ValueError, match="not fitted"):
        ProbabilisticEnsemble(2, 2, **SMALL).predict(s, a)
    with pytest.raises(ValueError, match="not fitted"):
        ProbabilisticEnsemble(2, 2, **SMALL).predict_members(s, a)
    with pytest.raises(ValueError, match="same length"):
        fitted.predict(s, a[:-1])
    with pytest.raises(ValueError, match=r"shape \(N, 2\)"):
        fitted.predict(s[:, :1], a)
    with pytest.raises(ValueError, match="NaN"):
        fitted.predict(np.full_like(s, np.nan), a)
    with pytest.raises(ValueError):
        gaussian_kl(torch.zeros(3), torch.ones(3), torch.zeros(3), torch.zeros(3))
    with pytest.raises(ValueError):
        gaussian_kl(torch.zeros(3), torch.ones(3), torch.zeros(4), torch.ones(4))
    with pytest.raises(ValueError, match="disagree"):
        kl_score(fitted, ProbabilisticEnsemble(3, 2, **SMALL), s, a)


@pytest.mark.parametrize("kwargs", [
    {"state_dim": 0}, {"action_dim": -1}, {"ensemble_size": 0}, {"hidden_sizes": (32, 0)},
    {"hidden_sizes": 32}, {"activation": "swish"}, {"init_min_logvar": 1.0},
    {"logvar_bound_penalty": -0.1},
])
def test_bad_hyperparameters_raise(kwargs):
    args = {"state_dim": 2, "action_dim": 2, **kwargs}
    with pytest.raises(ValueError):
        ProbabilisticEnsemble(**args)


# --------------------------------------------------------------------------------- rollouts

def test_transitions_from_rollouts_broadcasts_open_loop_plans():
    plans, envs, steps = 3, 4, 5
    obs = np.arange(plans * envs * (steps + 1) * 2, dtype=np.float32).reshape(plans, envs,
                                                                              steps + 1, 2)
    acts = np.random.default_rng(0).normal(size=(plans, 1, steps, 1))
    s, a, s2 = transitions_from_rollouts(obs, acts)
    assert s.shape == s2.shape == (plans * envs * steps, 2) and a.shape == (plans * envs * steps, 1)
    assert np.array_equal(s[0], obs[0, 0, 0]) and np.array_equal(s2[0], obs[0, 0, 1])
    assert np.array_equal(s2[steps - 1], obs[0, 0, steps])
    assert np.array_equal(a[steps:2 * steps], acts[0, 0].astype(np.float32))  # env 1 of plan 0
    with pytest.raises(ValueError, match="one fewer"):
        transitions_from_rollouts(obs, acts[..., :-1, :])
    with pytest.raises(ValueError, match="broadcast"):
        transitions_from_rollouts(obs, np.zeros((2, 1, steps, 1)))
