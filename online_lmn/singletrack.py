"""The linear single-track (bicycle) model: the physical baseline a vehicle-dynamics engineer would pick.

States lateral velocity vy and yaw rate r (ISO 8855, body axes); inputs the road-wheel steering angle delta and
the measured longitudinal velocity vx (a scheduling input, not a state); linear tyres with cornering stiffnesses::

    alpha_f = g delta - (vy + a r) / vx,        alpha_r = -(vy - b r) / vx       (slip angles)
    dvy/dt  = cf alpha_f + cr alpha_r - vx r                                        (lateral, per unit mass)
    dr/dt   = kappa (a cf alpha_f - b cr alpha_r)                                   (yaw)
    ay      = dvy/dt + vx r = cf alpha_f + cr alpha_r                               (what an accelerometer reads)

Six parameters, all positive: ``cf = C_f / m``, ``cr = C_r / m`` (cornering stiffness per unit mass, 1/s^2),
``a``, ``b`` (CG to front and rear axle, m), ``kappa = m / J_z`` (1/m^2) and the steering gain ``g`` (a steering
ratio or angle-sensor scale error). They are fitted by output error: the model runs free (vy(0) = 0, r(0)
measured) over the training drive and ``scipy.optimize.least_squares`` minimises the ay and yaw-rate errors, each
divided by its signal's standard deviation, over log-parameters (positivity without bounds).

Zero errors (``offsets=True``, the default), as a vehicle engineer allows for them on a real car: the sensors read
``ay + ay0`` and ``r + r0``, and the tyres see ``delta - d0``. The steering's ``d0`` (an angle sensor's zero, a
pulling car, a road's camber) is always fitted with the six parameters. The sensors' ``ay0`` and ``r0`` are fitted
too where the drive shows that its ay and yaw rate disagree, by the test of :func:`online_lmn.mirror.sensor_zero`
(the one the LMN's mirror image uses: ``ay - vx * yaw_rate`` averages 4 standard errors away from zero), starting
from that function's estimate; elsewhere they are 0. Each offset is solved in units of its signal's standard
deviation. Fitted everywhere, the sensors' zeros took up the linear tyres' mean misfit on drives whose sensors
have none (over the 100 development drives of seeds 1000-1009, both simulated cars, every scenario: the virtual
sensors' RMSE 1.012 of the fit without zero errors in the geometric mean, up to 1.09x; on the check drives 1.016,
up to 1.34x); behind the test no simulated drive fits them, and the steering offset alone costs 1.004 (up to 1.08x).
Taken from ``sensor_zero`` instead of fitted, they would be wrong where the steering has an offset: that function
reads it as the yaw-rate sensor's (a test drive's 0.004 rad came out as -0.024 rad/s). Measured on the real logs
(``bench/virtual_sensor.py``, 2026-12-23), RMSE of ay and the yaw rate without and with zero errors: the RAV4's
0.110 -> 0.081 m/s^2 and 0.0062 -> 0.0022 rad/s (its yaw-rate sensor reads -0.006 rad/s on a straight road, as large
as the six-parameter fit's whole error there); the race car's oval 0.398 -> 0.172 and 0.021 -> 0.0086 (there
``sensor_zero`` finds none and the gain is the steering offset's, -0.005 rad).

A drive seldom tells all six parameters apart: a highway drive's small steering shows the steady-state gains and
little of the dynamics, and a pure output-error fit wanders along the flat valley to wherever its budget ends, with
the same estimates of ay and the yaw rate as anywhere else along it (on the RAV4 log ``a = 0.02 m``, ``b = 0.33 m``;
on the race car's oval ``b = 0.0001 m``; over the 100 development drives ``a`` from 1e-6 to 8.5e6 m). A weak prior
pins those directions (a maximum a posteriori fit): each log-parameter's distance from its starting value
(``initial``, a compact car unless given; give the car's own where known), divided by ``prior_std``, is one more
residual. At the default 3, a factor of 20 at one standard deviation, measured on 2026-12-23:

- over the 100 development drives (seeds 1000-1009, both simulated cars, every scenario) ``a`` came out 0.76-3.5 m
  and ``b`` 0.31-6.6 m, the virtual sensors' RMSE 0.998 of the pure fit's in the geometric mean (0.92-1.07 per
  drive-output), in an eighth of the solver's evaluations (11 against 89 in the mean);
- the filter seeded from it (:class:`~online_lmn.singletrack_ekf.SingleTrackEKF`) is steadier: on the same drives
  its virtual sensors 0.982 of those seeded from the pure fit (0.66-1.14; 12 better by more than 10 %, 4 worse). A
  seed far along the valley (``cr`` in the thousands, as the pure fit found on the check drive ``rwd/city/7``) makes
  the filter's ay hang on a tiny lateral velocity's error: its ay virtual sensor there read up to 10.8 m/s^2;
- on the RAV4 ``a = 1.8 m``, ``b = 0.51 m``, on the oval ``b = 0.04 m`` still, the RMSE within 0.5 % of the pure
  fit's.

What it costs: it biases what a drive does tell apart. On a noise-free drive of a known linear model (``limit``)
four of the six parameters come out 2-7 % off, where the pure fit is exact, and about as far as the default data's
sensor noise moves the pure fit's (2-4.5 %). ``prior_std=None`` is the pure output-error fit.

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
from .mirror import SENSOR_ZERO_SIGNALS, sensor_zero
from .outage import outage_rows, outage_windows
from .params import Hyperparameters, Interval, Options
from .persistence import JSONFile
from .schema import SAMPLE_PERIOD, validate_drive, warn_if_constant

__all__ = ["SingleTrack", "PARAMETERS", "OFFSETS", "expm_batch", "zoh_exponential", "continuous_matrices",
           "lateral_acceleration"]

FORMAT = "online_lmn.SingleTrack"
VERSION = 2  # 2: the sensors' zero errors (offsets); a version-1 file reads as none
PARAMETERS = ("cf", "cr", "a", "b", "kappa", "g")
OFFSETS = ("ay", "yaw_rate", "steer")
"""The zero errors ``offsets_`` holds: what the ay and yaw-rate sensors read at zero, and the steering angle at
which the car runs straight."""
NO_OFFSETS = dict.fromkeys(OFFSETS, 0.0)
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


def _measured_run(p: np.ndarray, offsets: dict, vx: np.ndarray, steer: np.ndarray, r_first: float, ts: float):
    """What the sensors read on a free run: :func:`_simulate` of the tyres' steering ``steer - d0`` from the first
    measured yaw rate less its zero error, plus each sensor's zero error."""
    ay, r = _simulate(p, vx, steer - offsets["steer"], r_first - offsets["yaw_rate"], ts)
    return ay + offsets["ay"], r + offsets["yaw_rate"]


class FreeRunScores:
    """``score`` of a single-track model (offline or its filter): ay and yaw_rate of ``predict(df, mode)`` against
    the measurements, from row ``warmup`` on."""

    warmup: int

    def score(self, df: pd.DataFrame, mode: str = "virtual-sensor", *, outage=None,
              return_predictions: bool = False):
        """RMSE, NMSE, n and max |estimate| of ay and yaw_rate, rows ``warmup`` and later (``outage``: over outages of
        that many seconds, as in ``predict``); with ``return_predictions`` also the run that was scored:
        ``(scores, predictions)``."""
        df = validate_drive(df, min_rows=self.warmup + MIN_SCORED_ROWS, source="data", columns=COLUMNS,
                            needed_for=f"{self.warmup} of warm-up and {MIN_SCORED_ROWS} to score")
        pred = self.predict(df, mode, outage=outage)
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
    offsets : bool
        Allow for zero errors (``offsets_``: ay, yaw rate, steering; see the module docstring). False: the six
        parameters alone, zero errors taken as none.
    prior_std : float or None
        Standard deviation of the weak prior on each log-parameter about ``initial`` (see the module docstring);
        None: no prior, a pure output-error fit.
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

    FILE_FORMAT, FILE_READS = FORMAT, (1, VERSION)

    _parameter_constraints = {"offsets": Options((True, False))}

    def __init__(self, *, initial: dict | None = None, offsets: bool = True, prior_std: float | None = 3.0,
                 warmup: int = 2, max_nfev: int = 200):
        self.initial = initial
        self.offsets = offsets
        self.prior_std = prior_std
        self.warmup = warmup
        self.max_nfev = max_nfev

    def _validate_params(self) -> None:
        super()._validate_params()
        if self.prior_std is not None and self.prior_std not in Interval(0, None, closed="neither"):
            raise ConfigurationError(f"prior_std must be None or in (0, inf), got {self.prior_std!r}")

    def _drive(self, df, source):
        df = validate_drive(df, min_rows=self.warmup + 2, source=source, columns=COLUMNS)
        return (df, df["vx"].to_numpy(float), df["steer"].to_numpy(float), df["ay"].to_numpy(float),
                df["yaw_rate"].to_numpy(float))

    def fit(self, df: pd.DataFrame) -> "SingleTrack":
        """Fit the six parameters and the zero errors on a drive (columns ``t, steer, vx, ay, yaw_rate``; the
        slips, where present, help ``sensor_zero`` find the sensors' zeros)."""
        from scipy.optimize import least_squares

        self._validate_params()
        start = dict(INITIAL, **(self.initial or {}))
        if set(start) != set(PARAMETERS) or not all(float(v) > 0 for v in start.values()):
            raise ConfigurationError(f"initial must give positive values of {list(PARAMETERS)}, got {start}")
        df, vx, steer, ay, r = self._drive(df, "training data")
        warn_if_constant([{"steer": steer, "vx": vx, "ay": ay, "yaw_rate": r}], ("steer", "vx", "ay", "yaw_rate"),
                         source=df.attrs.get("source") or "training data", model="single-track model")
        sa, sr = float(np.std(ay)) or 1.0, float(np.std(r)) or 1.0
        n = len(PARAMETERS)
        zero = (sensor_zero({c: df[c].to_numpy(float) for c in SENSOR_ZERO_SIGNALS if c in df.columns})
                if self.offsets else NO_OFFSETS)
        disagree = any(v != 0.0 for v in zero.values())  # the sensors' zeros are fitted only then
        free = (("steer",) + (("ay", "yaw_rate") if disagree else ())) if self.offsets else ()
        unit = {"steer": float(np.std(steer)) or 1.0, "ay": sa, "yaw_rate": sr}  # each offset's in the solver

        def unpack(x):
            return np.exp(x[:n]), dict(NO_OFFSETS, **{k: float(v) * unit[k] for k, v in zip(free, x[n:])})

        eta0 = np.log([float(start[k]) for k in PARAMETERS])  # the start's log-parameters, the prior's centre
        prior = () if self.prior_std is None else (eta0, float(self.prior_std))

        def residuals(x):
            with np.errstate(over="ignore", invalid="ignore"):  # a trial step whose model diverges
                ay_hat, r_hat = _measured_run(*unpack(x), vx, steer, r[0], SAMPLE_PERIOD)
                res = np.concatenate(((ay_hat - ay) / sa, (r_hat - r) / sr))
            # ... gets a huge but finite cost (not a NaN, nor an overflow inside the solver) and is rejected
            res = np.where(np.isfinite(res), np.clip(res, -_RES_MAX, _RES_MAX), _RES_MAX)
            return np.concatenate((res, (x[:n] - prior[0]) / prior[1])) if prior else res

        x0 = np.concatenate((eta0, [zero.get(k, 0.0) / unit[k] for k in free]))  # from sensor_zero's estimate
        sol = least_squares(residuals, x0, method="trf", max_nfev=self.max_nfev)
        p, self.offsets_ = unpack(sol.x)
        self.params_ = {k: float(v) for k, v in zip(PARAMETERS, p)}
        self.fit_report_ = {"nfev": int(sol.nfev), "cost": float(sol.cost), "status": str(sol.message),
                            "sensor_zeros_fitted": disagree}
        return self

    def _check_fitted(self):
        if not hasattr(self, "params_"):
            raise NotFittedError("this SingleTrack is not fitted yet: call fit(df) or load(path) first")

    def predict(self, df: pd.DataFrame, mode: str = "virtual-sensor", *, outage=None) -> pd.DataFrame:
        """``t, ay, yaw_rate`` of the model's free run over ``df`` (which needs ``steer`` and ``vx``; ``yaw_rate``
        only for the initial condition, taken as straight ahead when absent). ``virtual-sensor`` and ``simulation``
        are the same run: the model never reads a measured ay or yaw rate. It has no one-step mode. ``outage``
        (seconds, ``virtual-sensor``): a run per outage of that length, each from the ``warmup`` rows before it
        (:mod:`online_lmn.outage`), NaN before the first."""
        self._check_fitted()
        if mode not in ("virtual-sensor", "simulation"):
            raise ConfigurationError(f"SingleTrack runs free only: mode must be 'virtual-sensor' or 'simulation', "
                                     f"got {mode!r}")
        if outage is not None:
            return self._over_outages(df, mode, outage)
        cols = ("t", "steer", "vx") + (("yaw_rate",) if "yaw_rate" in df.columns else ())
        df = validate_drive(df, min_rows=1, source="data", columns=cols)
        offsets = getattr(self, "offsets_", NO_OFFSETS)
        r_first = float(df["yaw_rate"].iloc[0]) if "yaw_rate" in df.columns else offsets["yaw_rate"]
        ay, r = self._run(df["vx"].to_numpy(float), df["steer"].to_numpy(float), r_first)
        return pd.DataFrame({"t": df["t"].to_numpy(), "ay": ay, "yaw_rate": r})

    def _run(self, vx: np.ndarray, steer: np.ndarray, r_first: float) -> tuple[np.ndarray, np.ndarray]:
        """The measured-signal run of the fitted model (ay, yaw rate) from the yaw rate ``r_first``."""
        return _measured_run(np.array([self.params_[k] for k in PARAMETERS]), getattr(self, "offsets_", NO_OFFSETS),
                             vx, steer, r_first, SAMPLE_PERIOD)

    def _over_outages(self, df: pd.DataFrame, mode: str, outage) -> pd.DataFrame:
        """:meth:`predict` over consecutive outages of ``outage`` seconds (:mod:`online_lmn.outage`): each its own
        run, from the measured yaw rate ``warmup`` rows before it; NaN before the first."""
        width = outage_rows(outage, mode)
        df = validate_drive(df, min_rows=self.warmup + 1, source="data", columns=COLUMNS,
                            needed_for=f"{self.warmup} of warm-up and an outage")
        n, w = len(df), self.warmup
        vx, steer, yaw = (df[c].to_numpy(float) for c in ("vx", "steer", "yaw_rate"))
        out = {o: np.full(n, np.nan) for o in OUTPUTS}
        for start, stop in outage_windows(n, w, width):
            ay, r = self._run(vx[start - w:stop], steer[start - w:stop], float(yaw[start - w]))
            out["ay"][start:stop], out["yaw_rate"][start:stop] = ay[w:], r[w:]
        return pd.DataFrame({"t": df["t"].to_numpy(), **out})

    # ------------------------------------------------------------------ persistence
    def to_dict(self) -> dict:
        self._check_fitted()
        return {"format": FORMAT, "version": VERSION, "params": self.get_params(), "parameters": dict(self.params_),
                "offsets": dict(getattr(self, "offsets_", NO_OFFSETS)), "fit": getattr(self, "fit_report_", None)}

    @classmethod
    def from_dict(cls, d: dict, source: str = "<dict>") -> "SingleTrack":
        try:
            params = dict(d["params"])
            if d.get("version") == 1:  # fitted without zero errors or prior
                params.update(offsets=False, prior_std=None)
            obj = cls(**params)
            obj.params_ = {k: float(d["parameters"][k]) for k in PARAMETERS}
            obj.offsets_ = {k: float(d.get("offsets", NO_OFFSETS)[k]) for k in OFFSETS}
        except (KeyError, TypeError, ValueError) as err:
            raise ModelFileError(f"{source}: corrupt single-track model: {type(err).__name__}: {err}") from err
        if not all(math.isfinite(v) and v > 0 for v in obj.params_.values()):
            raise ModelFileError(f"{source}: corrupt single-track model: parameters must be positive and finite")
        if not all(math.isfinite(v) for v in obj.offsets_.values()):
            raise ModelFileError(f"{source}: corrupt single-track model: offsets must be finite")
        if d.get("fit"):
            obj.fit_report_ = d["fit"]
        return obj
