"""Dynamic identification of vx, ay and yaw_rate: one local model network per output in NARX form (section 3).

``mode="one-step"``: every regressor uses measured past outputs (what the paper reports, the networks'
one-step-ahead prediction). ``mode="simulation"``: a free run; after the first ``max_lag`` rows (initial conditions,
measured) each network's past outputs are the networks' own estimates, so errors accumulate as they would in a
virtual sensor.
"""

from __future__ import annotations

import time

import numpy as np
import pandas as pd

from .exceptions import ConfigurationError, ModelFileError, NotFittedError
from .hbt import HBTHistory, fit_hbt
from .metrics import score_outputs
from .network import LocalModelNetwork
from .params import Hyperparameters
from .persistence import dump_json_atomic, load_json
from .regressors import RegressorSpec, max_lag, regressor_matrix, resolve_regressors
from .schema import INPUTS, OUTPUTS, validate_drive

__all__ = ["VehicleIdentifier", "MODES"]

FORMAT = "online_lmn.VehicleIdentifier"
VERSION = 1
MODES = ("one-step", "simulation")


def leaf_information(net: LocalModelNetwork, u: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, float]:
    """Each leaf's weighted information matrix ``R' D_i R`` (eqs. 5-6) over rows ``u`` in the network's scaled
    coordinates, shape (M, p + 1, p + 1), and the residual variance of the network on those rows.

    Kept with the model so the online learner can start each leaf as confident as its data allows.
    """
    z = net.transform(u)
    r = np.column_stack([np.ones(len(z)), z])
    phi = net.validity_scaled(z)
    info = np.stack([(r * phi[:, i, None]).T @ r for i in range(net.n_leaves)])  # one BLAS product per leaf
    resid = y - np.einsum("nm,nm->n", phi, r @ net.theta.T)
    return info, float(np.mean(resid ** 2))


class VehicleIdentifier(Hyperparameters):
    """Three local model networks, grown by HBT, that identify vx, ay and yaw_rate from slips and steering.

    Parameters
    ----------
    regressors : "paper" | "extended" | dict
        A preset of :mod:`online_lmn.regressors` or a mapping ``output -> terms``.
    max_leaves, smoothness, criterion, validation_fraction, patience, min_improvement
        HBT settings, see :func:`online_lmn.hbt.fit_hbt`.

    Examples
    --------
    >>> import online_lmn
    >>> df = online_lmn.load_default_dataset()
    >>> ident = online_lmn.VehicleIdentifier("paper").fit(df.iloc[:1750])
    >>> sorted(ident.score(df.iloc[1750:]))
    ['ay', 'vx', 'yaw_rate']
    """

    def __init__(self, regressors="paper", *, max_leaves: int = 15, smoothness: float = 0.25,
                 criterion: str = "validation", validation_fraction: float = 0.2, patience: int = 3,
                 min_improvement: float = 0.005):
        self.regressors = regressors
        self.max_leaves = max_leaves
        self.smoothness = smoothness
        self.criterion = criterion
        self.validation_fraction = validation_fraction
        self.patience = patience
        self.min_improvement = min_improvement

    # ------------------------------------------------------------------ fitting
    def fit(self, df: pd.DataFrame, progress=None) -> "VehicleIdentifier":
        """Fit the three networks on a drive (the whole table is training data)."""
        specs = resolve_regressors(self.regressors)
        lag = max_lag(specs)
        df = validate_drive(df, min_rows=lag + 20, source="training data")
        signals = {c: df[c].to_numpy(dtype=float) for c in INPUTS + OUTPUTS}
        self.specs_ = specs
        self.max_lag_ = lag
        self.networks_: dict[str, LocalModelNetwork] = {}
        self.history_ = {}
        self.fit_time_ = {}
        self.leaf_information_: dict[str, np.ndarray] = {}
        self.noise_var_: dict[str, float] = {}
        for name, spec in specs.items():
            t0 = time.perf_counter()
            u = regressor_matrix(signals, spec, lag)
            y = signals[name][lag:]
            net, hist = fit_hbt(u, y, max_leaves=self.max_leaves, smoothness=self.smoothness,
                                criterion=self.criterion, validation_fraction=self.validation_fraction,
                                patience=self.patience, min_improvement=self.min_improvement,
                                split_features=spec.split_terms, feature_names=spec.names)
            self.networks_[name] = net
            self.history_[name] = hist
            self.leaf_information_[name], self.noise_var_[name] = leaf_information(net, u, y)
            self.fit_time_[name] = time.perf_counter() - t0
            if progress is not None:
                progress(name)
        self.n_train_ = len(df)
        return self

    def _check_fitted(self) -> None:
        if not hasattr(self, "networks_"):
            raise NotFittedError("this VehicleIdentifier is not fitted yet: call fit(df) or load(path) first")

    @property
    def outputs(self) -> list[str]:
        self._check_fitted()
        return list(self.networks_)

    # ------------------------------------------------------------------ prediction
    def predict(self, df: pd.DataFrame, mode: str = "one-step") -> pd.DataFrame:
        """Estimates for every row of ``df``: columns ``t`` and one per output, NaN where none exists (the first
        ``max_lag_`` rows, whose regressors reach before the table)."""
        self._check_fitted()
        if mode not in MODES:
            raise ConfigurationError(f"mode must be one of {MODES}, got {mode!r}")
        df = validate_drive(df, min_rows=self.max_lag_ + 1, source="data")
        signals = {c: df[c].to_numpy(dtype=float) for c in INPUTS + OUTPUTS}
        n, lag = len(df), self.max_lag_
        est = {name: np.full(n, np.nan) for name in self.networks_}
        if mode == "one-step":
            for name, net in self.networks_.items():
                est[name][lag:] = net.predict(regressor_matrix(signals, self.specs_[name], lag))
        else:
            est = self._simulate(signals, n)
        out = pd.DataFrame({"t": df["t"].to_numpy()})
        for name in self.networks_:
            out[name] = est[name]
        return out

    def _simulate(self, signals: dict, n: int) -> dict:
        lag = self.max_lag_
        sim = {c: signals[c].copy() for c in INPUTS + OUTPUTS}  # outputs overwritten from row `lag` on
        est = {name: np.full(n, np.nan) for name in self.networks_}
        plan = {name: [(sim[t.signal], t.lag) for t in self.specs_[name].terms] for name in self.networks_}
        for k in range(lag, n):
            vals = {}
            for name, net in self.networks_.items():
                x = np.array([arr[k - lg] for arr, lg in plan[name]])
                vals[name] = net.predict_one(x)
            for name, v in vals.items():
                est[name][k] = v
                sim[name][k] = v  # the model's own output stands in for the measurement from now on
        return est

    def score(self, df: pd.DataFrame, mode: str = "one-step") -> dict:
        """RMSE and NMSE (eqs. 15-17) per output, over the rows that have an estimate."""
        pred = self.predict(df, mode)
        return score_outputs({c: df[c].to_numpy(dtype=float) for c in self.networks_},
                             {c: pred[c].to_numpy() for c in self.networks_})

    # ------------------------------------------------------------------ introspection
    def summary(self) -> dict:
        self._check_fitted()
        return {name: {"leaves": net.n_leaves, "regressors": self.specs_[name].names,
                       "splits": net.describe_splits(), "fit_time_s": self.fit_time_.get(name)}
                for name, net in self.networks_.items()}

    # ------------------------------------------------------------------ persistence
    def to_dict(self) -> dict:
        self._check_fitted()
        params = self.get_params()
        if not isinstance(params["regressors"], str):
            params["regressors"] = {k: s.to_dict() for k, s in self.specs_.items()}
        return {"format": FORMAT, "version": VERSION, "params": params, "max_lag": self.max_lag_,
                "n_train": self.n_train_,
                "outputs": {name: {"regressors": self.specs_[name].to_dict(), "network": net.to_dict(),
                                   "history": self.history_[name].as_dict() if name in self.history_ else None,
                                   "noise_var": self.noise_var_.get(name),
                                   "leaf_information": self.leaf_information_[name].tolist()
                                   if name in self.leaf_information_ else None}
                            for name, net in self.networks_.items()}}

    @classmethod
    def from_dict(cls, d: dict, source: str = "<dict>") -> "VehicleIdentifier":
        try:
            params = dict(d["params"])
            if isinstance(params["regressors"], dict):
                params["regressors"] = {k: RegressorSpec.from_dict(v) for k, v in params["regressors"].items()}
            obj = cls(**params)
            obj.specs_ = {name: RegressorSpec.from_dict(o["regressors"]) for name, o in d["outputs"].items()}
            obj.networks_ = {name: LocalModelNetwork.from_dict(o["network"], source=f"{source} [{name}]")
                             for name, o in d["outputs"].items()}
            obj.max_lag_ = int(d["max_lag"])
            obj.noise_var_ = {name: float(o["noise_var"]) for name, o in d["outputs"].items()
                              if o.get("noise_var") is not None}
            obj.leaf_information_ = {}
            for name, o in d["outputs"].items():
                if o.get("leaf_information") is not None:
                    net = obj.networks_[name]
                    q = net.n_features + 1
                    obj.leaf_information_[name] = np.asarray(o["leaf_information"], dtype=float).reshape(
                        net.n_leaves, q, q)
            obj.n_train_ = int(d.get("n_train", 0))
        except ModelFileError:
            raise
        except (KeyError, TypeError, ValueError) as err:
            raise ModelFileError(f"{source}: corrupt identifier: {type(err).__name__}: {err}") from err
        for name, net in obj.networks_.items():
            if net.n_features != len(obj.specs_[name].terms):
                raise ModelFileError(f"{source}: network {name!r} has {net.n_features} inputs but "
                                     f"{len(obj.specs_[name].terms)} regressors")
        obj.history_ = {name: HBTHistory.from_dict(o["history"]) for name, o in d["outputs"].items()
                        if o.get("history")}
        obj.fit_time_ = {}
        return obj

    def save(self, path) -> None:
        """Write the identifier as versioned JSON, atomically."""
        dump_json_atomic(self.to_dict(), path)

    @classmethod
    def load(cls, path) -> "VehicleIdentifier":
        """Read a file written by :meth:`save`; errors name the file and the problem."""
        return cls.from_dict(load_json(path, FORMAT, (VERSION,)), source=str(path))
