"""Baselines beside the LMN, on the same regressors and the same protocol.

- :func:`linear_arx`: linear ARX, i.e. one global linear model per output fitted by least squares: exactly the
  HBT's step I (an LMN with one leaf, Phi_1 = 1), so the comparison isolates what the partition adds.
- :class:`MLPIdentifier`: a multi-layer perceptron per output (scikit-learn, the ``report`` extra). The paper does
  not say how its MLP was built; ours is trained fairly and says how: inputs and target standardised on the
  training rows, one hidden layer of ``hidden`` tanh units, L-BFGS (full batch, up to ``max_iter`` iterations,
  L2 penalty ``alpha``), the best of ``n_seeds`` random initialisations by training loss.
"""

from __future__ import annotations

import time
import warnings

import numpy as np

from .identifier import VehicleIdentifier
from .regressors import max_lag, regressor_matrix, resolve_regressors
from .schema import INPUTS, OUTPUTS, validate_drive

__all__ = ["linear_arx", "MLPIdentifier"]


def linear_arx(regressors="paper") -> VehicleIdentifier:
    """An unfitted linear ARX model on the given regressors (an LMN restricted to one local model)."""
    return VehicleIdentifier(regressors, max_leaves=1, criterion="max_leaves")


class _StandardisedMLP:
    """One output's MLP with the standardisation folded in; quacks like a LocalModelNetwork for prediction."""

    n_leaves = 0

    def __init__(self, mlp, mx, sx, my, sy):
        self.mlp, self.mx, self.sx, self.my, self.sy = mlp, mx, sx, my, sy

    def predict(self, u):
        return self.mlp.predict((np.atleast_2d(u) - self.mx) / self.sx) * self.sy + self.my

    def predict_one(self, u):
        return float(self.predict(np.asarray(u, dtype=float)[None, :])[0])


class MLPIdentifier(VehicleIdentifier):
    """MLP baseline with :class:`VehicleIdentifier`'s ``predict`` / ``score`` (both modes). Needs scikit-learn."""

    def __init__(self, regressors="paper", *, hidden: int = 10, alpha: float = 1e-3, max_iter: int = 1000,
                 n_seeds: int = 3, random_state: int = 0):
        super().__init__(regressors)
        self.hidden = hidden
        self.alpha = alpha
        self.max_iter = max_iter
        self.n_seeds = n_seeds
        self.random_state = random_state

    def describe(self) -> str:
        return (f"MLP {self.hidden} tanh units, L-BFGS {self.max_iter} it., alpha {self.alpha:g}, standardised, "
                f"best of {self.n_seeds} seeds by training loss")

    def fit(self, df, progress=None):
        try:
            from sklearn.exceptions import ConvergenceWarning
            from sklearn.neural_network import MLPRegressor
        except ImportError as err:  # pragma: no cover - depends on the environment
            raise ImportError("the MLP baseline needs scikit-learn: pip install 'online-lmn[report]'") from err
        specs = resolve_regressors(self.regressors)
        lag = max_lag(specs)
        df = validate_drive(df, min_rows=lag + 20, source="training data")
        signals = {c: df[c].to_numpy(dtype=float) for c in INPUTS + OUTPUTS}
        self.specs_, self.max_lag_, self.networks_, self.history_, self.fit_time_ = specs, lag, {}, {}, {}
        for name, spec in specs.items():
            t0 = time.perf_counter()
            u = regressor_matrix(signals, spec, lag)
            y = signals[name][lag:]
            mx, sx = u.mean(axis=0), u.std(axis=0)
            sx = np.where(sx > 0, sx, 1.0)
            my, sy = float(y.mean()), float(y.std()) or 1.0
            zu, zy = (u - mx) / sx, (y - my) / sy
            best = None
            for seed in range(self.n_seeds):
                mlp = MLPRegressor(hidden_layer_sizes=(self.hidden,), activation="tanh", solver="lbfgs",
                                   alpha=self.alpha, max_iter=self.max_iter,
                                   random_state=self.random_state + seed)
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore", ConvergenceWarning)
                    mlp.fit(zu, zy)
                loss = float(np.mean((mlp.predict(zu) - zy) ** 2))
                if best is None or loss < best[0]:
                    best = (loss, mlp)
            self.networks_[name] = _StandardisedMLP(best[1], mx, sx, my, sy)
            self.fit_time_[name] = time.perf_counter() - t0
            if progress is not None:
                progress(name)
        self.n_train_ = len(df)
        return self

    def save(self, path):
        raise NotImplementedError("the MLP baseline is for comparison only and is not saved")
