"""Online identifier: the offline fit seeds the networks, then every 10 Hz tick updates each leaf's local model by
validity-weighted recursive least squares, so the model follows the car.

One tick (:meth:`OnlineIdentifier.step`), over the kernels it is built from:

1. the tick's inputs enter the lag history (:class:`~online_lmn.narx.LagBuffer`); a NaN, inf or missing input is
   replaced there by the signal's last valid value and marked, and every network that needs it holds its last
   estimate (``held``);
2. the three estimates are computed from the history *before* each output's own measurement of the tick is used
   (:class:`~online_lmn.stack.NetworkStack`: eqs. 1, 2, 7-13 of all networks at once; an output that another
   network reads at the same tick, ay for the yaw rate in the extended preset, enters as measured, or, when its
   sensor is out, as its estimate in a second pass) and held inside their plausibility envelope
   (:mod:`online_lmn.envelope`: saturated, flagged ``IMPLAUSIBLE``, not valid);
3. each network whose measured output is present and whose regressors are all real measurements learns, if its
   inputs are excited (:class:`~online_lmn.excitation.ExcitationMonitor`), by :func:`~online_lmn.rls.rls_step` on
   its leaves with validity >= ``activity_threshold``; an update that would make a leaf's autoregressive part
   unstable is projected back (:mod:`online_lmn.stability`), flagged ``PROJECTED`` and counted;
4. the measured outputs enter the history; a missing one is replaced by the network's own (saturated) estimate: a
   virtual sensor, exactly :meth:`VehicleIdentifier.predict(mode="virtual-sensor")
   <online_lmn.identifier.VehicleIdentifier.predict>` when the model is frozen.

State is O(1) per leaf: no growing histories.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from .exceptions import ConfigurationError, NotFittedError
from .excitation import ExcitationMonitor
from .flags import Flags, OutputEstimate
from .identifier import VehicleIdentifier
from .narx import LagBuffer
from .params import Hyperparameters
from .rls import rls_step, seed_covariance
from .regressors import evaluation_order, same_tick_outputs, signals_used
from .stability import is_stable, spectral_radius, stability_margins
from .stack import NetworkStack

__all__ = ["OnlineIdentifier", "OutputEstimate", "Flags"]

_F = {f.name: int(f) for f in Flags}
COUNTERS = ("ticks", "estimates", "warmup", "held", "virtual", "invalid_inputs", "missing_outputs", "updates",
            "leaf_updates", "rejected_updates", "unexcited", "implausible", "projected_updates")


def _as_float(v) -> float:
    try:
        return math.nan if v is None else float(v)
    except (TypeError, ValueError):
        return math.nan


class _Tick(NamedTuple):
    """What one tick computed before anything is stored."""

    values: np.ndarray  # the advanced lag history, row 0 this tick
    measured: np.ndarray
    bad_inputs: int
    z: np.ndarray | None = None  # None while warming up
    phi: np.ndarray | None = None
    x: np.ndarray | None = None
    f: np.ndarray | None = None
    y_hat: np.ndarray | None = None
    held: tuple = ()  # per network: an input regressor was substituted
    virtual: tuple = ()  # an output regressor is not a measurement
    extrapolating: tuple = ()  # a regressor lies outside the training range by more than the margin


class OnlineIdentifier(Hyperparameters):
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
        Relative ridge of the seed covariance (:func:`online_lmn.rls.seed_covariance`); it shapes the initial
        state, so it can only be changed (``set_params``) before the first update.
    extrapolation_margin : float
        A regressor further than this share of the training range outside it sets ``Flags.EXTRAPOLATION``.
    min_excitation : float
        Conditional updating: a network learns only while the exponentially weighted variance (memory
        1 / (1 - lambda)) of its input regressors (scaled to the training range) summed over them is at least
        this (default 1e-4: a standard deviation of 1 % of the training range).
    learn : bool
        False freezes the parameters (the networks only estimate: the offline model run tick by tick).

    Examples
    --------
    >>> import online_lmn
    >>> df = online_lmn.load_default_dataset()
    >>> ident = online_lmn.VehicleIdentifier("extended", training="one-step").fit(df.iloc[:1750])
    >>> online = online_lmn.OnlineIdentifier(ident)
    >>> est = online.step(df.iloc[1750].to_dict())   # the first ticks warm up the lag history
    >>> est["ay"].mode
    'warmup'
    >>> for _, row in df.iloc[1751:1760].iterrows():
    ...     est = online.step(row.to_dict())
    >>> est["ay"].mode, est["ay"].valid, bool(abs(est["ay"].value - df["ay"].iloc[1759]) < 0.2)
    ('one-step', True, True)
    """

    def __init__(self, identifier: VehicleIdentifier, *, forgetting: float = 0.995,
                 activity_threshold: float = 0.01, trace_factor: float = 100.0, error: str = "local",
                 seed_ridge: float = 1e-4, extrapolation_margin: float = 0.1, min_excitation: float = 1e-4,
                 learn: bool = True):
        self.identifier = identifier
        self.forgetting = forgetting
        self.activity_threshold = activity_threshold
        self.trace_factor = trace_factor
        self.error = error
        self.seed_ridge = seed_ridge
        self.extrapolation_margin = extrapolation_margin
        self.min_excitation = min_excitation
        self.learn = learn
        self.reset()

    # ------------------------------------------------------------------ hyperparameters and state
    def _check_params(self) -> None:
        if not isinstance(self.identifier, VehicleIdentifier):
            raise ConfigurationError(f"OnlineIdentifier learns the local models of a VehicleIdentifier (an LMN), "
                                     f"not of a {type(self.identifier).__name__}")
        if not hasattr(self.identifier, "networks_"):
            raise NotFittedError("OnlineIdentifier needs a fitted VehicleIdentifier: call fit(df) or load(path)")
        if not 0.0 < self.forgetting <= 1.0:
            raise ConfigurationError(f"forgetting must be in (0, 1], got {self.forgetting}")
        if self.error not in ("local", "global"):
            raise ConfigurationError(f"error must be 'local' or 'global', got {self.error!r}")
        if not 0.0 < self.activity_threshold < 1.0:
            raise ConfigurationError(f"activity_threshold must be in (0, 1), got {self.activity_threshold}")
        if not self.trace_factor >= 1.0:
            raise ConfigurationError(f"trace_factor must be >= 1, got {self.trace_factor}")
        if not self.seed_ridge >= 0.0:
            raise ConfigurationError(f"seed_ridge must be >= 0, got {self.seed_ridge}")

    def set_params(self, **params) -> "OnlineIdentifier":
        """Change hyperparameters; they act from the next tick. ``identifier`` and, after the first update,
        ``seed_ridge`` shape the learned state and cannot change: use :meth:`clone` (a fresh learner) instead."""
        frozen = {"identifier"} | ({"seed_ridge"} if self.n_updates_.any() else set())
        changed = sorted(k for k in frozen & set(params) if params[k] is not getattr(self, k)
                         and params[k] != getattr(self, k))
        if changed:
            raise ConfigurationError(f"{changed} shape the learned state and cannot change now; use clone()")
        old = self.get_params()
        super().set_params(**params)
        try:
            self._check_params()
        except ConfigurationError:
            super().set_params(**old)
            raise
        if "seed_ridge" in params:
            self._seed()
        return self

    def new_drive(self) -> None:
        """A new drive starts (ignition on, or a gap in the data): the lag history and the held values are
        forgotten, so no regressor reaches into the last drive; what was learned (parameters, covariances,
        counters) is kept. Until ``max_lag`` ticks have been seen again the estimates are warm-up ones."""
        self.lags_.clear()
        self.last_valid_ = np.zeros(len(self.signals))
        self.last_estimate_ = np.full(self.stack_.n_nets, np.nan)

    def reset(self) -> None:
        """Learned state back to the offline fit (parameters, covariances, history, counters)."""
        self._check_params()
        ident = self.identifier
        self.outputs = list(ident.networks_)
        self.max_lag = ident.max_lag_
        used = signals_used(ident.specs_)  # inputs first (read from each tick's sample), then the modelled outputs
        self.signals = tuple(s for s in used if s not in ident.networks_) + tuple(self.outputs)
        self.lags_ = LagBuffer(self.signals, self.max_lag)
        self.stack_ = NetworkStack(ident.networks_, ident.specs_, self.lags_)
        st = self.stack_
        self.n_inputs_ = len(self.signals) - len(self.outputs)
        self.output_columns_ = [self.signals.index(o) for o in self.outputs]
        # outputs another network reads at the same tick (lag 0): measured before the estimates, or estimated
        # first (evaluation_order) when their sensor is out
        read_now = set().union(*(same_tick_outputs(ident.specs_[o]) for o in self.outputs)) & set(self.outputs)
        self._same_tick = [k for k, o in enumerate(self.outputs) if o in read_now]
        self._same_tick_cols = np.array([self.output_columns_[k] for k in self._same_tick], dtype=np.intp)
        depth, order = {}, evaluation_order(ident.specs_)
        for o in order:
            depth[o] = 1 + max((depth[d] for d in same_tick_outputs(ident.specs_[o]) if d in depth), default=-1)
        self._same_tick_passes = max(depth.values(), default=0)
        bounds = ident.bounds_
        self.bounds_ = [bounds.get(o, (-math.inf, math.inf)) for o in self.outputs]
        margins = stability_margins(getattr(ident, "stability_margin", None), self.outputs)
        self.rho_max_ = np.array([1.0 - margins[o] for o in self.outputs])[st.leaf_net]
        self._noise_var = np.array([ident.noise_var_.get(o, 1.0) for o in self.outputs])
        self._r_leaf = self._noise_var[st.leaf_net]
        self._input_terms = np.flatnonzero(~st.term_is_output)
        self.excitation_ = ExcitationMonitor(st.term_onehot[:, self._input_terms])
        m = st.n_leaves
        self.theta_ = np.zeros((m, st.q))
        for k, o in enumerate(self.outputs):
            self.theta_[st.leaf_slices[k]] = st.to_stacked(k, ident.networks_[o].theta)
        self.lambda_ = np.ones(m)  # last forgetting factor applied per leaf
        self.innovation_ = np.full(m, np.nan)  # last error used per leaf
        self.n_updates_ = np.zeros(m, dtype=np.int64)
        self.validity_ = np.zeros(m)  # validities of the last estimated tick
        self.last_valid_ = np.zeros(len(self.signals))
        self.last_estimate_ = np.full(st.n_nets, np.nan)
        self.counters_ = dict.fromkeys(COUNTERS, 0)
        self._seed()

    def _seed(self) -> None:
        """P_i = sigma^2 (R' D_i R + rho I)^-1 of the offline fit (a vague prior without information matrices)."""
        ident, st = self.identifier, self.stack_
        self.P_ = np.zeros((st.n_leaves, st.q, st.q))
        for k, o in enumerate(self.outputs):
            net = ident.networks_[o]
            qn = net.n_features + 1
            info = getattr(ident, "leaf_information_", {}).get(o)
            seed = np.stack([seed_covariance(info[i], self._noise_var[k], self.seed_ridge) if info is not None
                             else np.eye(qn) * self._noise_var[k] * 1e3 for i in range(net.n_leaves)])
            self.P_[st.leaf_slices[k]] = st.covariance_to_stacked(k, seed)
        self.seed_trace_ = np.einsum("mii->m", self.P_)

    @property
    def trace_max_(self) -> np.ndarray:
        """The trace bound of every leaf's P: ``trace_factor`` times its seed's trace."""
        return self.trace_factor * self.seed_trace_

    # ------------------------------------------------------------------ the tick
    def _prepare(self, sample, outputs=None) -> _Tick:
        """Compute the tick's history and estimates without changing any state (``outputs``: where the tick's
        measured outputs are, for the ones other networks read at the same tick; default ``sample``)."""
        values, measured = self.lags_.advanced()
        if self._same_tick:
            got = outputs if outputs is not None else sample
            for k, col in zip(self._same_tick, self._same_tick_cols):
                v = _as_float(got.get(self.outputs[k]))
                if math.isfinite(v):
                    values[0, col], measured[0, col] = v, True
        bad = 0
        for j in range(self.n_inputs_):
            v = _as_float(sample.get(self.signals[j]))
            if math.isfinite(v):
                values[0, j], measured[0, j] = v, True
            else:
                values[0, j] = self.last_valid_[j]
                bad += 1
        if not self.lags_.full:
            return _Tick(values, measured, bad)
        st = self.stack_
        if bad == 0 and measured[1:].all() and measured[0, self._same_tick_cols].all():  # the common case
            z = st.regressors(values.ravel())
            stand_in = None
        else:
            z, stand_in = st.scaled(values.ravel(), measured.ravel())
        phi, x, f, y_hat = st.forward(z, self.theta_)
        if stand_in is not None and not measured[0, self._same_tick_cols].all():
            # a same-tick output is missing: its estimate stands in, network by network in evaluation order
            for _ in range(self._same_tick_passes):
                for k, col in zip(self._same_tick, self._same_tick_cols):
                    if not measured[0, col]:
                        lo, hi = self.bounds_[k]
                        v = float(y_hat[k])
                        values[0, col] = min(max(v, lo), hi) if v == v else values[0, col]
                z, stand_in = st.scaled(values.ravel(), measured.ravel())
                phi, x, f, y_hat = st.forward(z, self.theta_)
        m = self.extrapolation_margin
        if stand_in is None and z.min() >= -m and z.max() <= 1 + m:
            none = (False,) * st.n_nets
            return _Tick(values, measured, bad, z, phi, x, f, y_hat, none, none, none)
        if stand_in is None:
            stand_in = np.zeros(st.positions.shape, dtype=bool)
        held_t = (stand_in & ~st.factor_is_output & (st.powers != 0)).any(axis=1)
        virtual_t = (stand_in & st.factor_is_output).any(axis=1)
        per_term = np.stack((held_t, virtual_t, (z < -m) | (z > 1 + m)))
        held, virtual, extra = (tuple(r) for r in (per_term.astype(float) @ st.term_onehot.T > 0))
        return _Tick(values, measured, bad, z, phi, x, f, y_hat, held, virtual, extra)

    def _commit(self, tick: _Tick, measured: list) -> dict:
        """Learn from the tick's measured outputs, store the history, return the estimates."""
        c = self.counters_
        c["ticks"] += 1
        c["invalid_inputs"] += tick.bad_inputs
        meas_ok = [math.isfinite(v) for v in measured]
        c["missing_outputs"] += meas_ok.count(False)
        result, values = {}, [math.nan] * len(self.outputs)
        if tick.z is None:
            c["warmup"] += 1
            for k, name in enumerate(self.outputs):
                result[name] = OutputEstimate(math.nan, "warmup", _F["WARMUP"] | _F["NOT_UPDATED"]
                                              | (0 if meas_ok[k] else _F["OUTPUT_MISSING"]), math.nan)
        else:
            result, values = self._estimate_and_learn(tick, measured, meas_ok)
        for k, col in enumerate(self.output_columns_):  # measurements (or the virtual sensor's estimates) enter
            ok = meas_ok[k]
            tick.values[0, col] = measured[k] if ok else values[k] if math.isfinite(values[k]) else tick.values[1, col]
            tick.measured[0, col] = ok
        row_ok = tick.measured[0]
        self.last_valid_ = np.where(row_ok, tick.values[0], self.last_valid_)
        self.lags_.store(tick.values, tick.measured)
        return result

    def _estimate_and_learn(self, tick: _Tick, measured: list, meas_ok: list):
        c = self.counters_
        last = self.last_estimate_.tolist()
        y_hat = tick.y_hat.tolist()
        raw = [last[k] if tick.held[k] else y_hat[k] for k in range(len(self.outputs))]
        values, implausible = [], []
        for v, (lo, hi) in zip(raw, self.bounds_):  # the envelope: saturated, flagged, never valid
            s = min(max(v, lo), hi) if v == v else v
            values.append(s)
            implausible.append(s != v and v == v)
        if tick.bad_inputs == 0:
            self.excitation_.update(tick.z[self._input_terms], self.forgetting)
        excited = self.excitation_.excited(self.min_excitation)
        c["unexcited"] += excited.count(False)
        update = [self.learn and not tick.held[k] and not tick.virtual[k] and meas_ok[k] and excited[k]
                  for k in range(len(self.outputs))]
        rejected = projected = (False,) * len(self.outputs)
        if any(update):
            rejected, projected = self._learn(tick, measured, update)
        self.validity_ = tick.phi
        c["estimates"] += 1
        c["implausible"] += implausible.count(True)
        result = {}
        for k, name in enumerate(self.outputs):
            fl = ((_F["INPUT_INVALID"] if tick.held[k] else 0) | (0 if meas_ok[k] else _F["OUTPUT_MISSING"])
                  | (_F["VIRTUAL"] if tick.virtual[k] else 0) | (_F["EXTRAPOLATION"] if tick.extrapolating[k] else 0)
                  | (_F["NOT_UPDATED"] if rejected[k] or not update[k] else 0) | (_F["REJECTED"] if rejected[k] else 0)
                  | (0 if excited[k] else _F["NOT_EXCITED"]) | (_F["IMPLAUSIBLE"] if implausible[k] else 0)
                  | (_F["PROJECTED"] if projected[k] else 0))
            if tick.held[k]:
                mode = "held"
                c["held"] += 1
            elif tick.virtual[k] or not meas_ok[k]:
                mode = "virtual-sensor"
                c["virtual"] += 1
            else:
                mode = "one-step"
            innovation = measured[k] - values[k] if meas_ok[k] else math.nan
            result[name] = OutputEstimate(values[k], mode, fl, innovation)
        self.last_estimate_ = np.array([v if math.isfinite(v) else lv for v, lv in zip(values, last)])
        return result, values

    def _learn(self, tick: _Tick, measured: list, update: list):
        """RLS on the active leaves of the networks in ``update``; returns per network whether its update was
        rejected (non-finite) and whether a leaf had to be projected back to stability.

        Every leaf goes through :func:`~online_lmn.rls.rls_step` (a fixed handful of vector operations, whatever
        is active) and the inactive ones keep their parameters and covariances: cheaper than gathering and
        scattering the active ones, and the same arithmetic for each leaf."""
        st = self.stack_
        n = st.n_nets
        active = tick.phi >= self.activity_threshold
        if not all(update):
            active &= np.asarray(update)[st.leaf_net]
        if not active.any():
            return (False,) * n, (False,) * n
        f = tick.f
        y = np.where(active, np.asarray(measured)[st.leaf_net], f)  # inactive leaves: no error
        lam = 1.0 - (1.0 - self.forgetting) * (tick.phi * active)  # leaf_forgetting; 1 for inactive leaves
        phi = np.where(active, tick.phi, 1.0)
        prediction = f if self.error == "local" else tick.y_hat[st.leaf_net]
        theta, p, e, ok = rls_step(self.theta_, self.P_, tick.x, y, phi, lam, self._r_leaf,
                                   self.seed_trace_ * self.trace_factor, prediction)
        rejected = np.zeros(n, dtype=bool)
        keep = active
        if not ok.all():  # (inactive leaves have no error, so they are always ok)
            bad = active & ~ok
            rejected[np.unique(st.leaf_net[bad])] = True  # one bad leaf discards its network's whole update
            self.counters_["rejected_updates"] += int(bad.sum())
            keep = active & ~rejected[st.leaf_net]
        projected = np.zeros(n, dtype=bool)
        if st.order:  # the updated leaves' AR parts: rarely unstable, then projected back
            a = st.ar_coefficients(theta)
            unstable = keep & ~is_stable(a, self.rho_max_)
            if unstable.any():
                for leaf in np.flatnonzero(unstable):
                    theta[leaf] = self._project(theta[leaf], p[leaf], leaf, a[leaf])
                    projected[st.leaf_net[leaf]] = True
                self.counters_["projected_updates"] += int(unstable.sum())
        np.copyto(self.theta_, theta, where=keep[:, None])
        np.copyto(self.P_, p, where=keep[:, None, None])
        np.copyto(self.lambda_, lam, where=keep)
        np.copyto(self.innovation_, e, where=keep)
        self.n_updates_ += keep
        self.counters_["updates"] += sum(u and not r for u, r in zip(update, rejected.tolist()))
        self.counters_["leaf_updates"] += int(np.count_nonzero(keep))
        return tuple(rejected.tolist()), tuple(projected.tolist())

    def _project(self, theta: np.ndarray, p: np.ndarray, leaf: int, a: np.ndarray) -> np.ndarray:
        """A leaf's parameters with every pole of its AR part scaled by one factor onto the stable disc
        (``a_l -> a_l c^l``, which keeps absent lags absent) and the other parameters moved to their conditional
        mean given the new AR part under the RLS posterior N(theta, P): correlated parameters compensate (as
        :func:`online_lmn.stability.stable_wls` re-estimates them offline) instead of keeping values that only
        fitted the unstable AR part. P is kept: the data may still move the AR part inside the disc."""
        cols, rest, present = self.stack_.ar_split[leaf]
        c = float(self.rho_max_[leaf]) * (1.0 - 1e-6) / float(spectral_radius(a[None, :])[0])
        target = (a * c ** np.arange(1, a.size + 1))[present] * self.stack_.ar_scale[leaf][present]
        shift = target - theta[cols]
        p_aa = p[cols][:, cols]
        if len(cols) == 2:  # the presets: a 2 x 2 solve in closed form
            det = p_aa[0, 0] * p_aa[1, 1] - p_aa[0, 1] * p_aa[1, 0]
            w = np.array([p_aa[1, 1] * shift[0] - p_aa[0, 1] * shift[1],
                          p_aa[0, 0] * shift[1] - p_aa[1, 0] * shift[0]]) / det
        else:
            w = np.linalg.solve(p_aa, shift)
        out = theta.copy()
        out[rest] += p[rest][:, cols] @ w
        out[cols] = target
        return out

    def _measured(self, sample) -> list:
        return [_as_float(sample.get(o)) for o in self.outputs]

    def step(self, sample) -> dict[str, OutputEstimate]:
        """One 10 Hz tick: estimate the outputs from the history and the tick's inputs (an output another network
        reads at the same tick: its measurement, else its estimate), then learn from the tick's measured outputs
        (any of ``vx``, ``ay``, ``yaw_rate`` in ``sample``; missing or NaN: virtual sensor)."""
        return self._commit(self._prepare(sample), self._measured(sample))

    def predict_one(self, x) -> dict[str, float]:
        """Estimates for a tick with inputs ``x`` (mapping of the input signals; any measured output in it is
        used where another network reads it at the same tick); no state changes."""
        tick = self._prepare(x)
        if tick.z is None:
            return {o: math.nan for o in self.outputs}
        vals = np.where(tick.held, self.last_estimate_, tick.y_hat)
        return {o: float(min(max(v, lo), hi)) for o, v, (lo, hi) in zip(self.outputs, vals, self.bounds_)}

    def learn_one(self, x, y) -> None:
        """Advance one tick with inputs ``x`` and measured outputs ``y`` (mappings), updating the leaves."""
        self._commit(self._prepare(x, y), self._measured(y))

    def run(self, df, progress=None):
        """Prequential run over a drive (:func:`online_lmn.studies.prequential`)."""
        from .studies import prequential
        return prequential(self, df, progress)

    # ------------------------------------------------------------------ introspection
    @property
    def noise_var(self) -> dict:
        """Measurement-noise variance r of each output (the offline fit's one-step residual variance)."""
        return {o: float(v) for o, v in zip(self.outputs, self._noise_var)}

    def _leaves(self, output: str) -> tuple[slice, int]:
        k = self.outputs.index(output)
        return self.stack_.leaf_slices[k], k

    def network_parameters(self, output: str) -> np.ndarray:
        """Current local model parameters of one output's network (M, p + 1), scaled coordinates, natural order."""
        sl, k = self._leaves(output)
        return self.stack_.from_stacked(k, self.theta_[sl])

    def covariances(self, output: str) -> np.ndarray:
        """Current covariances of one output's leaves (M, p + 1, p + 1), natural order."""
        sl, k = self._leaves(output)
        return self.stack_.covariance_from_stacked(k, self.P_[sl])

    def diagnostics(self) -> dict:
        """Per output and leaf: effective memory 1 / (1 - lambda_i) in ticks, trace(P_i), lambda_i, last
        innovation, update count, last validity; plus the counters."""
        tr = np.einsum("mii->m", self.P_)
        out = {"counters": dict(self.counters_), "outputs": {}}
        for o in self.outputs:
            sl, _ = self._leaves(o)
            out["outputs"][o] = [{"effective_memory": math.inf if self.lambda_[i] >= 1.0
                                  else 1.0 / (1.0 - float(self.lambda_[i])),
                                  "trace_P": float(tr[i]), "trace_bound": float(self.trace_max_[i]),
                                  "lambda": float(self.lambda_[i]), "last_innovation": float(self.innovation_[i]),
                                  "updates": int(self.n_updates_[i]), "validity": float(self.validity_[i])}
                                 for i in range(sl.start, sl.stop)]
        return out

    def to_identifier(self) -> VehicleIdentifier:
        """A :class:`VehicleIdentifier` with the current (adapted) local models, e.g. to save as a new model."""
        ident = VehicleIdentifier.from_dict(self.identifier.to_dict())
        for o in self.outputs:
            ident.networks_[o] = ident.networks_[o].with_theta(self.network_parameters(o))
        return ident

    # ------------------------------------------------------------------ persistence
    def to_dict(self) -> dict:
        """The learned state as plain data (:func:`online_lmn.persistence.online_state_to_dict`)."""
        from .persistence import online_state_to_dict
        return online_state_to_dict(self)

    @classmethod
    def from_dict(cls, d: dict, identifier: VehicleIdentifier | None = None,
                  source: str = "<dict>") -> "OnlineIdentifier":
        from .persistence import online_state_from_dict
        return online_state_from_dict(cls, d, identifier, source)

    def save(self, path) -> None:
        """The learned state as versioned JSON, atomically, with the model's fingerprint (not the model)."""
        from .persistence import dump_online_state
        dump_online_state(self, path)

    @classmethod
    def load(cls, path, identifier: VehicleIdentifier | None = None) -> "OnlineIdentifier":
        """Resume from a state file; ``identifier`` must be the model it was learned on (its fingerprint is
        checked). Files of version 1, which embed their model, need none."""
        from .persistence import load_online_state
        return load_online_state(cls, path, identifier)
