"""Online identifier: the offline HBT fit seeds the networks, then every 10 Hz tick updates each leaf's local
model by validity-weighted recursive least squares (:mod:`online_lmn.rls`), so the model follows the car.

One tick (:meth:`OnlineIdentifier.step`):

1. the tick's inputs (slips, steering) enter the lag history; a NaN, inf or missing input is replaced there by the
   signal's last valid value and marked, and every network that needs it holds its last estimate (``held``);
2. the three estimates are computed from the history *before* the tick's measured outputs are used;
3. each network whose measured output is present and finite, and whose regressors are all real measurements, is
   updated (only its leaves with validity >= ``activity_threshold``);
4. the measured outputs enter the history; a missing one is replaced by the network's own estimate (a virtual
   sensor: the network runs in simulation mode on that output until measurements return, and says so).

The history holds ``max_lag + 1`` rows of the six signals: memory is bounded and O(1) per tick.

All three networks are processed as one batch: their leaves are stacked (parameters padded to the widest
regressor), their splits concatenated, so a tick is a fixed, small number of numpy calls whatever the tree sizes.
"""

from __future__ import annotations

import enum
import math
from typing import NamedTuple

import numpy as np
import pandas as pd

from .exceptions import ConfigurationError, ModelFileError
from .identifier import VehicleIdentifier
from .network import sigmoid
from .persistence import dump_json_atomic, load_json
from .rls import bound_trace, leaf_forgetting, rls_update, seed_covariance
from .schema import INPUTS, OUTPUTS, validate_drive

__all__ = ["OnlineIdentifier", "OutputEstimate", "Flags", "MODES"]

FORMAT = "online_lmn.OnlineIdentifier"
VERSION = 1
SIGNALS = INPUTS + OUTPUTS
MODES = ("one-step", "virtual-sensor", "held", "warmup")


class Flags(enum.IntFlag):
    """Why an estimate is what it is (bit mask, also sent in the CAN status message)."""

    NONE = 0
    WARMUP = 1  #: the lag history is not full yet: no estimate
    INPUT_INVALID = 2  #: an input regressor was NaN, inf or missing: the last estimate is held
    OUTPUT_MISSING = 4  #: this tick's measured output is missing or not finite: no update
    VIRTUAL = 8  #: an output regressor is the model's own estimate (virtual sensor)
    EXTRAPOLATION = 16  #: a regressor lies outside the training range by more than the margin
    NOT_UPDATED = 32  #: the network was not updated this tick
    REJECTED = 64  #: an update gave a non-finite result and was discarded (never expected)
    NOT_EXCITED = 128  #: the network's inputs have not varied enough recently to learn from (no update)


class OutputEstimate(NamedTuple):
    """One output's estimate for one tick."""

    value: float  #: NaN only while warming up (or held before any estimate existed)
    mode: str  #: "one-step", "virtual-sensor", "held" or "warmup"
    flags: int  #: bit mask of :class:`Flags`
    innovation: float  #: measured - estimate (NaN without a measurement)

    @property
    def valid(self) -> bool:
        """True when the estimate comes from a full, real-valued history (one-step or virtual sensor)."""
        return self.mode in ("one-step", "virtual-sensor")

    @property
    def flag_set(self) -> Flags:
        return Flags(self.flags)


_WARMUP = int(Flags.WARMUP | Flags.NOT_UPDATED)
_INPUT_INVALID = int(Flags.INPUT_INVALID)
_MISSING = int(Flags.OUTPUT_MISSING)
_VIRTUAL = int(Flags.VIRTUAL)
_EXTRAPOLATION = int(Flags.EXTRAPOLATION)
_NOT_UPDATED = int(Flags.NOT_UPDATED)
_REJECTED = int(Flags.REJECTED)
_NOT_EXCITED = int(Flags.NOT_EXCITED)


def _as_float(v) -> float:
    if v is None:
        return math.nan
    try:
        return float(v)
    except (TypeError, ValueError):
        return math.nan


class OnlineIdentifier:
    """Per-leaf validity-weighted RLS on top of a fitted :class:`VehicleIdentifier` (river-style online learner).

    Parameters
    ----------
    identifier : VehicleIdentifier
        A fitted identifier: its networks' structure (splits) stays fixed; their local models adapt.
    forgetting : float
        lambda of the validity-weighted forgetting ``lambda_i = 1 - (1 - lambda) Phi_i``; the default 0.995 gives a
        fully active leaf an effective memory of 1 / (1 - lambda) = 200 ticks (20 s at 10 Hz).
    activity_threshold : float
        Leaves with validity below it are not updated (anti-windup; they are not excited anyway).
    trace_factor : float
        Bound of trace(P_i) as a multiple of its seed's trace (anti-windup).
    error : {"local", "global"}
        The error that drives leaf i: ``"local"`` (default), ``y - f_i(x)``, makes each leaf a self-contained
        weighted least-squares estimator (Nelles' local estimation, the online counterpart of the offline WLS of
        eq. 4), robust and free of interaction between leaves; ``"global"``, ``y - y_hat``, fits the blended
        output, which can interpolate better between leaves but couples their updates.
    seed_ridge : float
        Relative ridge of the seed covariance (see :func:`online_lmn.rls.seed_covariance`).
    extrapolation_margin : float
        A regressor further than this share of the training range outside it sets ``Flags.EXTRAPOLATION``.
    min_excitation : float
        Conditional updating (Astrom & Wittenmark, *Adaptive Control*, 2nd ed., sec. 11.2): a network learns only
        while the exponentially weighted variance (memory 1 / (1 - lambda)) of its input regressors (slips,
        steering; scaled to the training range) summed over them is at least this (default 1e-4: a standard
        deviation of 1 % of the training range). Without excitation there is nothing to learn, and the sensor
        noise on the output lags would otherwise pull the parameters towards a noise regression (errors in
        variables) while the estimate itself looks fine: the classic drift behind covariance windup.
    learn : bool
        False freezes the parameters (the networks only estimate: the offline model run tick by tick).

    Examples
    --------
    >>> import online_lmn
    >>> df = online_lmn.load_default_dataset()
    >>> online = online_lmn.OnlineIdentifier(online_lmn.VehicleIdentifier("extended").fit(df.iloc[:1750]))
    >>> est = online.step(df.iloc[1750].to_dict())   # the first ticks warm up the lag history
    >>> est["ay"].mode
    'warmup'
    >>> for _, row in df.iloc[1751:1760].iterrows():
    ...     est = online.step(row.to_dict())
    >>> est["ay"].mode, bool(abs(est["ay"].value - df["ay"].iloc[1759]) < 0.2)
    ('one-step', True)
    """

    def __init__(self, identifier: VehicleIdentifier, *, forgetting: float = 0.995,
                 activity_threshold: float = 0.01, trace_factor: float = 100.0, error: str = "local",
                 seed_ridge: float = 1e-4, extrapolation_margin: float = 0.1, min_excitation: float = 1e-4,
                 learn: bool = True):
        if not hasattr(identifier, "networks_"):
            raise ConfigurationError("OnlineIdentifier needs a fitted VehicleIdentifier")
        if not 0.0 < forgetting <= 1.0:
            raise ConfigurationError(f"forgetting must be in (0, 1], got {forgetting}")
        if error not in ("local", "global"):
            raise ConfigurationError(f"error must be 'local' or 'global', got {error!r}")
        if not 0.0 < activity_threshold < 1.0:
            raise ConfigurationError(f"activity_threshold must be in (0, 1), got {activity_threshold}")
        if not trace_factor >= 1.0:
            raise ConfigurationError(f"trace_factor must be >= 1, got {trace_factor}")
        self.identifier = identifier
        self.forgetting = forgetting
        self.activity_threshold = activity_threshold
        self.trace_factor = trace_factor
        self.error = error
        self.seed_ridge = seed_ridge
        self.extrapolation_margin = extrapolation_margin
        self.min_excitation = min_excitation
        self.learn = learn
        self._compile()
        self.reset()

    # ------------------------------------------------------------------ structure (fixed)
    def _compile(self) -> None:
        ident = self.identifier
        self.outputs = list(ident.networks_)
        self._out_sig = np.array([SIGNALS.index(o) for o in self.outputs], dtype=np.intp)
        self.max_lag = ident.max_lag_
        n_sig = len(SIGNALS)
        nets = [ident.networks_[o] for o in self.outputs]
        q_max = max(n.n_features for n in nets) + 1
        gather, off, scale, term_net, term_is_output = [], [], [], [], []
        leaf_net, leaf_x, feat, center, steep, paths = [], [], [], [], [], []
        z_base, leaf_base, split_base = 0, 0, 0
        n_splits_total = sum(len(n.splits) for n in nets)
        self._leaf_slices = []
        for k, (name, net) in enumerate(zip(self.outputs, nets)):
            spec = ident.specs_[name]
            p = net.n_features
            for t in spec.terms:
                gather.append(t.lag * n_sig + SIGNALS.index(t.signal))  # index into the flattened history
                term_net.append(k)
                term_is_output.append(t.signal in OUTPUTS)
            off.extend(net.offset)
            scale.extend(net.scale)
            # x of a leaf: [1, z_net..., 0 padding] as indices into [1, z_all..., 0]
            zero = -1  # placeholder, resolved below
            for _ in range(net.n_leaves):
                leaf_net.append(k)
                leaf_x.append([0] + [1 + z_base + j for j in range(p)] + [zero] * (q_max - 1 - p))
            for s in net.splits:
                feat.append(z_base + s.feature)
                center.append(s.center)
                steep.append(s.steepness)
            # paths: this net's local columns [psi_0..J-1, 1-psi_0.., 1] -> global [psi_all, 1-psi_all, 1]
            j_n = len(net.splits)
            for row in net._paths:
                g = []
                for c in row[:max(net._depth, 1)]:
                    if c == 2 * j_n:
                        g.append(2 * n_splits_total)
                    elif c >= j_n:
                        g.append(n_splits_total + split_base + (c - j_n))
                    else:
                        g.append(split_base + c)
                paths.append(g)
            self._leaf_slices.append(slice(leaf_base, leaf_base + net.n_leaves))
            z_base += p
            leaf_base += net.n_leaves
            split_base += j_n
        leaf_x = np.array(leaf_x, dtype=np.intp)
        leaf_x[leaf_x == -1] = z_base + 1  # the trailing 0 of [1, z_all, 0]
        depth = max(len(p) for p in paths)
        self._paths = np.full((len(paths), depth), 2 * n_splits_total, dtype=np.intp)
        for i, p in enumerate(paths):
            self._paths[i, :len(p)] = p
        self._gather = np.array(gather, dtype=np.intp)
        self._off = np.array(off)
        self._scale = np.array(scale)
        self._term_net = np.array(term_net, dtype=np.intp)
        self._no_net = np.zeros(len(nets), dtype=bool)
        self._term_onehot = (np.arange(len(nets))[:, None] == self._term_net[None, :]).astype(float)
        self._term_is_output = np.array(term_is_output, dtype=bool)
        self._input_terms = np.flatnonzero(~self._term_is_output)
        self._input_onehot = self._term_onehot[:, self._input_terms]
        self._leaf_net = np.array(leaf_net, dtype=np.intp)
        self._leaf_x = leaf_x
        self._feat = np.array(feat, dtype=np.intp)
        self._center = np.array(center)
        self._steep = np.array(steep)
        self._n_splits = n_splits_total
        self._q_max = q_max
        self._n_nets = len(nets)
        self._n_leaves = len(leaf_net)
        self._xfull = np.zeros(z_base + 2)
        self._xfull[0] = 1.0
        self._ones = np.ones(1)
        self._noise_var = np.array([ident.noise_var_.get(o, 1.0) if hasattr(ident, "noise_var_") else 1.0
                                    for o in self.outputs])
        self._r_leaf = self._noise_var[self._leaf_net]

    def reset(self) -> None:
        """Learned state back to the offline fit (parameters, covariances, history, counters)."""
        ident = self.identifier
        m, q = self._n_leaves, self._q_max
        self.theta_ = np.zeros((m, q))
        self.P_ = np.zeros((m, q, q))
        for k, name in enumerate(self.outputs):
            net = ident.networks_[name]
            sl = self._leaf_slices[k]
            qn = net.n_features + 1
            self.theta_[sl, :qn] = net.theta
            info = getattr(ident, "leaf_information_", {}).get(name)
            var = self._noise_var[k]
            for i in range(net.n_leaves):
                if info is not None:
                    self.P_[sl.start + i, :qn, :qn] = seed_covariance(info[i], var, self.seed_ridge)
                else:  # a model saved without its information matrices: a vague prior
                    self.P_[sl.start + i, :qn, :qn] = np.eye(qn) * var * 1e3
        self.trace_max_ = self.trace_factor * np.einsum("mii->m", self.P_)
        self.lambda_ = np.ones(m)  # last forgetting factor applied per leaf
        self.innovation_ = np.full(m, np.nan)  # last error used per leaf
        self.n_updates_ = np.zeros(m, dtype=np.int64)
        self.validity_ = np.zeros(m)  # validities of the last estimated tick
        n_sig = len(SIGNALS)
        self.history_ = np.zeros((self.max_lag + 1, n_sig))  # row l = lag l; values always finite
        self.history_ok_ = np.zeros((self.max_lag + 1, n_sig), dtype=bool)  # True: a real measurement
        self.last_valid_ = np.zeros(n_sig)
        self.last_estimate_ = np.full(self._n_nets, np.nan)
        n_in_terms = int((~self._term_is_output).sum())
        self.input_mean_ = np.zeros(n_in_terms)  # exponentially weighted mean of the input regressors (scaled)
        self.input_var_ = np.zeros(n_in_terms)  # and their variance: the excitation
        self.input_seen_ = False
        self.filled_ = 0
        self.counters_ = {"ticks": 0, "estimates": 0, "warmup": 0, "held": 0, "virtual": 0,
                          "invalid_inputs": 0, "missing_outputs": 0, "updates": 0, "leaf_updates": 0,
                          "rejected_updates": 0, "unexcited": 0}

    # ------------------------------------------------------------------ the tick
    def _prepare(self, sample):
        """Compute the tick's history and estimates without changing any state."""
        hist = np.empty_like(self.history_)
        ok = np.empty_like(self.history_ok_)
        hist[1:] = self.history_[:-1]
        ok[1:] = self.history_ok_[:-1]
        get = sample.get
        n_in = len(INPUTS)
        bad_inputs = 0
        for j in range(n_in):
            v = _as_float(get(SIGNALS[j]))
            if math.isfinite(v):
                hist[0, j] = v
                ok[0, j] = True
            else:
                hist[0, j] = self.last_valid_[j]
                ok[0, j] = False
                bad_inputs += 1
        hist[0, n_in:] = hist[1, n_in:]  # placeholders; outputs at lag 0 are never regressors
        ok[0, n_in:] = False
        tick = {"hist": hist, "ok": ok, "bad_inputs": bad_inputs}
        if self.filled_ < self.max_lag:
            tick["warmup"] = True
            return tick
        tick["warmup"] = False
        z = (hist.ravel()[self._gather] - self._off) / self._scale
        xfull = self._xfull.copy()
        xfull[1:-1] = z
        x = xfull[self._leaf_x]
        if self._n_splits:
            psi = sigmoid(self._steep * (z[self._feat] - self._center))  # eq. 13
            cols = np.concatenate((psi, 1.0 - psi, self._ones))
            phi = cols[self._paths].prod(axis=1)  # eqs. 7-11
        else:
            phi = np.ones(self._n_leaves)
        f = np.einsum("mq,mq->m", x, self.theta_)  # eq. 2
        yhat = np.bincount(self._leaf_net, weights=phi * f, minlength=self._n_nets)  # eq. 1
        # per network: any input regressor substituted, any output regressor virtual, any regressor outside range
        m = self.extrapolation_margin
        if ok[1:].all() and bad_inputs == 0 and z.min() >= -m and z.max() <= 1 + m:  # the common case
            in_bad = out_virtual = extra = self._no_net
        else:
            term_bad = ~ok.ravel()[self._gather]
            per_term = np.stack((term_bad & ~self._term_is_output, term_bad & self._term_is_output,
                                 (z < -m) | (z > 1 + m)), axis=1)
            in_bad, out_virtual, extra = (self._term_onehot @ per_term > 0).T
        tick.update(z=z, x=x, phi=phi, f=f, yhat=yhat, in_bad=in_bad, out_virtual=out_virtual, extra=extra)
        return tick

    def _commit(self, tick, measured: np.ndarray) -> dict:
        """Learn from the tick's measured outputs, store the history, return the estimates.

        Per-output bookkeeping runs on Python lists: for three outputs that is faster than numpy calls.
        """
        c = self.counters_
        c["ticks"] += 1
        c["invalid_inputs"] += tick["bad_inputs"]
        meas = measured.tolist()
        meas_ok = [math.isfinite(v) for v in meas]
        c["missing_outputs"] += meas_ok.count(False)
        hist, ok = tick["hist"], tick["ok"]
        n_in = len(INPUTS)
        result = {}
        last = self.last_estimate_.tolist()
        if tick["warmup"]:
            c["warmup"] += 1
            values = [math.nan] * self._n_nets
            for k, name in enumerate(self.outputs):
                fl = _WARMUP | (0 if meas_ok[k] else _MISSING)
                result[name] = OutputEstimate(math.nan, "warmup", fl, math.nan)
        else:
            held = tick["in_bad"].tolist()
            virt = tick["out_virtual"].tolist()
            extra = tick["extra"].tolist()
            yhat = tick["yhat"].tolist()
            values = [last[k] if held[k] else yhat[k] for k in range(self._n_nets)]
            excited = self._excitation(tick)
            c["unexcited"] += excited.count(False)
            update = [self.learn and not held[k] and not virt[k] and meas_ok[k] and excited[k]
                      for k in range(self._n_nets)]
            rejected = self._update(tick, measured, np.array(update)).tolist() if any(update) \
                else [False] * self._n_nets
            self.validity_ = tick["phi"]
            c["estimates"] += 1
            for k, name in enumerate(self.outputs):
                fl = ((_INPUT_INVALID if held[k] else 0) | (0 if meas_ok[k] else _MISSING)
                      | (_VIRTUAL if virt[k] else 0) | (_EXTRAPOLATION if extra[k] else 0)
                      | (_NOT_UPDATED if (rejected[k] or not update[k]) else 0)
                      | (_REJECTED if rejected[k] else 0) | (0 if excited[k] else _NOT_EXCITED))
                if held[k]:
                    mode = "held"
                    c["held"] += 1
                elif virt[k] or not meas_ok[k]:
                    mode = "virtual-sensor"
                    c["virtual"] += 1
                else:
                    mode = "one-step"
                innov = meas[k] - values[k] if meas_ok[k] else math.nan
                result[name] = OutputEstimate(values[k], mode, fl, innov)
            self.last_estimate_ = np.array([v if math.isfinite(v) else lv for v, lv in zip(values, last)])
        # the measured outputs (or the virtual sensor's estimates, or the last value) enter the history
        for k in range(self._n_nets):
            col = n_in + k
            if meas_ok[k]:
                hist[0, col] = meas[k]
                ok[0, col] = True
            else:
                hist[0, col] = values[k] if math.isfinite(values[k]) else hist[1, col]
                ok[0, col] = False
        row_ok = ok[0]
        self.last_valid_ = hist[0].copy() if row_ok.all() else np.where(row_ok, hist[0], self.last_valid_)
        self.history_, self.history_ok_ = hist, ok
        if self.filled_ < self.max_lag:
            self.filled_ += 1
        return result

    def _excitation(self, tick) -> list:
        """Update the exponentially weighted mean and variance of the input regressors (only from valid inputs)
        and say, per network, whether they are excited enough to learn from."""
        if tick["bad_inputs"] == 0:
            lam = self.forgetting
            zi = tick["z"][self._input_terms]
            if not self.input_seen_:  # the mean starts at the first valid sample, the variance at zero
                self.input_mean_ = zi.copy()
                self.input_seen_ = True
            d = zi - self.input_mean_
            self.input_mean_ = self.input_mean_ + (1.0 - lam) * d
            self.input_var_ = lam * (self.input_var_ + (1.0 - lam) * d * d)
        return (self._input_onehot @ self.input_var_ >= self.min_excitation).tolist()

    def _update(self, tick, measured, update) -> np.ndarray:
        """RLS on the active leaves of the networks in ``update``; returns the networks whose update was rejected."""
        phi, x, f = tick["phi"], tick["x"], tick["f"]
        sel = np.flatnonzero(update[self._leaf_net] & (phi >= self.activity_threshold))
        rejected = np.zeros(self._n_nets, dtype=bool)
        if sel.size == 0:
            return rejected
        nets = self._leaf_net[sel]
        target = measured[nets]
        e = target - (f[sel] if self.error == "local" else tick["yhat"][nets])
        lam = leaf_forgetting(phi[sel], self.forgetting)
        theta, p, _ = rls_update(self.theta_[sel], self.P_[sel], x[sel], e, phi[sel], lam, self._r_leaf[sel])
        p = bound_trace(p, self.trace_max_[sel])
        if not math.isfinite(theta.sum() + p.sum()):  # never let a NaN into the model (one cheap check first)
            good = np.isfinite(theta).all(axis=1) & np.isfinite(p).all(axis=(1, 2))
            rejected[np.unique(nets[~good])] = True
            self.counters_["rejected_updates"] += int((~good).sum())
            good &= ~rejected[nets]
            sel, theta, p, e, lam = sel[good], theta[good], p[good], e[good], lam[good]
        self.theta_[sel] = theta
        self.P_[sel] = p
        self.lambda_[sel] = lam
        self.innovation_[sel] = e
        self.n_updates_[sel] += 1
        self.counters_["updates"] += int(np.count_nonzero(update & ~rejected))
        self.counters_["leaf_updates"] += int(sel.size)
        return rejected

    def _measured(self, sample) -> np.ndarray:
        get = sample.get
        return np.array([_as_float(get(o)) for o in self.outputs])

    def step(self, sample) -> dict[str, OutputEstimate]:
        """One 10 Hz tick: estimate the outputs from the history and the tick's inputs, then learn from the tick's
        measured outputs (any of ``vx``, ``ay``, ``yaw_rate`` in ``sample``; missing or NaN: virtual sensor)."""
        return self._commit(self._prepare(sample), self._measured(sample))

    def predict_one(self, x) -> dict[str, float]:
        """Estimates for a tick with inputs ``x`` (mapping of ``slip_fl``, ``slip_fr``, ``steer``); no state changes."""
        tick = self._prepare(x)
        if tick["warmup"]:
            return {o: math.nan for o in self.outputs}
        held = tick["in_bad"]
        vals = np.where(held, self.last_estimate_, tick["yhat"])
        return {o: float(v) for o, v in zip(self.outputs, vals)}

    def learn_one(self, x, y) -> None:
        """Advance one tick with inputs ``x`` and measured outputs ``y`` (mappings), updating the leaves."""
        self._commit(self._prepare(x), self._measured(y))

    # ------------------------------------------------------------------ drivers and diagnostics
    def run(self, df: pd.DataFrame, progress=None) -> pd.DataFrame:
        """Prequential run over a drive: each row is estimated, then learned. Output NaN in the table means a
        missing measurement (virtual sensor). Returns ``t``, the estimates, and ``<output>_mode`` /
        ``<output>_flags`` per output."""
        df = validate_drive(df, min_rows=1, source="data", allow_missing_outputs=True,
                            columns=("t",) + INPUTS + tuple(c for c in OUTPUTS if c in df.columns))
        cols = [c for c in SIGNALS if c in df.columns]
        arr = df[cols].to_numpy(dtype=float)
        n = len(df)
        est = np.full((n, self._n_nets), np.nan)
        modes = np.empty((n, self._n_nets), dtype=object)
        flags = np.zeros((n, self._n_nets), dtype=np.int64)
        for i in range(n):
            res = self.step(dict(zip(cols, arr[i])))
            for k, name in enumerate(self.outputs):
                r = res[name]
                est[i, k], modes[i, k], flags[i, k] = r.value, r.mode, int(r.flags)
            if progress is not None and i % 500 == 0:
                progress(i)
        out = pd.DataFrame({"t": df["t"].to_numpy()})
        for k, name in enumerate(self.outputs):
            out[name] = est[:, k]
        for k, name in enumerate(self.outputs):
            out[f"{name}_mode"] = modes[:, k]
            out[f"{name}_flags"] = flags[:, k]
        return out

    @property
    def noise_var(self) -> dict:
        """Measurement-noise variance r of each output (the offline fit's one-step residual variance)."""
        return {o: float(v) for o, v in zip(self.outputs, self._noise_var)}

    def network_parameters(self, output: str) -> np.ndarray:
        """Current local model parameters of one output's network (M, p + 1), scaled coordinates."""
        k = self.outputs.index(output)
        net = self.identifier.networks_[output]
        return self.theta_[self._leaf_slices[k], :net.n_features + 1].copy()

    def covariances(self, output: str) -> np.ndarray:
        k = self.outputs.index(output)
        q = self.identifier.networks_[output].n_features + 1
        return self.P_[self._leaf_slices[k], :q, :q].copy()

    def diagnostics(self) -> dict:
        """Per output and leaf: effective memory 1 / (1 - lambda_i) in ticks, trace(P_i), lambda_i, last
        innovation, update count, last validity; plus the counters."""
        tr = np.einsum("mii->m", self.P_)
        out = {"counters": dict(self.counters_), "outputs": {}}
        for k, name in enumerate(self.outputs):
            leaves = []
            for i in range(self._leaf_slices[k].start, self._leaf_slices[k].stop):
                lam = float(self.lambda_[i])
                leaves.append({"effective_memory": math.inf if lam >= 1.0 else 1.0 / (1.0 - lam),
                               "trace_P": float(tr[i]), "trace_bound": float(self.trace_max_[i]),
                               "lambda": lam, "last_innovation": float(self.innovation_[i]),
                               "updates": int(self.n_updates_[i]), "validity": float(self.validity_[i])})
            out["outputs"][name] = leaves
        return out

    def to_identifier(self) -> VehicleIdentifier:
        """A :class:`VehicleIdentifier` with the current (adapted) local models, e.g. to save as a new model."""
        ident = VehicleIdentifier.from_dict(self.identifier.to_dict())
        for name in self.outputs:
            ident.networks_[name].theta = self.network_parameters(name)
            ident.networks_[name].compile()
        return ident

    # ------------------------------------------------------------------ persistence
    def get_params(self) -> dict:
        return {"forgetting": self.forgetting, "activity_threshold": self.activity_threshold,
                "trace_factor": self.trace_factor, "error": self.error, "seed_ridge": self.seed_ridge,
                "extrapolation_margin": self.extrapolation_margin, "min_excitation": self.min_excitation,
                "learn": self.learn}

    def clone(self) -> "OnlineIdentifier":
        """A fresh learner with the same hyperparameters, started from the offline fit."""
        return OnlineIdentifier(self.identifier, **self.get_params())

    def to_dict(self) -> dict:
        def arr(a):
            a = np.asarray(a, dtype=float)
            return [None if not math.isfinite(v) else v for v in a.ravel().tolist()]
        return {"format": FORMAT, "version": VERSION, "params": self.get_params(),
                "identifier": self.identifier.to_dict(),
                "state": {"theta": arr(self.theta_), "P": arr(self.P_), "trace_max": arr(self.trace_max_),
                          "lambda": arr(self.lambda_), "innovation": arr(self.innovation_),
                          "n_updates": self.n_updates_.tolist(), "validity": arr(self.validity_),
                          "history": arr(self.history_), "history_ok": self.history_ok_.ravel().tolist(),
                          "last_valid": arr(self.last_valid_),
                          "last_estimate": arr(self.last_estimate_), "filled": self.filled_,
                          "input_mean": arr(self.input_mean_), "input_var": arr(self.input_var_),
                          "input_seen": self.input_seen_,
                          "counters": dict(self.counters_)}}

    @classmethod
    def from_dict(cls, d: dict, source: str = "<dict>") -> "OnlineIdentifier":
        try:
            ident = VehicleIdentifier.from_dict(d["identifier"], source=source)
            obj = cls(ident, **d["params"])
            st = d["state"]

            def arr(key, shape, dtype=float):
                vals = [math.nan if v is None else v for v in st[key]]
                a = np.asarray(vals, dtype=dtype)
                if a.size != int(np.prod(shape)):
                    raise ValueError(f"state {key!r} has {a.size} values, expected {int(np.prod(shape))}")
                return a.reshape(shape)
            m, q = obj._n_leaves, obj._q_max
            obj.theta_ = arr("theta", (m, q))
            obj.P_ = arr("P", (m, q, q))
            obj.trace_max_ = arr("trace_max", (m,))
            obj.lambda_ = arr("lambda", (m,))
            obj.innovation_ = arr("innovation", (m,))
            obj.n_updates_ = arr("n_updates", (m,), np.int64)
            obj.validity_ = arr("validity", (m,))
            obj.history_ = arr("history", obj.history_.shape)
            obj.history_ok_ = arr("history_ok", obj.history_ok_.shape, bool)
            obj.last_valid_ = arr("last_valid", (len(SIGNALS),))
            obj.last_estimate_ = arr("last_estimate", (obj._n_nets,))
            obj.input_mean_ = arr("input_mean", obj.input_mean_.shape)
            obj.input_var_ = arr("input_var", obj.input_var_.shape)
            obj.input_seen_ = bool(st["input_seen"])
            obj.filled_ = int(st["filled"])
            obj.counters_ = {k: int(v) for k, v in st["counters"].items()}
        except ModelFileError:
            raise
        except (KeyError, TypeError, ValueError, ConfigurationError) as err:
            raise ModelFileError(f"{source}: corrupt online state: {type(err).__name__}: {err}") from err
        finite = [k for k, a in (("theta", obj.theta_), ("P", obj.P_), ("history", obj.history_),
                                 ("input_var", obj.input_var_))
                  if not np.all(np.isfinite(a))]
        if finite:
            raise ModelFileError(f"{source}: corrupt online state: non-finite values in {finite}")
        return obj

    def save(self, path) -> None:
        """Versioned JSON with parameters, covariances, counters and the lag history; written atomically."""
        dump_json_atomic(self.to_dict(), path)

    @classmethod
    def load(cls, path) -> "OnlineIdentifier":
        return cls.from_dict(load_json(path, FORMAT, (VERSION,)), source=str(path))
