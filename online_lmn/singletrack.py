"""The linear single-track (bicycle) model: the physical baseline a vehicle-dynamics engineer would pick.

States lateral velocity vy and yaw rate r (ISO 8855, body axes); inputs the road-wheel steering angle delta and
the measured longitudinal velocity vx (a scheduling input, not a state); linear tyres with cornering stiffnesses::

    alpha_f = g delta - (vy + a r) / vx,        alpha_r = -(vy - b r) / vx       (slip angles)
    dvy/dt  = cf alpha_f + cr alpha_r - vx r                                        (lateral, per unit mass)
    dr/dt   = kappa (a cf alpha_f - b cr alpha_r)                                   (yaw)
    ay      = dvy/dt + vx r = cf alpha_f + cr alpha_r                               (what an accelerometer reads)

Six parameters, all positive: ``cf = C_f / m``, ``cr = C_r / m`` (cornering stiffness per unit mass, 1/s^2),
``a``, ``b`` (CG to front and rear axle, m), ``kappa = m / J_z`` (1/m^2) and the steering gain ``g`` (a steering
ratio or angle-sensor scale error). They are fitted by output error: the model runs free (vy(0) = 0, r(0) measured)
over the training drive and ``scipy.optimize.least_squares`` minimises the ay and yaw-rate errors, each divided by
its signal's standard deviation, over log-parameters (positivity without bounds).

Discretisation: between samples vx and delta are held (zero-order hold) and the 2-state system is integrated
exactly: ``exp(M(vx_k) Ts)`` of the input-augmented 3x3 matrix ``M = [[A, b], [0, 0]]``, in closed form for all
samples at once (:func:`zoh_exponential`: Cayley-Hamilton on the 2x2 ``A``). Where ``A``'s determinant nearly
vanishes (an oversteering car near its critical speed), the closed form's input column loses digits and those
samples take scaling and squaring of a degree-10 Taylor series instead (:func:`expm_batch`). Both agree with
``scipy.linalg.expm`` to ~1e-12 (tested). vx is floored at 1 m/s, where the model's 1/vx terms are meaningless.

The model uses no measured ay or yaw rate after the first row: its estimates of both are virtual sensors by
construction, which is how it is scored against the LMN's virtual sensors.
"""

from __future__ import annotations

import math

import numpy as np
import pandas as pd

from .exceptions import ConfigurationError, ModelFileError, NotFittedError
from .metrics import MIN_SCORED_ROWS, score_outputs
from .params import Hyperparameters
from .persistence import JSONFile
from .schema import SAMPLE_PERIOD, validate_drive

__all__ = ["SingleTrack", "PARAMETERS", "expm_batch", "zoh_exponential", "continuous_matrices",
           "lateral_acceleration"]

FORMAT = "online_lmn.SingleTrack"
VERSION = 1
PARAMETERS = ("cf", "cr", "a", "b", "kappa", "g")
OUTPUTS = ("ay", "yaw_rate")
COLUMNS = ("t", "steer", "vx", "ay", "yaw_rate")
# a compact car: 1500 kg, C_f = C_r = 90 kN/rad, a = 1.2 m, b = 1.5 m, J_z = 2500 kg m^2
INITIAL = {"cf": 60.0, "cr": 60.0, "a": 1.2, "b": 1.5, "kappa": 0.6, "g": 1.0}
V_MIN = 1.0
_DET_MIN = 1e-2  # |det(A Ts)| below which zoh_exponential's closed form hands a sample to expm_batch


def expm_batch(m: np.ndarray) -> np.ndarray:
    """Matrix exponentials of a batch (n, d, d): scaling and squaring with a degree-10 Taylor series."""
    norm = float(np.abs(m).sum(axis=-1).max()) if m.size else 0.0
    s = max(0, int(math.ceil(math.log2(norm / 0.5)))) if norm > 0.5 else 0
    x = m / 2.0 ** s
    eye = np.broadcast_to(np.eye(m.shape[-1]), m.shape)
    term, out = eye.copy(), eye.copy()
    for j in range(1, 11):
        term = term @ x / j
        out = out + term
    for _ in range(s):
        out = out @ out
    return out


def zoh_exponential(m: np.ndarray) -> np.ndarray:
    """``exp(m)`` of a batch (n, 3, 3) of input-augmented matrices ``[[A, b], [0, 0]]`` (``A`` 2x2), in closed form.

    With ``mu = tr(A) / 2`` and ``N = A - mu I``, ``N^2 = z I`` (``z = mu^2 - det A``), so (Cayley-Hamilton)
    ``exp(A) = e^mu (C I + S N)`` with ``C = cosh(sqrt z)``, ``S = sinh(sqrt z) / sqrt z`` (``cos``, ``sin`` for
    ``z < 0``), and the input column ``int_0^1 exp(A s) ds b = (g1 I + g2 N) b``, where integrating ``e^(mu s) C(s)``
    and ``e^(mu s) S(s)`` by parts gives ``g2 = (1 + e^mu (mu S - C)) / det A`` and ``g1 = e^mu S - mu g2``. The
    division by ``det A`` costs digits where it is small: those samples (``|det A| <= 1e-2``) and any that are not
    finite are computed by :func:`expm_batch`."""
    a11, a12, a21, a22 = m[:, 0, 0], m[:, 0, 1], m[:, 1, 0], m[:, 1, 1]
    b1, b2 = m[:, 0, 2], m[:, 1, 2]
    mu = 0.5 * (a11 + a22)
    n11 = a11 - mu  # N = [[n11, a12], [a21, -n11]]
    z = n11 * n11 + a12 * a21
    det = mu * mu - z
    r = np.sqrt(np.abs(z))
    small = r < 1e-4  # sinh(r) / r = 1 + z / 6 + O(z^2): exact to rounding there
    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
        c = np.where(z >= 0, np.cosh(r), np.cos(r))
        s = np.where(small, 1.0 + z / 6.0, np.where(z >= 0, np.sinh(r), np.sin(r)) / np.where(small, 1.0, r))
        em = np.exp(mu)
        g2 = (1.0 + em * (mu * s - c)) / det
        g1 = em * s - mu * g2
        out = np.zeros(m.shape)
        out[:, 0, 0] = em * (c + s * n11)
        out[:, 0, 1] = em * s * a12
        out[:, 1, 0] = em * s * a21
        out[:, 1, 1] = em * (c - s * n11)
        out[:, 0, 2] = g1 * b1 + g2 * (n11 * b1 + a12 * b2)
        out[:, 1, 2] = g1 * b2 + g2 * (a21 * b1 - n11 * b2)
    out[:, 2, 2] = 1.0
    hard = ~(np.abs(det) > _DET_MIN) | ~np.isfinite(out).all(axis=(1, 2))
    if hard.any():
        out[hard] = expm_batch(m[hard])
    return out


def continuous_matrices(p, vx: np.ndarray) -> np.ndarray:
    """``d[vy, r, delta]/dt`` with delta held, one (3, 3) matrix per speed in ``vx`` (floored at :data:`V_MIN`);
    ``p`` = (cf, cr, a, b, kappa, g)."""
    cf, cr, a, b, kappa, g = (float(v) for v in p)
    v = np.maximum(np.asarray(vx, float), V_MIN)
    big = np.zeros((len(v), 3, 3))
    big[:, 0, 0] = -(cf + cr) / v
    big[:, 0, 1] = -(a * cf - b * cr) / v - v
    big[:, 0, 2] = cf * g
    big[:, 1, 0] = -kappa * (a * cf - b * cr) / v
    big[:, 1, 1] = -kappa * (a * a * cf + b * b * cr) / v
    big[:, 1, 2] = kappa * a * cf * g
    return big


def lateral_acceleration(p, vy, r, vx, steer):
    """``ay = cf alpha_f + cr alpha_r`` (what an accelerometer reads) of states ``vy, r`` at inputs ``vx, steer``."""
    cf, cr, a, b, _, g = (float(v) for v in p)
    v = np.maximum(vx, V_MIN)
    return cf * (g * steer - (vy + a * r) / v) - cr * (vy - b * r) / v


def _simulate(p: np.ndarray, vx: np.ndarray, steer: np.ndarray, r0: float, ts: float):
    """ay and r of a free run; ``p`` = (cf, cr, a, b, kappa, g)."""
    n = len(vx)
    e = zoh_exponential(continuous_matrices(p, vx) * ts)
    a11, a12, a21, a22 = (e[:, i, j].tolist() for i, j in ((0, 0), (0, 1), (1, 0), (1, 1)))
    b1, b2 = e[:, 0, 2].tolist(), e[:, 1, 2].tolist()
    d = steer.tolist()
    vy_k, r_k = 0.0, float(r0)
    vy, r = np.empty(n), np.empty(n)
    for k in range(n):
        vy[k], r[k] = vy_k, r_k
        vy_k, r_k = (a11[k] * vy_k + a12[k] * r_k + b1[k] * d[k], a21[k] * vy_k + a22[k] * r_k + b2[k] * d[k])
    return lateral_acceleration(p, vy, r, vx, steer), r


class FreeRunScores:
    """``score`` of a single-track model (offline or its filter): ay and yaw_rate of ``predict(df, mode)`` against
    the measurements, from row ``warmup`` on."""

    warmup: int

    def score(self, df: pd.DataFrame, mode: str = "virtual-sensor", *, return_predictions: bool = False):
        """RMSE, NMSE, n and max |estimate| of ay and yaw_rate, rows ``warmup`` and later; with
        ``return_predictions`` also the run that was scored: ``(scores, predictions)``."""
        df = validate_drive(df, min_rows=self.warmup + MIN_SCORED_ROWS, source="data", columns=COLUMNS,
                            needed_for=f"{self.warmup} of warm-up and {MIN_SCORED_ROWS} to score")
        pred = self.predict(df, mode)
        rows = slice(self.warmup, None)
        scores = score_outputs({o: df[o].to_numpy(float)[rows] for o in OUTPUTS},
                               {o: pred[o].to_numpy()[rows] for o in OUTPUTS})
        return (scores, pred) if return_predictions else scores


_RES_MAX = 1e6  # largest normalised residual of a trial step (a sane fit's are of order 1)


class SingleTrack(FreeRunScores, Hyperparameters, JSONFile):
    """Linear single-track model fitted by output error (see the module docstring).

    Parameters
    ----------
    initial : dict, optional
        Starting values of the parameters (default: a compact car).
    warmup : int
        Rows at the start of a drive left out of scores (2: the same rows the NARX presets cannot estimate).
    max_nfev : int
        Budget of ``least_squares``.

    Examples
    --------
    >>> import online_lmn
    >>> from online_lmn.baselines import SingleTrack
    >>> df = online_lmn.load_default_dataset()
    >>> st = SingleTrack().fit(df.iloc[:1750])
    >>> sorted(st.score(df.iloc[1750:]))
    ['ay', 'yaw_rate']
    """

    outputs = list(OUTPUTS)

    FILE_FORMAT, FILE_READS = FORMAT, (VERSION,)

    def __init__(self, *, initial: dict | None = None, warmup: int = 2, max_nfev: int = 200):
        self.initial = initial
        self.warmup = warmup
        self.max_nfev = max_nfev

    def _drive(self, df, source):
        df = validate_drive(df, min_rows=self.warmup + 2, source=source, columns=COLUMNS)
        return (df, df["vx"].to_numpy(float), df["steer"].to_numpy(float), df["ay"].to_numpy(float),
                df["yaw_rate"].to_numpy(float))

    def fit(self, df: pd.DataFrame) -> "SingleTrack":
        """Fit the six parameters on a drive (columns ``t, steer, vx, ay, yaw_rate``)."""
        from scipy.optimize import least_squares

        start = dict(INITIAL, **(self.initial or {}))
        if set(start) != set(PARAMETERS) or not all(float(v) > 0 for v in start.values()):
            raise ConfigurationError(f"initial must give positive values of {list(PARAMETERS)}, got {start}")
        df, vx, steer, ay, r = self._drive(df, "training data")
        sa, sr = float(np.std(ay)) or 1.0, float(np.std(r)) or 1.0

        def residuals(eta):
            with np.errstate(over="ignore", invalid="ignore"):  # a trial step whose model diverges
                ay_hat, r_hat = _simulate(np.exp(eta), vx, steer, r[0], SAMPLE_PERIOD)
                res = np.concatenate(((ay_hat - ay) / sa, (r_hat - r) / sr))
            # ... gets a huge but finite cost (not a NaN, nor an overflow inside the solver) and is rejected
            return np.where(np.isfinite(res), np.clip(res, -_RES_MAX, _RES_MAX), _RES_MAX)

        sol = least_squares(residuals, np.log([float(start[k]) for k in PARAMETERS]), method="trf",
                            max_nfev=self.max_nfev)
        self.params_ = {k: float(v) for k, v in zip(PARAMETERS, np.exp(sol.x))}
        self.fit_report_ = {"nfev": int(sol.nfev), "cost": float(sol.cost), "status": str(sol.message)}
        return self

    def _check_fitted(self):
        if not hasattr(self, "params_"):
            raise NotFittedError("this SingleTrack is not fitted yet: call fit(df) or load(path) first")

    def predict(self, df: pd.DataFrame, mode: str = "virtual-sensor") -> pd.DataFrame:
        """``t, ay, yaw_rate`` of the model's free run over ``df`` (which needs ``steer`` and ``vx``; ``yaw_rate``
        only for the initial condition, taken as 0 when absent). ``virtual-sensor`` and ``simulation`` are the same
        run: the model never reads a measured ay or yaw rate. It has no one-step mode."""
        self._check_fitted()
        if mode not in ("virtual-sensor", "simulation"):
            raise ConfigurationError(f"SingleTrack runs free only: mode must be 'virtual-sensor' or 'simulation', "
                                     f"got {mode!r}")
        cols = ("t", "steer", "vx") + (("yaw_rate",) if "yaw_rate" in df.columns else ())
        df = validate_drive(df, min_rows=1, source="data", columns=cols)
        r0 = float(df["yaw_rate"].iloc[0]) if "yaw_rate" in df.columns else 0.0
        ay, r = _simulate(np.array([self.params_[k] for k in PARAMETERS]), df["vx"].to_numpy(float),
                          df["steer"].to_numpy(float), r0, SAMPLE_PERIOD)
        return pd.DataFrame({"t": df["t"].to_numpy(), "ay": ay, "yaw_rate": r})

    # ------------------------------------------------------------------ persistence
    def to_dict(self) -> dict:
        self._check_fitted()
        return {"format": FORMAT, "version": VERSION, "params": self.get_params(), "parameters": self.params_,
                "fit": getattr(self, "fit_report_", None)}

    @classmethod
    def from_dict(cls, d: dict, source: str = "<dict>") -> "SingleTrack":
        try:
            obj = cls(**d["params"])
            obj.params_ = {k: float(d["parameters"][k]) for k in PARAMETERS}
        except (KeyError, TypeError, ValueError) as err:
            raise ModelFileError(f"{source}: corrupt single-track model: {type(err).__name__}: {err}") from err
        if not all(math.isfinite(v) and v > 0 for v in obj.params_.values()):
            raise ModelFileError(f"{source}: corrupt single-track model: parameters must be positive and finite")
        if d.get("fit"):
            obj.fit_report_ = d["fit"]
        return obj
