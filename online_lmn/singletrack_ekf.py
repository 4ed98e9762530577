"""The single-track model online: an extended Kalman filter that tracks cornering stiffness, steering gain and
steering offset.

The offline :class:`~online_lmn.singletrack.SingleTrack` is fitted once and then runs free. A car's tyres, load
and road change (a wet road halves the grip and, with it, the cornering stiffness), so a vehicle-dynamics engineer
would run the same model in a filter that keeps re-estimating the parameters that change, as openpilot's
``paramsd`` does with its stiffness factor, steering ratio and steering-angle offset. This is that filter, the
online baseline beside the LMN's validity-weighted RLS.

State ``x = [vy, r, ln s, ln g, d0]``:

- ``vy, r``: lateral velocity (m/s) and yaw rate (rad/s) of the single-track model (ISO 8855);
- ``s``: one stiffness factor on both axles, ``cf = s cf0``, ``cr = s cr0`` (friction and tyre wear scale both);
- ``g``: a steering-gain factor, ``g = g g0`` (steering ratio, angle-sensor scale);
- ``d0``: a steering offset (rad), the road-wheel angle at which the car runs straight: the tyres see
  ``delta - d0`` (an angle sensor's zero error, a pulling car, a road's camber);

where ``cf0, cr0, g0`` (and ``a, b, kappa``, kept) are the offline fit's. The steering offset starts from the
offline fit's ``d0``. The sensors' zero errors ``ay0, r0`` are the offline fit's, kept: a virtual sensor runs with
its own sensor out, where that sensor's zero cannot be followed. The factors are random walks, estimated in
logarithms so that they stay positive; they are kept within ``[1 / FACTOR_LIMIT, FACTOR_LIMIT]`` (a clamp is
counted).

Prediction (from tick k-1 to k, steer and vx held): the exact zero-order-hold discretisation of the model
(:func:`~online_lmn.singletrack.continuous_matrices`, the matrix exponential of the input-augmented 3x3 system, as
the offline model integrates). Its Jacobian: ``Phi`` for ``vy, r``; for ``ln g`` the input term itself (the input
column is linear in g); for ``d0`` minus the input column; for ``ln s`` a forward difference (one more exponential,
batched with the first).

Measurements, whichever are there at tick k: ``ay = s cf0 alpha_f + s cr0 alpha_r + ay0`` (its Jacobian analytic,
and ``d ay / d ln s = ay - ay0``) and ``yaw_rate = r + r0``. A missing value (NaN, an absent column, a sensor
out) is simply not used: with the yaw-rate sensor out the filter runs on ay, and its yaw rate is a virtual sensor
that uses the same signals as the LMN's (steer, vx and the other output), which is how it is scored
(``mode="virtual-sensor"``).
Below ``min_speed`` the update leaves the parameters alone (a Schmidt update: their rows of the gain are zero), as
paramsd learns only while the car moves: at a standstill the model's forces vanish.

Noise: the measurement noise assumed per output is the offline model's own output error on its training drive
(sensor noise plus what a linear model misses), unless given. The process noise (``q_*``, per tick) was chosen on
development drives (seeds 1000-1002 of both simulated cars, every scenario, never the bench's check drives): with
a first guess (``q_vy`` 0.05, ``q_r`` 0.005, ``q_gain`` 0.002, no offset) the virtual sensors were 0.84 of the
offline model's RMSE in the geometric mean over ``drift``, ``limit`` and ``default``; without the offset and with
the best gain noise (0.05 per tick) 0.61 over all five scenarios; with the offset 0.45. The simulator has no
steering offset, but its left/right slip difference steers the car, which the bicycle model cannot express: the
offset, moving at 0.003 rad per tick, takes that up, and the steering gain can move slowly (0.005) again. Read
``steer_offset`` as the steering the model misses, not as a sensor's zero alone. A yaw-rate noise well above the
sensor's (0.02 rad/s per tick) lets the filter correct r from ay. How fast a car's parameters move is the car's,
though: ``q_scale="auto"`` (the default) scales the three random walks by the one of 0.1, 0.3, 1 and 3 whose
virtual sensors are best on the drive the filter is fitted on (on the development drives, seeds 1000-1005, it
picked 1 on 27 of 60, 3 and 0.3 on 16 each, 0.1 on one; 0.436 of the offline model in the geometric mean, as with 1,
and within 2.1 % of it in every scenario). On drives nobody tuned on (``bench/virtual_sensor.py``: seeds 0-19 of
both cars, every scenario, and the real logs; 2026-12-23, seeded from the offline model with zero errors and its
weak prior) its virtual sensors are 0.46 of the offline model's RMSE in the median, within 3 sigma on 79 of the 80
``default`` drive-outputs; on the race car's oval 0.44 (ay) and 0.27 (yaw rate) of it, on the RAV4 log 1.04 and
1.61 times it. (Seeded from the six-parameter fit without a prior, as until then: 0.47, 78 of 80, the oval 0.12
and 0.58, the RAV4 1.72 and 1.76; in absolute terms the zero errors brought the RAV4's filter from 0.189 m/s^2 and
0.0109 rad/s to 0.084 and 0.0035, the oval's yaw rate from 0.0122 to 0.0023 rad/s, and its ay from 0.047 to
0.075 m/s^2.) The filter is filterpy's
:class:`~filterpy.kalman.ExtendedKalmanFilter`, with the prediction above in place of its linear one. Nothing here
does I/O.
"""

from __future__ import annotations

import math

import numpy as np
import pandas as pd

from .exceptions import ConfigurationError, ModelFileError, NotFittedError
from .outage import outage_rows, outage_windows
from .params import Hyperparameters, Interval
from .persistence import JSONFile
from .schema import SAMPLE_PERIOD, validate_drive
from .singletrack import (COLUMNS, NO_OFFSETS, OFFSETS, OUTPUTS, PARAMETERS, V_MIN, FreeRunScores, SingleTrack,
                          continuous_matrices, lateral_acceleration, zoh_exponential)

__all__ = ["SingleTrackEKF", "FACTOR_LIMIT", "Q_SCALES"]

FORMAT = "online_lmn.SingleTrackEKF"
VERSION = 3  # 2: the process-noise scale q_scale_ (a version-1 file reads as scale 1); 3: the seed's zero errors
FACTOR_LIMIT = 4.0
"""The stiffness and steering-gain factors are kept within ``[1 / FACTOR_LIMIT, FACTOR_LIMIT]`` of the offline
fit's values."""
DIM = 5  # vy, r, ln s, ln g, steering offset
Q_SCALES = (0.1, 0.3, 1.0, 3.0)
"""The scales of the parameters' random walks that ``q_scale="auto"`` chooses from on the training drive."""
_EPS = 1e-6  # relative step of the stiffness factor's forward difference
MODES = ("virtual-sensor", "simulation")


def _value(sample: dict, key: str) -> float:
    """``sample[key]`` as a float; NaN where it is missing, None or not a number (a sensor out)."""
    try:
        return float(sample.get(key, math.nan))
    except (TypeError, ValueError):
        return math.nan


def _filter(dim_x: int):
    from filterpy.kalman import ExtendedKalmanFilter

    class _ZOHFilter(ExtendedKalmanFilter):
        """filterpy's EKF with the exact discretisation as its prediction: ``predict_x`` sets ``F`` too."""

        step = None  # set to the prediction function, (x, u) -> (x_next, F)

        def predict_x(self, u=0):
            self.x, self.F = self.step(self.x, u)

    return _ZOHFilter(dim_x=dim_x, dim_z=2)


class SingleTrackEKF(FreeRunScores, Hyperparameters, JSONFile):
    """Extended Kalman filter on the linear single-track model, tracking its stiffness, steering gain and offset (see
    the module docstring).

    Parameters
    ----------
    q_vy, q_r : float
        Process noise of the lateral velocity (m/s) and yaw rate (rad/s) per tick: what the linear model misses.
    q_stiffness, q_gain : float
        Random-walk std of ``ln s`` and ``ln g`` per tick (0 freezes a factor at its start).
    r_ay, r_yaw : float, optional
        Measurement noise std of ay (m/s^2) and yaw rate (rad/s); default the offline model's output error on the
        training drive.
    q_offset, p_offset : float
        Random-walk std per tick and initial std of the steering offset ``d0`` (rad).
    q_scale : float or "auto"
        Scale on the three parameters' random walks (``q_stiffness``, ``q_gain``, ``q_offset``). ``"auto"``: the one
        of :data:`Q_SCALES` whose virtual sensors (the geometric mean of both outputs' RMSE) are best on the drive
        :meth:`fit` or :meth:`seed` is given, so that how fast the parameters move is the car's, not the development
        drives' (without a drive it is 1). The choice is ``q_scale_``, the scores ``q_scale_scores_``.
    p_factor : float
        Initial std of ``ln s`` and ``ln g`` (how far the offline values may be off at the start).
    min_speed : float
        m/s. Below it the parameters do not learn (the measurements still correct vy and r; counted as ``slow``):
        near a standstill the model's forces vanish, and the filter would explain a still car by shrinking its
        stiffness and steering gain, as paramsd also learns only while the car moves.
    warmup : int
        Rows at the start left out of scores; in ``virtual-sensor`` mode the output's sensor is blanked after them.
    single_track : dict, optional
        Options of the offline :class:`~online_lmn.singletrack.SingleTrack` that :meth:`fit` fits first.

    Examples
    --------
    >>> import online_lmn
    >>> from online_lmn.baselines import SingleTrackEKF
    >>> df = online_lmn.load_default_dataset()
    >>> ekf = SingleTrackEKF().fit(df.iloc[:600])   # chooses its q_scale on these rows too
    >>> out = ekf.step({"steer": 0.01, "vx": 20.0, "ay": 0.5})   # the yaw-rate sensor is out this tick
    >>> sorted(out)
    ['ay', 'steer_gain', 'steer_offset', 'stiffness', 'yaw_rate']
    """

    outputs = list(OUTPUTS)
    FILE_FORMAT, FILE_READS = FORMAT, (1, 2, VERSION)
    _parameter_constraints = {"q_vy": Interval(0, None), "q_r": Interval(0, None), "q_stiffness": Interval(0, None),
                              "q_gain": Interval(0, None), "q_offset": Interval(0, None),
                              "p_offset": Interval(0, None), "p_factor": Interval(0, None),
                              "min_speed": Interval(0, None)}

    def __init__(self, *, q_vy: float = 0.01, q_r: float = 0.02, q_stiffness: float = 0.005,
                 q_gain: float = 0.005, q_offset: float = 0.003, p_offset: float = 0.01, q_scale="auto",
                 r_ay: float | None = None, r_yaw: float | None = None, p_factor: float = 0.1, min_speed: float = 3.0,
                 warmup: int = 2, single_track: dict | None = None):
        self.q_vy = q_vy
        self.q_r = q_r
        self.q_stiffness = q_stiffness
        self.q_gain = q_gain
        self.q_offset = q_offset
        self.p_offset = p_offset
        self.q_scale = q_scale
        self.r_ay = r_ay
        self.r_yaw = r_yaw
        self.p_factor = p_factor
        self.min_speed = min_speed
        self.warmup = warmup
        self.single_track = single_track

    def _validate_params(self) -> None:
        super()._validate_params()
        if self.q_scale != "auto" and self.q_scale not in Interval(0, None):
            raise ConfigurationError(f"q_scale must be 'auto' or in [0, inf), got {self.q_scale!r}")

    # ------------------------------------------------------------------ fitting
    def fit(self, df: pd.DataFrame) -> "SingleTrackEKF":
        """Fit the offline single-track model on a drive (columns ``t, steer, vx, ay, yaw_rate``) and start the
        filter from it (:meth:`seed`)."""
        return self.seed(SingleTrack(**(self.single_track or {})).fit(df), df)

    def seed(self, model: SingleTrack, df: pd.DataFrame | None = None) -> "SingleTrackEKF":
        """Start from a fitted :class:`SingleTrack`; the measurement noise not given is its output error on
        ``df`` (required then), and ``q_scale="auto"`` is chosen on ``df``."""
        self._validate_params()
        if not hasattr(model, "params_"):
            raise NotFittedError("seed needs a fitted SingleTrack: call its fit(df) first")
        noise = {"ay": self.r_ay, "yaw_rate": self.r_yaw}
        if any(v is None for v in noise.values()):
            if df is None:
                raise ConfigurationError("give r_ay and r_yaw, or a drive to take them from the model's output error")
            s = model.score(df, "simulation")
            noise = {o: float(v) if v is not None else s[o]["rmse"] for o, v in noise.items()}
        if not all(math.isfinite(v) and v > 0 for v in noise.values()):
            raise ConfigurationError(f"measurement noise must be positive and finite, got {noise}")
        self.params_ = dict(model.params_)
        self.offsets_ = dict(getattr(model, "offsets_", NO_OFFSETS))
        self.noise_ = noise
        self.q_scale_, self.q_scale_scores_ = 1.0 if self.q_scale == "auto" else float(self.q_scale), {}
        self.reset()
        if self.q_scale == "auto" and df is not None:
            self._choose_scale(df)
            self.reset()
        return self

    def _choose_scale(self, df: pd.DataFrame) -> None:
        """``q_scale_``: the scale of :data:`Q_SCALES` whose virtual sensors on ``df`` are best (the geometric mean
        of both outputs' RMSE; a scale whose run is not finite loses)."""
        scores = {}
        for scale in Q_SCALES:
            self.q_scale_ = scale
            s = self.score(df, "virtual-sensor")
            rmse = [s[o]["rmse"] for o in OUTPUTS]
            scores[scale] = float(np.exp(np.mean(np.log(rmse)))) if all(np.isfinite(rmse)) else math.inf
        self.q_scale_ = min(scores, key=lambda k: (scores[k], abs(math.log(k))))
        self.q_scale_scores_ = scores

    def _check_fitted(self):
        if not hasattr(self, "params_"):
            raise NotFittedError("this SingleTrackEKF is not fitted yet: call fit(df), seed(model) or load(path)")

    # ------------------------------------------------------------------ the filter
    def reset(self, yaw_rate: float = 0.0) -> None:
        """Back to the offline model: ``vy = 0``, ``r`` from the measured ``yaw_rate`` (less the sensor's zero
        error), both factors 1, the offline fit's steering offset, the initial covariance."""
        self._check_fitted()
        self._validate_params()
        kf = _filter(DIM)
        kf.step = self._predict
        off = self.offsets_
        kf.x = np.array([[0.0], [float(yaw_rate) - off["yaw_rate"]], [0.0], [0.0], [off["steer"]]])
        kf.P = np.diag([1.0, 0.1, self.p_factor ** 2, self.p_factor ** 2, self.p_offset ** 2])
        k = self.q_scale_
        kf.Q = np.diag([self.q_vy ** 2, self.q_r ** 2, (k * self.q_stiffness) ** 2, (k * self.q_gain) ** 2,
                        (k * self.q_offset) ** 2])
        self._kf = kf
        self._held = None  # (vx, steer) of the last good tick: the input held until the next
        self.counts_ = {"ticks": 0, "bad_inputs": 0, "clamped": 0, "resets": 0, "slow": 0}

    def _p(self, ln_s: float, ln_g: float) -> list:
        p = [self.params_[k] for k in PARAMETERS]
        s, g = math.exp(ln_s), math.exp(ln_g)
        return [p[0] * s, p[1] * s, p[2], p[3], p[4], p[5] * g]

    def _predict(self, x: np.ndarray, u) -> tuple[np.ndarray, np.ndarray]:
        vx, steer = u
        ln_s, ln_g, offset = float(x[2, 0]), float(x[3, 0]), float(x[4, 0])
        steer -= offset
        mats = np.concatenate((continuous_matrices(self._p(ln_s, ln_g), [vx]),
                               continuous_matrices(self._p(ln_s + math.log1p(_EPS), ln_g), [vx])))
        e = zoh_exponential(mats * SAMPLE_PERIOD)
        xy = x[:2, 0]
        nxt = e[0, :2, :2] @ xy + e[0, :2, 2] * steer
        d_s = (e[1, :2, :2] @ xy + e[1, :2, 2] * steer - nxt) / math.log1p(_EPS)
        jac = np.eye(DIM)
        jac[:2, :2] = e[0, :2, :2]
        jac[:2, 2] = d_s
        jac[:2, 3] = e[0, :2, 2] * steer
        jac[:2, 4] = -e[0, :2, 2]
        return np.array([[nxt[0]], [nxt[1]], [ln_s], [ln_g], [offset]]), jac

    def _ay(self, x: np.ndarray, vx: float, steer: float) -> tuple[float, np.ndarray]:
        vy, r, ln_s, ln_g, offset = (float(v) for v in x[:, 0])
        p = self._p(ln_s, ln_g)
        v, steer = max(vx, V_MIN), steer - offset
        ay = float(lateral_acceleration(p, vy, r, vx, steer))
        cf, cr, a, b, _, g = p
        return ay, np.array([-(cf + cr) / v, (b * cr - a * cf) / v, ay, cf * g * steer, -cf * g])  # ay0 left out

    def step(self, sample: dict) -> dict:
        """One tick: predict from the last, then update on whichever of ``ay`` and ``yaw_rate`` ``sample`` has
        (a missing key, None or NaN is a sensor out). ``steer`` and ``vx`` must be finite: a tick without them is
        counted (``counts_["bad_inputs"]``) and returns NaN estimates, and the filter keeps its state. Returns the
        estimates of ay and yaw_rate after the update, the stiffness and steering-gain factors and the steering
        offset."""
        self._check_fitted()
        vx, steer = _value(sample, "vx"), _value(sample, "steer")
        self.counts_["ticks"] += 1
        if not (math.isfinite(vx) and math.isfinite(steer)):
            self.counts_["bad_inputs"] += 1
            return {"ay": math.nan, "yaw_rate": math.nan, **self.factors()}
        kf = self._kf
        if self._held is not None:
            kf.predict(u=self._held)
        self._held = (vx, steer)
        z, rows, noise = [], [], []
        ay_hat, h_ay = self._ay(kf.x, vx, steer)
        zero = self.offsets_
        for name, h, hx in (("ay", h_ay, ay_hat), ("yaw_rate", np.array([0.0, 1.0, 0.0, 0.0, 0.0]), float(kf.x[1, 0]))):
            value = _value(sample, name)
            if math.isfinite(value):
                z.append(value - zero[name] - hx)
                rows.append(h)
                noise.append(self.noise_[name] ** 2)
        if z:
            H, innovation, R = np.array(rows), np.array(z)[:, None], np.diag(noise)
            if vx >= self.min_speed:
                kf.update(innovation, lambda x: H, lambda x: np.zeros((len(z), 1)), R=R)
            else:
                self._update_motion_only(H, innovation, R)
        self._keep_sane()
        ay, _ = self._ay(kf.x, vx, steer)
        return {"ay": ay + zero["ay"], "yaw_rate": float(kf.x[1, 0]) + zero["yaw_rate"], **self.factors()}

    def _update_motion_only(self, H: np.ndarray, innovation: np.ndarray, R: np.ndarray) -> None:
        """The measurement update below ``min_speed``: vy and r take the measurements in, the parameters do not
        (a Schmidt, "consider", update: their rows of the gain are zero; the Joseph form keeps P consistent for that
        gain). filterpy's update has no such form."""
        kf = self._kf
        gain = kf.P @ H.T @ np.linalg.inv(H @ kf.P @ H.T + R)
        gain[2:, :] = 0.0
        kf.x = kf.x + gain @ innovation
        i_kh = np.eye(DIM) - gain @ H
        kf.P = i_kh @ kf.P @ i_kh.T + gain @ R @ gain.T
        self.counts_["slow"] += 1

    def _keep_sane(self) -> None:
        kf = self._kf
        if not (np.isfinite(kf.x).all() and np.isfinite(kf.P).all()):
            self.counts_["resets"] += 1  # cannot happen on finite inputs; if it does, start over, not NaN forever
            counts, held = self.counts_, self._held
            self.reset()
            self.counts_, self._held = counts, held
            return
        lim = math.log(FACTOR_LIMIT)
        for i in (2, 3):
            if abs(kf.x[i, 0]) > lim:
                kf.x[i, 0] = math.copysign(lim, kf.x[i, 0])
                self.counts_["clamped"] += 1

    def factors(self) -> dict:
        """The current stiffness and steering-gain factors (1 = the offline fit's) and steering offset (rad)."""
        x = self._kf.x
        return {"stiffness": math.exp(float(x[2, 0])), "steer_gain": math.exp(float(x[3, 0])),
                "steer_offset": float(x[4, 0])}

    # ------------------------------------------------------------------ drives
    def run(self, df: pd.DataFrame, measured=OUTPUTS, after: int = 0) -> pd.DataFrame:
        """Run a fresh filter (from the seed) over ``df``; the outputs not in ``measured`` are blanked from row
        ``after`` on. Returns ``t, ay, yaw_rate, stiffness, steer_gain, steer_offset`` per row. The filter's own
        state is left as it was."""
        self._check_fitted()
        saved = (self._kf, self._held, self.counts_)
        try:
            first = float(df["yaw_rate"].iloc[0]) if "yaw_rate" in df.columns else math.nan
            self.reset(first if math.isfinite(first) else self.offsets_["yaw_rate"])  # unknown: straight ahead
            cols = {c: df[c].to_numpy(float) for c in ("steer", "vx", *OUTPUTS) if c in df.columns}
            rows = []
            for k in range(len(df)):
                sample = {c: v[k] for c, v in cols.items() if c in ("steer", "vx") or c in measured or k < after}
                rows.append(self.step(sample))
        finally:
            self._kf, self._held, self.counts_ = saved
        out = pd.DataFrame(rows)
        out.insert(0, "t", df["t"].to_numpy())
        return out

    def predict(self, df: pd.DataFrame, mode: str = "virtual-sensor", *, outage=None) -> pd.DataFrame:
        """``t, ay, yaw_rate`` over ``df``. ``virtual-sensor``: each output from its own run with that output's
        sensor blanked after ``warmup`` rows and the other measured; ``simulation``: both blanked (the filter then
        only predicts, and its factors stay where the warm-up left them). ``outage`` (seconds, ``virtual-sensor``):
        each output's sensor out for that long at a time (:mod:`online_lmn.outage`): one filter runs over ``df``
        with both sensors, and at each outage's start a copy of it runs the outage with that output's sensor out,
        so every outage meets the filter as both sensors left it; NaN before the first."""
        self._check_fitted()
        if mode not in MODES:
            raise ConfigurationError(f"SingleTrackEKF estimates an output without its sensor: mode must be one of "
                                     f"{list(MODES)}, got {mode!r}")
        if outage is not None:
            return self._over_outages(df, mode, outage)
        df = validate_drive(df, min_rows=1, source="data", columns=COLUMNS)
        if mode == "simulation":
            run = self.run(df, measured=(), after=self.warmup)
            return run[["t", *OUTPUTS]]
        out = {"t": df["t"].to_numpy()}
        for o in OUTPUTS:
            out[o] = self.run(df, measured=tuple(x for x in OUTPUTS if x != o), after=self.warmup)[o].to_numpy()
        return pd.DataFrame(out)

    def _over_outages(self, df: pd.DataFrame, mode: str, outage) -> pd.DataFrame:
        """The virtual sensors over outages of ``outage`` seconds, each from the filter as it stands at its start
        with both sensors until then (an adapting filter's outage, unlike a fixed model's, depends on what came
        before it); the filter's own state is left as it was."""
        width = outage_rows(outage, mode)
        df = validate_drive(df, min_rows=self.warmup + 1, source="data", columns=COLUMNS,
                            needed_for=f"{self.warmup} of warm-up and an outage")
        n = len(df)
        ends = dict(outage_windows(n, self.warmup, width))
        cols = {c: df[c].to_numpy(float) for c in ("steer", "vx", *OUTPUTS)}
        out = {o: np.full(n, np.nan) for o in OUTPUTS}
        saved = (self._kf, self._held, self.counts_)
        try:
            first = float(cols["yaw_rate"][0])
            self.reset(first if math.isfinite(first) else self.offsets_["yaw_rate"])
            for k in range(n):
                if k in ends:
                    both = self.get_state()
                    for o in OUTPUTS:
                        self.set_state(both)
                        for j in range(k, ends[k]):
                            out[o][j] = self.step({c: v[j] for c, v in cols.items() if c != o})[o]
                    self.set_state(both)
                self.step({c: v[k] for c, v in cols.items()})
        finally:
            self._kf, self._held, self.counts_ = saved
        return pd.DataFrame({"t": df["t"].to_numpy(), **out})

    # ------------------------------------------------------------------ persistence
    def get_state(self) -> dict:
        """The filter's state as plain data: ``x`` (vy, r, ln s, ln g, d0), its covariance ``P``, the input held
        since the last tick and the counters."""
        self._check_fitted()
        kf = self._kf
        return {"x": kf.x[:, 0].tolist(), "P": kf.P.tolist(),
                "held": list(self._held) if self._held is not None else None, "counts": dict(self.counts_)}

    def set_state(self, state: dict) -> None:
        """Continue from a :meth:`get_state`; a state of the wrong shape or not finite is refused
        (ConfigurationError) and the filter keeps its own."""
        self._check_fitted()
        try:
            x, p = np.asarray(state["x"], float), np.asarray(state["P"], float)
            held = tuple(float(v) for v in state["held"]) if state.get("held") is not None else None
            counts = {k: int(v) for k, v in state.get("counts", {}).items() if k in self.counts_}
        except (KeyError, TypeError, ValueError) as err:
            raise ConfigurationError(f"not a filter state: {type(err).__name__}: {err}") from err
        if x.shape != (DIM,) or p.shape != (DIM, DIM) or (held is not None and len(held) != 2):
            raise ConfigurationError(f"a filter state has x of {DIM} entries, P of {DIM}x{DIM} and a held input of 2, "
                                     f"got {x.shape}, {p.shape} and {held}")
        if not (np.isfinite(x).all() and np.isfinite(p).all()):
            raise ConfigurationError("a filter state must be finite")
        self._kf.x, self._kf.P, self._held = x[:, None].copy(), p.copy(), held
        self.counts_.update(counts)

    def to_dict(self) -> dict:
        """The hyperparameters, the seed (the offline parameters, zero errors and noise) and the filter's state."""
        self._check_fitted()
        return {"format": FORMAT, "version": VERSION, "params": self.get_params(),
                "seed_parameters": dict(self.params_), "seed_offsets": dict(self.offsets_), "noise": dict(self.noise_),
                "q_scale": self.q_scale_,
                "q_scale_scores": [[k, v if math.isfinite(v) else None] for k, v in self.q_scale_scores_.items()],
                "state": self.get_state()}

    @classmethod
    def from_dict(cls, d: dict, source: str = "<dict>") -> "SingleTrackEKF":
        try:
            obj = cls(**d["params"])
            obj.params_ = {k: float(d["seed_parameters"][k]) for k in PARAMETERS}
            obj.offsets_ = {k: float(d.get("seed_offsets", NO_OFFSETS)[k]) for k in OFFSETS}  # versions 1, 2: none
            obj.noise_ = {o: float(d["noise"][o]) for o in OUTPUTS}
            obj.q_scale_ = float(d.get("q_scale", 1.0))  # version 1: the scale was 1
            obj.q_scale_scores_ = {float(k): math.inf if v is None else float(v)
                                   for k, v in d.get("q_scale_scores", [])}
            if not all(math.isfinite(v) and v > 0 for v in [*obj.params_.values(), *obj.noise_.values()]):
                raise ValueError("parameters and noise must be positive and finite")
            if not all(math.isfinite(v) for v in obj.offsets_.values()):
                raise ValueError("offsets must be finite")
            if not (math.isfinite(obj.q_scale_) and obj.q_scale_ >= 0):
                raise ValueError(f"q_scale must be finite and >= 0, got {obj.q_scale_}")
            obj.reset()
            obj.set_state(d["state"])
        except (KeyError, TypeError, ValueError, ConfigurationError) as err:
            raise ModelFileError(f"{source}: corrupt single-track filter: {type(err).__name__}: {err}") from err
        return obj
