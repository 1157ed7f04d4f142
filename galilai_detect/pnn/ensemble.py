"""An ensemble of probabilistic neural networks modelling one-step dynamics, trained as one module.

Each of the M members is an MLP from (state, action) to a mean and a log-variance of the
next-state *change* ``delta = s' - s``; members are reported as next-state Gaussians by adding
``s`` back. All members live in the same tensors (weights of shape (M, in, out)) and run in one
batched forward (``torch.baddbmm``), so training M members costs one forward and one backward
per minibatch instead of M of each; :func:`fit_ensembles` stacks the members of several
ensembles the same way. The training loop, with its backward pass written out, is
:mod:`galilai_detect.pnn.stacked`.

The design follows the PETS line of models (Chua et al. 2018) as mbrl-lib implements it: each
member's log-variance is soft-clamped with softplus between a learned upper and lower bound
(initially 0.5 and -10), a small penalty keeps those bounds tight, the loss is the Gaussian
negative log-likelihood summed over members, and each member trains on its own bootstrap
resample of the data. Inputs and targets are standardised with the training data's statistics,
kept as buffers so they travel with the weights.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from typing import Any, BinaryIO

import numpy as np
import torch
from torch import Tensor

from galilai_detect.jsonable import to_jsonable
from galilai_detect.pnn.stacked import StackedParameters, check_finite_losses, train_stacked
from galilai_detect.pnn.training import (
    ACTIVATIONS,
    check_fit_arguments,
    check_hyperparameters,
    check_inputs,
    check_transitions,
    epoch_orders,
    init_layers,
    mean_std,
    soft_bound_logvar,
)
from galilai_detect.seeding import resolve_seed

__all__ = ["ProbabilisticEnsemble", "fit_ensembles", "moment_match", "ensemble_state", "ensemble_from_state"]

_FORMAT = "galilai_detect.pnn.ProbabilisticEnsemble"
_FORMAT_VERSION = 1


def moment_match(means: Tensor, variances: Tensor, dim: int = 0) -> tuple[Tensor, Tensor]:
    """The single Gaussian with the mean and variance of a uniform mixture of diagonal Gaussians.

    The mixture's components are indexed by ``dim``. With members m = 1..M::

        mu*  = mean_m mu_m
        var* = mean_m (var_m + mu_m^2) - mu*^2            (the paper's formula)
             = mean_m var_m + mean_m (mu_m - mu*)^2        (law of total variance)

    The second, algebraically identical form is the one computed: it does not subtract two large
    numbers (float32 next states of magnitude ~10 with variances ~1e-6 would lose every digit in
    the first form). The result is clamped at 0 against any remaining roundoff.
    """
    if means.shape != variances.shape:
        raise ValueError(f"means and variances must have the same shape, got {tuple(means.shape)} "
                         f"and {tuple(variances.shape)}")
    mu = means.mean(dim=dim)
    spread = (means - mu.unsqueeze(dim)).square().mean(dim=dim)
    return mu, (variances.mean(dim=dim) + spread).clamp_min(0.0)


class ProbabilisticEnsemble(torch.nn.Module):
    """M probabilistic dynamics models ``(s, a) -> N(s + mu(s, a), diag(var(s, a)))``.

    Args:
        state_dim: Dimension of a state (observation) vector.
        action_dim: Dimension of an action vector.
        ensemble_size: Number of members M (the paper uses 10).
        hidden_sizes: Widths of the hidden layers of every member (mbrl-lib's PETS default:
            four layers of 200). May be empty: a linear-Gaussian model.
        activation: Hidden activation: one of ``"silu"`` (default), ``"relu"``, ``"tanh"``,
            ``"elu"``, ``"gelu"``.
        bootstrap: Train each member on its own resample (with replacement) of the data, as in
            Lakshminarayanan et al. and PETS; if False, all members see the same minibatches and
            differ only by their initial weights.
        init_max_logvar: Initial soft upper bound of the log-variance, in the standardised
            target space. Learned, per member and output dimension.
        init_min_logvar: Initial soft lower bound of the log-variance, likewise learned.
        logvar_bound_penalty: Weight of ``sum(max_logvar) - sum(min_logvar)`` added to the loss,
            which keeps the learned bounds from drifting apart.

    Use ``fit`` (which initialises the weights from its seed), then ``predict``,
    ``predict_members`` or :func:`galilai_detect.pnn.kl_score`. Inputs may be numpy arrays or
    tensors of shape (N, dim); outputs are float32 tensors on the module's device.
    """

    def __init__(
        self,
        state_dim: int,
        action_dim: int,
        *,
        ensemble_size: int = 10,
        hidden_sizes: Sequence[int] = (200, 200, 200, 200),
        activation: str = "silu",
        bootstrap: bool = True,
        init_max_logvar: float = 0.5,
        init_min_logvar: float = -10.0,
        logvar_bound_penalty: float = 0.01,
    ) -> None:
        super().__init__()
        hidden = check_hyperparameters(state_dim, action_dim, ensemble_size, hidden_sizes,
                                       activation, init_max_logvar, init_min_logvar,
                                       logvar_bound_penalty)
        self.state_dim = int(state_dim)
        self.action_dim = int(action_dim)
        self.ensemble_size = int(ensemble_size)
        self.hidden_sizes = hidden
        self.activation = activation
        self.bootstrap = bool(bootstrap)
        self.init_max_logvar = float(init_max_logvar)
        self.init_min_logvar = float(init_min_logvar)
        self.logvar_bound_penalty = float(logvar_bound_penalty)
        self._act = ACTIVATIONS[activation][0]
        #: Seed, settings and per-epoch losses of the last ``fit`` (empty before).
        self.fit_info: dict[str, Any] = {}

        m, d = self.ensemble_size, self.state_dim
        sizes = self.layer_sizes
        # Allocated empty: the weights come from ``fit``'s seed (no global RNG is used).
        self.weights = torch.nn.ParameterList(
            [torch.nn.Parameter(torch.empty(m, i, o)) for i, o in zip(sizes[:-1], sizes[1:], strict=False)])
        self.biases = torch.nn.ParameterList(
            [torch.nn.Parameter(torch.empty(m, 1, o)) for o in sizes[1:]])
        self.max_logvar = torch.nn.Parameter(torch.full((m, 1, d), self.init_max_logvar))
        self.min_logvar = torch.nn.Parameter(torch.full((m, 1, d), self.init_min_logvar))
        n_in = self.state_dim + self.action_dim
        self.register_buffer("input_mean", torch.zeros(n_in))
        self.register_buffer("input_std", torch.ones(n_in))
        self.register_buffer("delta_mean", torch.zeros(d))
        self.register_buffer("delta_std", torch.ones(d))
        self.register_buffer("fitted", torch.tensor(False))

    # ----------------------------------------------------------------------------------- basics

    @property
    def layer_sizes(self) -> list[int]:
        """Widths from the input through the hidden layers to the output (mean and log-var)."""
        return [self.state_dim + self.action_dim, *self.hidden_sizes, 2 * self.state_dim]

    @property
    def is_fitted(self) -> bool:
        return bool(self.fitted)

    def hyperparameters(self) -> dict[str, Any]:
        """The constructor arguments, as plain Python values."""
        return {
            "state_dim": self.state_dim,
            "action_dim": self.action_dim,
            "ensemble_size": self.ensemble_size,
            "hidden_sizes": list(self.hidden_sizes),
            "activation": self.activation,
            "bootstrap": self.bootstrap,
            "init_max_logvar": self.init_max_logvar,
            "init_min_logvar": self.init_min_logvar,
            "logvar_bound_penalty": self.logvar_bound_penalty,
        }

    def extra_repr(self) -> str:
        return ", ".join(f"{k}={v!r}" for k, v in self.hyperparameters().items())

    @property
    def _device(self) -> torch.device:
        return self.max_logvar.device

    def reset_parameters(self, generator: torch.Generator) -> None:
        """Draw fresh initial weights from ``generator``; reset the log-variance bounds."""
        with torch.no_grad():
            for (w, b), w_param, b_param in zip(
                    init_layers(generator, self.ensemble_size, self.layer_sizes),
                    self.weights, self.biases, strict=False):
                w_param.copy_(w)
                b_param.copy_(b)
            self.max_logvar.fill_(self.init_max_logvar)
            self.min_logvar.fill_(self.init_min_logvar)

    # ---------------------------------------------------------------------------------- forward

    def forward(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """Standardised inputs -> standardised delta mean and bounded log-variance, per member.

        ``x`` has shape (M, B, in) (one minibatch per member) or (B, in) / (1, B, in) (the same
        inputs for every member); the outputs have shape (M, B, state_dim).
        """
        if x.ndim == 2:
            x = x.unsqueeze(0)
        h = x.expand(self.ensemble_size, -1, -1) if x.shape[0] == 1 else x
        last = len(self.weights) - 1
        for i, (w, b) in enumerate(zip(self.weights, self.biases, strict=False)):
            h = torch.baddbmm(b, h, w)
            if i < last:
                h = self._act(h)
        mean, raw_logvar = h.split(self.state_dim, dim=-1)
        return mean, soft_bound_logvar(raw_logvar, self.min_logvar, self.max_logvar)

    def _normalised_inputs(self, states: Tensor, actions: Tensor) -> Tensor:
        return (torch.cat([states, actions], dim=-1) - self.input_mean) / self.input_std

    # ------------------------------------------------------------------------------------- fit

    def fit(
        self,
        states: Any,
        actions: Any,
        next_states: Any,
        *,
        epochs: int = 40,
        batch_size: int = 256,
        lr: float = 1e-3,
        seed: int | None = None,
        progress: bool = False,
        init: "ProbabilisticEnsemble | None" = None,
    ) -> list[float]:
        """Initialise from ``seed`` and train all members on transitions ``(s, a) -> s'``.

        Every epoch is a full pass over each member's (bootstrapped) data in shuffled minibatches
        of ``batch_size`` (the last one smaller); each minibatch is one Adam step on the Gaussian
        negative log-likelihood of the standardised deltas, summed over members, plus the bound
        penalty. Calling ``fit`` again starts over (new statistics, new weights).

        Reproducibility: all randomness (weights, bootstrap, shuffles) comes from a private
        ``torch.Generator`` seeded with ``seed``; the global RNGs are neither read nor advanced.
        On CPU the same seed gives bit-identical weights and losses on the same machine, torch
        build and ``torch.get_num_threads()``: the kernels used here are deterministic on CPU, so
        ``torch.use_deterministic_algorithms`` is not needed (a different thread count may change
        the last bits of matrix products). ``seed=None`` draws a seed from OS entropy; it is
        recorded in ``fit_info["seed"]``.

        Threads: torch's current setting (``torch.get_num_threads()``, one per core unless set).
        For networks this small one thread is faster, much faster on a busy machine: the
        detectors train inside :func:`galilai_detect.torch_threads.torch_threads` (one thread by
        default); a direct caller can do the same, ``with torch_threads(1): model.fit(...)``.

        Args:
            states: Array of shape (N, state_dim), finite, N >= 2.
            actions: Array of shape (N, action_dim), finite.
            next_states: Array of shape (N, state_dim), finite.
            epochs: Full passes over the data (the paper: 40).
            batch_size: Minibatch size per member.
            lr: Adam's learning rate (the paper: 1e-3).
            seed: Seed of the initial weights, bootstrap resamples and shuffles.
            progress: Show a progress bar over epochs.
            init: A fitted ensemble of the same hyperparameters to start from instead of fresh
                weights (a warm start: its weights, log-variance bounds and normalisation; the
                seed still draws the bootstrap resamples and minibatch orders).

        Returns:
            Per epoch, the mean training NLL per transition (nats, summed over state dimensions,
            in standardised delta units, averaged over members; without the bound penalty).
        """
        return fit_ensembles([self], [(states, actions, next_states)], epochs=epochs,
                             batch_size=batch_size, lr=lr, seeds=[seed], progress=progress, inits=[init])[0]

    def _prepare_fit(self, s: Tensor, a: Tensor, s2: Tensor, generator: torch.Generator,
                     init: "ProbabilisticEnsemble | None" = None) -> tuple[Tensor, Tensor]:
        """Set the normalisation from the data and draw the initial weights; the standardised data.

        With ``init`` (a warm start), its weights, log-variance bounds and normalisation instead:
        the model starts as the function ``init`` computes, in ``init``'s standardised units."""
        x_raw = torch.cat([s, a], dim=-1)
        delta = s2 - s
        with torch.no_grad():
            if init is None:
                stats = (*mean_std(x_raw), *mean_std(delta))
            else:
                stats = (init.input_mean, init.input_std, init.delta_mean, init.delta_std)
            for buf, value in zip((self.input_mean, self.input_std, self.delta_mean,
                                   self.delta_std), stats, strict=False):
                buf.copy_(value)
            self.fitted.fill_(False)
        x = (x_raw - self.input_mean) / self.input_std
        y = (delta - self.delta_mean) / self.delta_std
        if init is None:
            self.reset_parameters(generator)
        else:
            with torch.no_grad():
                for target, source in zip([*self.weights, *self.biases, self.max_logvar, self.min_logvar],
                                          [*init.weights, *init.biases, init.max_logvar, init.min_logvar], strict=True):
                    target.copy_(source)
        return x, y

    # --------------------------------------------------------------------------------- predict

    def _check_fitted(self) -> None:
        if not self.is_fitted:
            raise ValueError("this ProbabilisticEnsemble is not fitted yet: call fit() (or load a "
                             "fitted one) before predicting")

    @torch.no_grad()
    def predict_members(self, states: Any, actions: Any, *, delta: bool = False,
                        chunk_size: int = 8192) -> tuple[Tensor, Tensor]:
        """Each member's Gaussian: means and variances of shape (M, N, state_dim).

        Of the next state by default; of the change ``s' - s`` with ``delta=True``. Inputs are
        processed ``chunk_size`` rows at a time to bound memory.
        """
        self._check_fitted()
        s, a = check_inputs(states, actions, self.state_dim, self.action_dim, self._device)
        if not (isinstance(chunk_size, int) and chunk_size >= 1):
            raise ValueError(f"chunk_size must be a positive int, got {chunk_size!r}")
        means, variances = [], []
        for start in range(0, len(s), chunk_size):
            sc, ac = s[start:start + chunk_size], a[start:start + chunk_size]
            mean, logvar = self(self._normalised_inputs(sc, ac))
            mean = mean * self.delta_std + self.delta_mean
            if not delta:
                mean = mean + sc
            means.append(mean)
            variances.append(torch.exp(logvar) * self.delta_std.square())
        m, d = self.ensemble_size, self.state_dim
        if not means:
            return torch.empty(m, 0, d, device=self._device), torch.empty(m, 0, d, device=self._device)
        return torch.cat(means, dim=1), torch.cat(variances, dim=1)

    @torch.no_grad()
    def predict(self, states: Any, actions: Any, *, delta: bool = False,
                chunk_size: int = 8192) -> tuple[Tensor, Tensor]:
        """The ensemble as one Gaussian per input: mean and variance of shape (N, state_dim).

        The uniform mixture of the members, moment-matched (:func:`moment_match`). Of the next
        state by default; of the change ``s' - s`` with ``delta=True`` (the variance is the same).
        """
        self._check_fitted()
        s, a = check_inputs(states, actions, self.state_dim, self.action_dim, self._device)
        means, variances = self.predict_members(s, a, delta=True, chunk_size=chunk_size)
        mean, var = moment_match(means, variances, dim=0)
        return (mean if delta else mean + s), var

    # ------------------------------------------------------------------------------ save, load

    def save(self, path: str | os.PathLike[str] | BinaryIO) -> None:
        """Write hyperparameters, weights, normalisation and fit info with ``torch.save``.

        The file holds only tensors and plain Python values, so ``torch.load(path,
        weights_only=True)`` reads it; :meth:`load` rebuilds the model.
        """
        payload = {
            "format": _FORMAT,
            "version": _FORMAT_VERSION,
            "hyperparameters": self.hyperparameters(),
            "state_dict": {k: v.detach().cpu().clone() for k, v in self.state_dict().items()},
            "fit_info": to_jsonable(self.fit_info),  # plain data: what weights_only loading accepts
        }
        torch.save(payload, path)

    @classmethod
    def load(cls, path: str | os.PathLike[str] | BinaryIO,
             map_location: str | torch.device | None = "cpu") -> "ProbabilisticEnsemble":
        """Rebuild a model written by :meth:`save` (read with ``weights_only=True``)."""
        payload = torch.load(path, map_location=map_location, weights_only=True)
        if not isinstance(payload, dict) or payload.get("format") != _FORMAT:
            raise ValueError("not a saved ProbabilisticEnsemble")
        if payload.get("version") != _FORMAT_VERSION:
            raise ValueError(f"unsupported ProbabilisticEnsemble file version "
                             f"{payload.get('version')!r} (this code reads {_FORMAT_VERSION})")
        model = cls(**payload["hyperparameters"])
        model.load_state_dict(payload["state_dict"])
        model.fit_info = dict(payload.get("fit_info", {}))
        if map_location is not None:
            model.to(map_location)
        return model


def fit_ensembles(
    models: Sequence[ProbabilisticEnsemble],
    data: Sequence[tuple[Any, Any, Any]],
    *,
    epochs: int = 40,
    batch_size: int = 256,
    lr: float = 1e-3,
    seeds: Sequence[int | None],
    progress: bool = False,
    inits: Sequence["ProbabilisticEnsemble | None"] | None = None,
) -> list[list[float]]:
    """Fit several ensembles of one architecture, each on its own data with its own seed, together.

    ``fit_ensembles(models, data, seeds=seeds)`` leaves every model as ``models[k].fit(*data[k],
    seed=seeds[k])`` would (the same initial weights, bootstrap resamples, minibatches and Adam
    updates, up to floating-point roundoff: the batched matrix products may round differently
    for another stack size), but the members of all models train as one stacked module: one
    ``baddbmm`` per layer and minibatch for all of them. Models whose data
    have the same number of rows train together; each group of lengths trains in turn.

    Args:
        models: Ensembles with the same hyperparameters, on one device.
        data: Per model, its ``(states, actions, next_states)``.
        epochs: As for :meth:`ProbabilisticEnsemble.fit`, the same for all.
        batch_size: As for :meth:`ProbabilisticEnsemble.fit`.
        lr: As for :meth:`ProbabilisticEnsemble.fit`.
        seeds: Per model, the seed of its fit (``None``: fresh entropy, recorded in ``fit_info``).
        progress: Show a progress bar over epochs.
        inits: Per model, ``None`` (initial weights from its seed, normalisation from its data:
            the default) or a fitted ensemble of the same hyperparameters to start from (a warm
            start: its weights, log-variance bounds and normalisation; the seed still draws the
            bootstrap resamples and minibatch orders). ``None``: no warm start for any.

    Returns:
        Per model, its per-epoch losses (what its ``fit`` returns).

    Raises:
        ValueError: models of different hyperparameters or devices, ``data``, ``seeds`` or
            ``inits`` not one per model, an init that is unfitted or of other hyperparameters,
            bad training data (naming the model) or bad arguments; nothing is changed.
        RuntimeError: the training of some model diverged.
    """
    models = list(models)
    data, seeds = list(data), list(seeds)
    if not models:
        raise ValueError("fit_ensembles needs at least one model")
    if not all(isinstance(m, ProbabilisticEnsemble) for m in models):
        raise ValueError("fit_ensembles fits ProbabilisticEnsemble models")
    if len(data) != len(models) or len(seeds) != len(models):
        raise ValueError(f"need one dataset and one seed per model: {len(models)} models, {len(data)} "
                         f"datasets, {len(seeds)} seeds")
    spec, device = models[0].hyperparameters(), models[0]._device
    for k, m in enumerate(models):
        if m.hyperparameters() != spec or m._device != device:
            raise ValueError(f"model {k} differs from model 0 in its hyperparameters or device: "
                             f"{m.hyperparameters()} on {m._device} vs {spec} on {device}")
    if len({id(m) for m in models}) != len(models):
        raise ValueError("a model appears twice in fit_ensembles' models")
    inits = [None] * len(models) if inits is None else list(inits)
    if len(inits) != len(models):
        raise ValueError(f"need one init (or None) per model: {len(models)} models, {len(inits)} inits")
    for k, init in enumerate(inits):
        if init is None:
            continue
        if any(init is m for m in models):
            raise ValueError(f"init {k} is one of the models being fitted")
        if not isinstance(init, ProbabilisticEnsemble) or init.hyperparameters() != spec or not init.is_fitted:
            raise ValueError(f"init {k} must be a fitted ProbabilisticEnsemble of model {k}'s hyperparameters {spec}")
    check_fit_arguments(epochs, batch_size, lr, None)
    for seed in seeds:
        check_fit_arguments(epochs, batch_size, lr, seed)
    checked = []
    for k, (m, item) in enumerate(zip(models, data, strict=False)):
        try:
            states, actions, next_states = item
            checked.append(check_transitions(states, actions, next_states, m.state_dim, m.action_dim, device))
        except (TypeError, ValueError) as exc:
            prefix = "" if len(models) == 1 else f"model {k}: "
            raise ValueError(f"{prefix}{exc}") from None
    seeds = [resolve_seed(seed) % 2**64 for seed in seeds]  # torch's generators take 64 bits (explicit seeds are below)

    losses: list[list[float]] = [[] for _ in models]
    by_length: dict[int, list[int]] = {}
    for k, (s, _, _) in enumerate(checked):
        by_length.setdefault(len(s), []).append(k)
    for n, group in by_length.items():
        _fit_group([models[k] for k in group], [checked[k] for k in group], [seeds[k] for k in group], n,
                   epochs, batch_size, float(lr), progress, [losses[k] for k in group], [inits[k] for k in group])
    for m, seed, (s, _, _), loss in zip(models, seeds, checked, losses, strict=False):
        with torch.no_grad():
            m.fitted.fill_(True)
        m.fit_info = {"seed": seed, "epochs": int(epochs), "batch_size": int(batch_size),
                      "lr": float(lr), "n_transitions": len(s), "losses": list(loss)}
    return losses


def _fit_group(models: list[ProbabilisticEnsemble], data: list[tuple[Tensor, Tensor, Tensor]],
               seeds: list[int], n: int, epochs: int, batch_size: int, lr: float, progress: bool,
               losses: list[list[float]], inits: list["ProbabilisticEnsemble | None"]) -> None:
    """Train models whose data all have ``n`` rows as one stack; append their epoch losses."""
    generators = [torch.Generator().manual_seed(seed) for seed in seeds]
    xs, ys = zip(*(m._prepare_fit(*d, g, init)
                   for m, d, g, init in zip(models, data, generators, inits, strict=True)), strict=False)
    first, members = models[0], models[0].ensemble_size
    params = StackedParameters(
        [torch.cat([m.weights[i] for m in models]) for i in range(len(first.weights))],
        [torch.cat([m.biases[i] for m in models]) for i in range(len(first.biases))],
        torch.cat([m.max_logvar for m in models]), torch.cat([m.min_logvar for m in models]))
    device = first._device
    # Model k's rows sit at k * n ... (k + 1) * n - 1 of the stacked data.
    offsets = torch.arange(len(models), device=device).repeat_interleave(members).unsqueeze(1) * n
    streams = [epoch_orders(g, n, members, epochs, first.bootstrap) for g in generators]
    orders = (torch.cat([o.to(device).expand(members, -1) for o in per_model]) + offsets
              for per_model in zip(*streams, strict=False))
    if progress:
        from tqdm.auto import tqdm

        orders = tqdm(orders, total=epochs, desc="PNN ensemble", unit="epoch")

    def record(epoch_losses: Tensor) -> None:
        for loss, value in zip(losses, epoch_losses.tolist(), strict=False):
            loss.append(value)
        check_finite_losses(epoch_losses, len(losses[0]))

    train_stacked(params, torch.cat(xs), torch.cat(ys), orders, groups=members, batch_size=batch_size,
                  lr=lr, penalty=first.logvar_bound_penalty, activation=first.activation, on_epoch=record)
    with torch.no_grad():
        for k, m in enumerate(models):
            rows = slice(k * members, (k + 1) * members)
            for target, source in zip([*m.weights, *m.biases, m.max_logvar, m.min_logvar], params.all(), strict=False):
                target.copy_(source[rows])


def ensemble_state(model: ProbabilisticEnsemble, prefix: str) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """A fitted ensemble as a detector state's parts: its tensors as arrays named ``prefix + key``,
    and ``{"hyperparameters", "fit_info"}`` as JSON-ready meta (read back by :func:`ensemble_from_state`)."""
    arrays = {prefix + k: v.detach().cpu().numpy() for k, v in model.state_dict().items()}
    return arrays, {"hyperparameters": model.hyperparameters(), "fit_info": to_jsonable(model.fit_info)}


def ensemble_from_state(meta: Mapping[str, Any], arrays: Mapping[str, np.ndarray], prefix: str,
                        what: str = "meta['model']") -> ProbabilisticEnsemble:
    """The fitted ensemble :func:`ensemble_state` gave ``meta`` and ``arrays`` for; ``ValueError``
    for hyperparameters it refuses, tensors missing, extra, of other shapes or dtypes or not
    finite, or a model marked unfitted."""
    from galilai_detect.persistence import state_value

    hyper = state_value(meta, "hyperparameters", dict, what)
    try:
        model = ProbabilisticEnsemble(**hyper)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"invalid model hyperparameters: {exc}") from exc
    tensors = {k[len(prefix):]: v for k, v in arrays.items() if k.startswith(prefix)}
    expected = model.state_dict()
    if set(tensors) != set(expected):
        raise ValueError(f"the model's tensors are {sorted(tensors)}, expected {sorted(expected)}")
    for k, v in expected.items():
        a = tensors[k]
        if a.shape != tuple(v.shape) or a.dtype != v.numpy().dtype:
            raise ValueError(f"model tensor {k!r} has shape {a.shape} and dtype {a.dtype}, expected "
                             f"{tuple(v.shape)} and {v.numpy().dtype}")
        if np.issubdtype(a.dtype, np.floating) and not np.isfinite(a).all():
            raise ValueError(f"model tensor {k!r} is not finite")
    model.load_state_dict({k: torch.from_numpy(np.array(a)) for k, a in tensors.items()})
    if not model.is_fitted:
        raise ValueError("the model is marked unfitted")
    model.fit_info = dict(state_value(meta, "fit_info", dict, what))
    return model
