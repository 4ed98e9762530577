"""Baselines beside the LMN, on the same protocol.

- :func:`linear_arx`: linear ARX, one global linear model per output fitted by least squares: exactly the HBT's
  step I (an LMN with one leaf, Phi_1 = 1), so the comparison isolates what the partition adds.
- :class:`MLPIdentifier`: a multi-layer perceptron per output on the same NARX regressors (scikit-learn, the
  ``report`` extra). The paper does not say how its MLP was built; ours is trained fairly and says how: inputs and
  target standardised on the training rows, one hidden layer of ``hidden`` tanh units, L-BFGS (full batch, up to
  ``max_iter`` iterations, L2 penalty ``alpha``), the best of ``n_seeds`` random initialisations by training loss;
  with ``target="delta"`` (the default) it learns the change ``y(k) - y(k-1)`` (a strong, common choice for dynamic
  data: the network need not reproduce the persistence part; on development seeds 1191-1195, both cars, every
  scenario, the ``extended`` regressors, its virtual sensors' RMSE 0.20x (vx), 0.89x (ay, the yaw rate) that of
  ``target="level"``), with ``"level"`` ``y(k)`` itself, as the demo's MLP on the paper's regressors.
- :class:`SingleTrack` (:mod:`online_lmn.singletrack`): the linear bicycle model fitted by output error, with the
  sensors' and the steering's zero errors and a weak prior on its parameters, the physical model a vehicle-dynamics
  engineer would use for ay and yaw rate.
- :class:`SingleTrackEKF` (:mod:`online_lmn.singletrack_ekf`): the same model online, an extended Kalman filter
  that tracks a stiffness factor, a steering gain and a steering offset (as openpilot's paramsd does) and, with
  one output's sensor out, estimates it from the other.
"""

from __future__ import annotations

import time
import warnings

import numpy as np

from .envelope import RANGE_MARGIN
from .identifier import NARXPredictions, VehicleIdentifier
from .narx import narx_design
from .params import Hyperparameters, Interval, Options
from .regressors import DEFAULT_PRESET, DRIVES, max_lag, resolve_regressors, signals_used
from .schema import validate_drive
from .singletrack import SingleTrack
from .singletrack_ekf import SingleTrackEKF

__all__ = ["linear_arx", "MLPIdentifier", "SingleTrack", "SingleTrackEKF"]


def linear_arx(regressors=DEFAULT_PRESET, drive: str = "fwd") -> VehicleIdentifier:
    """An unfitted linear ARX model on the given regressors (an LMN restricted to one local model, equation
    error as ARX is defined)."""
    return VehicleIdentifier(regressors, drive=drive, max_leaves=1, criterion="max_leaves", training="one-step")


class _StandardisedMLP:
    """One output's MLP with the standardisation (and the delta target) folded in: ``predict`` / ``predict_one``
    on physical regressors, as the free run expects."""

    n_leaves = 0

    def __init__(self, mlp, mx, sx, my, sy, persistence_column):
        self.mlp, self.mx, self.sx, self.my, self.sy = mlp, mx, sx, my, sy
        self.persistence_column = persistence_column  # y(k-1)'s column when the target is the change

    def predict(self, u):
        u = np.atleast_2d(u)
        out = self.mlp.predict((u - self.mx) / self.sx) * self.sy + self.my
        return out + u[:, self.persistence_column] if self.persistence_column is not None else out

    def predict_one(self, u):
        return float(self.predict(np.asarray(u, dtype=float)[None, :])[0])


class MLPIdentifier(NARXPredictions, Hyperparameters):
    """MLP baseline with the identifiers' ``predict`` / ``score`` in every mode. Needs scikit-learn.

    With ``observer`` (the default) its virtual sensors are corrected by the measured ay's network residual as the
    LMN's are (:mod:`online_lmn.observer`, from its own networks' error variances on the training rows,
    ``noise_var_`` and ``virtual_sensor_var_``), so that the two compare like for like."""

    _parameter_constraints = {"target": Options(("level", "delta")), "drive": Options(tuple(DRIVES)),
                              "hidden": Interval(1), "alpha": Interval(0.0), "observer": Options((True, False))}

    def __init__(self, regressors=DEFAULT_PRESET, *, drive: str = "fwd", hidden: int = 10, alpha: float = 1e-3,
                 max_iter: int = 1000, n_seeds: int = 3, random_state: int = 0, target: str = "delta",
                 observer: bool = True):
        self.regressors = regressors
        self.drive = drive
        self.hidden = hidden
        self.alpha = alpha
        self.max_iter = max_iter
        self.n_seeds = n_seeds
        self.random_state = random_state
        self.target = target
        self.observer = observer

    plausible_range = None
    range_margin = RANGE_MARGIN

    def describe(self) -> str:
        fixed = sorted(self.corrections_) if hasattr(self, "networks_") else []  # (none unfitted or observer=False)
        observer = f", the virtual sensors of {' and '.join(fixed)} corrected by the ay sensor" if fixed else ""
        return (f"MLP {self.hidden} tanh units, L-BFGS {self.max_iter} it., alpha {self.alpha:g}, standardised, "
                f"target {'y(k) - y(k-1)' if self.target == 'delta' else 'y(k)'}, best of {self.n_seeds} seeds "
                f"by training loss{observer}")

    def fit(self, df, progress=None):
        try:
            from sklearn.exceptions import ConvergenceWarning
            from sklearn.neural_network import MLPRegressor
        except ImportError as err:  # pragma: no cover - depends on the environment
            raise ImportError("the MLP baseline needs scikit-learn: pip install 'online-lmn[report]'") from err
        self._validate_params()
        specs = resolve_regressors(self.regressors, self.drive)
        lag = max_lag(specs)
        columns = ("t",) + signals_used(specs)
        df = validate_drive(df, min_rows=lag + 20, source="training data", columns=columns)
        signals = {c: df[c].to_numpy(dtype=float) for c in columns[1:]}
        self.specs_, self.max_lag_, self.networks_, self.fit_time_ = specs, lag, {}, {}
        self.noise_var_ = {}
        self.output_range_ = {o: (float(signals[o].min()), float(signals[o].max())) for o in specs}
        for name, spec in specs.items():
            t0 = time.perf_counter()
            u = narx_design(signals, spec, lag)
            y = signals[name][lag:]
            own = [j for j, t in enumerate(spec.terms) if t.signal == name and t.lag == 1]
            col = own[0] if self.target == "delta" and own else None
            target = y - u[:, col] if col is not None else y
            mx, sx = u.mean(axis=0), u.std(axis=0)
            sx = np.where(sx > 0, sx, 1.0)
            my, sy = float(target.mean()), float(target.std()) or 1.0
            zu, zy = (u - mx) / sx, (target - my) / sy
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
            self.networks_[name] = _StandardisedMLP(best[1], mx, sx, my, sy, col)
            self.noise_var_[name] = best[0] * sy * sy  # its training loss, in the output's units: y's residual
            self.fit_time_[name] = time.perf_counter() - t0
            if progress is not None:
                progress(name)
        self.virtual_sensor_var_ = self._virtual_sensor_var([signals], lag)  # the observer's priors
        self.n_train_ = len(df)
        return self

    def summary(self) -> dict:
        self._check_fitted()
        return {name: {"hidden": self.hidden, "regressors": self.specs_[name].names,
                       "fit_time_s": self.fit_time_.get(name), "description": self.describe()}
                for name in self.networks_}

    def to_dict(self):
        raise NotImplementedError("the MLP baseline is for comparison only and has no file format")

    def save(self, path):
        raise NotImplementedError("the MLP baseline is for comparison only and is not saved")
