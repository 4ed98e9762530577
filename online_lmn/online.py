"""Online identifier: the offline fit seeds the networks, then every 10 Hz tick updates each leaf's local model by
validity-weighted recursive least squares, so the model follows the car.

One tick (:meth:`OnlineIdentifier.step`), over the kernels it is built from:

1. (:class:`~online_lmn.tick.TickEstimator`, steps 1-2) the tick's inputs enter the lag history
   (:class:`~online_lmn.narx.LagBuffer`); a NaN, inf or missing input is replaced there by the signal's last valid
   value and marked, and every network that needs it holds its last estimate (``held``);
2. the three estimates are computed from the history *before* each output's own measurement of the tick is used
   (:class:`~online_lmn.stack.NetworkStack`: eqs. 1, 2, 7-13 of all networks at once; an output that another
   network reads at the same tick, ay for the yaw rate in the extended preset, enters as measured, or, when its
   sensor is out, as its estimate in a second pass; the yaw rate, which ay reads but which is estimated after it,
   as its previous value) and held inside their plausibility envelope
   (:mod:`online_lmn.envelope`: saturated, flagged ``IMPLAUSIBLE``, not valid);
3. each network whose measured output is present and whose regressors are all real measurements learns, if its
   inputs are excited (:class:`~online_lmn.excitation.ExcitationMonitor`), by :func:`~online_lmn.rls.rls_step` on
   its leaves with validity >= ``activity_threshold`` (:class:`~online_lmn.leaves.LeafEstimators`, which hold
   every leaf's parameters and covariance); an update that would make a leaf's autoregressive part unstable is
   projected back (:func:`~online_lmn.stability.project_posterior`), flagged ``PROJECTED`` and counted. A network
   learns on the history's regressors (``training="one-step"``, equation error), on its parallel model's, its
   own-output lags its own earlier estimates (``"simulation"``, :class:`~online_lmn.parallel.ParallelModel`: output
   error), or it keeps a parameter set learned each way and estimates one step ahead with the first, as a virtual
   sensor with the second (``"both"``; by default the yaw rate's network, the others one step ahead). Before it
   learns, a network whose one-step errors in mild driving say that the car or road has changed
   (:class:`~online_lmn.change.ChangeDetector`) has its one-step leaves' covariances scaled up by
   ``reset_factor`` (covariance resetting), flagged ``RESET`` and counted, so that it re-learns in seconds;
4. (:meth:`TickEstimator.store <online_lmn.tick.TickEstimator.store>`) the measured outputs enter the history; a
   missing one is replaced by the network's own (saturated) estimate: a virtual sensor, exactly
   :meth:`VehicleIdentifier.predict(mode="virtual-sensor") <online_lmn.identifier.VehicleIdentifier.predict>` when
   the model is frozen.

State is O(1) per leaf: no growing histories.
"""

from __future__ import annotations

import math

import numpy as np

from .change import ChangeDetector
from .envelope import EXTRAPOLATION_MARGIN
from .exceptions import ConfigurationError, DataValidationError, NotFittedError
from .excitation import ExcitationMonitor
from .flags import WARMUP_FLAGS, Flags, OutputEstimate, mode_and_flags
from .identifier import VehicleIdentifier
from .leaves import LeafEstimators
from .narx import LagBuffer
from .parallel import ParallelModel, free_run_outputs, learning_modes
from .params import Hyperparameters, Interval, Options
from .persistence import OnlineStateFile
from .regressors import signals_used
from .schema import SAMPLE_PERIOD
from .stability import stability_margins
from .stack import NetworkStack
from .tick import Tick, TickEstimator, as_float

__all__ = ["OnlineIdentifier", "OutputEstimate", "Flags"]

COUNTERS = ("ticks", "estimates", "warmup", "held", "virtual", "invalid_inputs", "missing_outputs", "updates",
            "leaf_updates", "rejected_updates", "unexcited", "implausible", "projected_updates", "covariance_resets",
            "gaps")
_MISSING = int(Flags.OUTPUT_MISSING)


class OnlineIdentifier(OnlineStateFile, Hyperparameters):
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
    error : {"auto", "local", "global"}
        The error that drives leaf i: ``"local"``, ``y - f_i(x)``, makes each leaf a self-contained weighted
        least-squares estimator (Nelles' local estimation, the online counterpart of the offline WLS of eq. 4),
        robust and free of interaction between leaves; ``"global"``, ``y - y_hat``, fits the blended output, which
        can interpolate better between leaves but couples their updates. ``"auto"`` (the default): each network's
        as the offline fit estimated its leaves (the training report's ``estimation``, ``VehicleIdentifier(
        estimation=...)``): global for a network estimated globally (vx's, where its hold-out said so), local for
        the others and for a model file written before global estimation. Local updates would pull a globally
        estimated network's leaves back towards their local fits: on development seeds 1216-1220 (50 drives, the
        protocol of ``bench/online_virtual_sensor.py``) the learner's vx virtual sensor was 0.87x the code's before
        global estimation with the error so; on the check drives 0.97x, and 1.04x with local updates.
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
    training : {"auto", "one-step", "simulation", "both"} or dict
        What each network's RLS fits (:mod:`online_lmn.parallel`), for all networks or per output (a mapping
        output -> mode; an output it does not name: ``"one-step"``).

        - ``"one-step"`` (equation error): the one-step prediction, its own-output lags the measured ones;
        - ``"simulation"`` (output error): its virtual sensor, its own-output lags its own earlier estimates since
          the drive began, the other outputs measured: the criterion of the offline training for free run, which
          equation error pulls back toward the one-step fit. Estimates are computed as with ``"one-step"`` (one
          step ahead where the sensor works, the virtual sensor where it is out); only what is learned differs,
          and so which of the two gets better;
        - ``"both"``: two parameter sets, one learned each way; the one-step estimate uses the first, the virtual
          sensor (any tick the network's sensor is missing) the second, so each is learned for what it is used for;
          one more update per tick;
        - ``"auto"`` (the default, :data:`online_lmn.parallel.AUTO`): ``"both"`` for the yaw rate, ``"one-step"``
          for the others.

        Measured on drives nobody tuned on (README, "Online"): the yaw rate's virtual sensor 0.95x the one-step
        learner's, learned for free run, which costs 1.09x one step ahead with ``"simulation"`` and nothing with
        ``"both"``; ay's virtual sensor, learned so, no better; vx's worse (1.87x).
    reset_factor : float
        Covariance resetting on a detected change of the car or road (:mod:`online_lmn.change`): the one-step
        leaves of a network whose alarm fires have their covariances multiplied by it, at most up to the trace
        bound; 1 turns resetting off (the detector still runs, and its alarm is reported in ``diagnostics()`` and
        on the bus). What a network learns for free run (its set with ``"simulation"``, its
        free-run set with ``"both"``) is not reset: resetting it cost the yaw rate's virtual sensor on development
        drives.
    change_threshold : float
        The alarm fires when a network's mean-square one-step error in mild driving (|ay| below half its training
        range's largest over the last second; memory 10 such ticks) exceeds this many times its training residual
        variance; it holds until the ratio falls below 1.5.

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

    _parameter_constraints = {"forgetting": Interval(0.0, 1.0, "right"), "error": Options(("auto", "local", "global")),
                              "activity_threshold": Interval(0.0, 1.0, "neither"), "trace_factor": Interval(1.0),
                              "seed_ridge": Interval(0.0), "extrapolation_margin": Interval(0.0),
                              "min_excitation": Interval(0.0), "learn": Options((True, False)),
                              "reset_factor": Interval(1.0), "change_threshold": Interval(1.5, None, "neither")}

    def __init__(self, identifier: VehicleIdentifier, *, forgetting: float = 0.995,
                 activity_threshold: float = 0.01, trace_factor: float = 100.0, error: str = "auto",
                 seed_ridge: float = 1e-4, extrapolation_margin: float = EXTRAPOLATION_MARGIN,
                 min_excitation: float = 1e-4,
                 learn: bool = True, training: str | dict = "auto", reset_factor: float = 10.0,
                 change_threshold: float = 4.0):
        self.identifier = identifier
        self.forgetting = forgetting
        self.activity_threshold = activity_threshold
        self.trace_factor = trace_factor
        self.error = error
        self.seed_ridge = seed_ridge
        self.extrapolation_margin = extrapolation_margin
        self.min_excitation = min_excitation
        self.learn = learn
        self.training = training
        self.reset_factor = reset_factor
        self.change_threshold = change_threshold
        self.reset()

    # ------------------------------------------------------------------ hyperparameters and state
    def _validate_params(self) -> None:
        if not isinstance(self.identifier, VehicleIdentifier):
            raise ConfigurationError(f"OnlineIdentifier learns the local models of a VehicleIdentifier (an LMN), "
                                     f"not of a {type(self.identifier).__name__}")
        if not hasattr(self.identifier, "networks_"):
            raise NotFittedError("OnlineIdentifier needs a fitted VehicleIdentifier: call fit(df) or load(path)")
        super()._validate_params()
        free_run_outputs(self.training, list(self.identifier.networks_))

    def set_params(self, **params) -> "OnlineIdentifier":
        """Change hyperparameters; they act from the next tick. ``identifier`` and, after the first update,
        ``seed_ridge`` shape the learned state and cannot change: use :meth:`clone` (a fresh learner) instead."""
        frozen = {"identifier"} | ({"seed_ridge"} if self.leaves_.n_updates_.any() else set())
        changed = sorted(k for k in frozen & set(params) if params[k] is not getattr(self, k)
                         and params[k] != getattr(self, k))
        if changed:
            raise ConfigurationError(f"{changed} shape the learned state and cannot change now; use clone()")
        old = self.get_params()
        super().set_params(**params)
        try:
            self._validate_params()
        except ConfigurationError:
            super().set_params(**old)
            raise
        if "seed_ridge" in params:
            self.leaves_ = self._seeded_leaves()
            self.free_run_leaves_ = None
        if "training" in params or "learn" in params:  # a parallel run not advanced meanwhile begins again
            self.parallel_ = self._parallel_model()
        if "change_threshold" in params:
            self.change_.threshold = float(self.change_threshold)
        self._learning_sets(old["training"] if "training" in params else self.training)
        return self

    def __reduce__(self):
        """Copied (``copy.copy``, ``copy.deepcopy``) and pickled through the state's plain data (:meth:`to_dict`)
        with the model (a deep copy copies it too). Some of a learner's arrays are views of others (a correction's
        two rows of its buffer), which copying or pickling the arrays themselves would part: the copy would then go on
        from a state that is not this one's (its virtual sensors of vx and the yaw rate, corrected by ay, drifted
        from this learner's by up to 0.015 m/s and 0.0015 rad/s over the default test part), and a shallow copy
        would share this one's arrays. A copy is a learner of its own, as a save and a load give."""
        return _from_state, (type(self), self.to_dict(), self.identifier)

    def new_drive(self) -> None:
        """A new drive starts (ignition on, or a gap in the data): the lag history and the held values are
        forgotten, so no regressor reaches into the last drive; what was learned (parameters, covariances,
        counters) is kept. Until ``max_lag`` ticks have been seen again the estimates are warm-up ones."""
        self.lags_.clear()
        self.last_valid_ = np.zeros(len(self.signals))
        self.last_estimate_ = np.full(len(self.outputs), np.nan)
        self.correction_var_ = [0.0] * len(self.outputs)  # per network: its correction's error variance
        self.parallel_.reset()
        self.change_.new_drive()
        self.last_t_ = None  # the time of the last sample that carried one (_follow)

    def reset(self) -> None:
        """Learned state back to the offline fit (parameters, covariances, history, counters, the change
        detector's evidence)."""
        self._validate_params()
        ident = self.identifier
        self.outputs = list(ident.networks_)
        self.max_lag = ident.max_lag_
        used = signals_used(ident.specs_)  # inputs first (read from each tick's sample), then the modelled outputs
        self.signals = tuple(s for s in used if s not in ident.networks_) + tuple(self.outputs)
        self.lags_ = LagBuffer(self.signals, self.max_lag)
        self.stack_ = NetworkStack(ident.networks_, ident.specs_, self.lags_)
        self.bounds_ = [ident.bounds_.get(o, (-math.inf, math.inf)) for o in self.outputs]
        self.ticks_ = TickEstimator(ident.specs_, self.outputs, self.signals, self.lags_, self.stack_, self.bounds_,
                                    ident.kinematic_bands_, ident.corrections_)
        self.excitation_ = ExcitationMonitor(self.stack_.term_onehot[:, self.ticks_.input_terms])
        self.change_ = self._change_detector()
        self.parallel_ = self._parallel_model()
        self.leaves_ = self._seeded_leaves()
        self._global_error = (self.error, self._globally_learned())
        self.free_run_leaves_ = None
        self._learning_sets()
        self.validity_ = np.zeros(self.stack_.n_leaves)  # validities of the last estimated tick
        self.counters_ = dict.fromkeys(COUNTERS, 0)
        self.new_drive()

    def _change_detector(self) -> ChangeDetector:
        """The detector of each network's change (:mod:`online_lmn.change`), mild driving judged by ay's training
        range (without an ay network or its range, nothing is mild and nothing fires)."""
        ident = self.identifier
        low, high = getattr(ident, "output_range_", {}).get("ay", (math.nan, math.nan))
        self._lateral = self.outputs.index("ay") if "ay" in self.outputs else None
        limit = max(abs(low), abs(high)) if self._lateral is not None else math.nan
        return ChangeDetector([ident.noise_var_.get(o, 1.0) for o in self.outputs], limit, self.change_threshold)

    def _parallel_model(self) -> ParallelModel:
        ident = self.identifier
        return ParallelModel(ident.specs_, self.outputs, self.signals, self.stack_, self.max_lag,
                             free_run_outputs(self.training, self.outputs))

    def _learning_sets(self, before=None) -> None:
        """The networks' modes (:func:`~online_lmn.parallel.learning_modes`) and the free-run parameter set of those
        learned both ways (``free_run_leaves_``, None if there are none). A network that comes to learn both ways
        (from ``before``, the training until now) starts its free-run set from its parameters as they stand; one that
        stops keeps the set its new mode learns: the free-run one for ``"simulation"``, else the one-step one."""
        modes = learning_modes(self.training, self.outputs)
        was = learning_modes(self.training if before is None else before, self.outputs)
        self.modes_ = [modes[o] for o in self.outputs]
        self.both_ = [k for k, m in enumerate(self.modes_) if m == "both"]
        free = self.free_run_leaves_
        if free is not None:
            for k, o in enumerate(self.outputs):
                if was[o] == "both" and modes[o] == "simulation":
                    self.leaves_.take(free, k)
        # what learns where (_learn_parallel): per network whether it learns by equation error, and the parameter sets
        # that learn on the parallel model, each with its networks (a set with none is left out)
        self._on_tick = tuple(m != "simulation" for m in self.modes_)
        simulation = tuple(m == "simulation" for m in self.modes_)
        self._on_parallel = [(self.leaves_, simulation, True)] if any(simulation) else []
        if not self.both_:
            self.free_run_leaves_ = None
            return
        if free is None:
            free = self.leaves_.copy()
        for k, o in enumerate(self.outputs):
            if modes[o] == "both" and (was[o] != "both" or self.free_run_leaves_ is None):
                free.take(self.leaves_, k)
        self.free_run_leaves_ = free
        self._on_parallel.append((free, tuple(m == "both" for m in self.modes_), False))
        # the parallel model reads no network it does not learn: with none learned by output error alone, it runs
        # on the free-run set as it stands (the rows of the other networks unused)
        self._free_run_only = "simulation" not in self.modes_

    def _with_free_run(self, networks) -> np.ndarray:
        """The one-step set's parameters with those of ``networks`` (learned both ways) from the free-run set."""
        theta, free, slices = self.leaves_.theta_.copy(), self.free_run_leaves_.theta_, self.stack_.leaf_slices
        for k in networks:
            theta[slices[k]] = free[slices[k]]
        return theta

    def _theta(self, measured: list) -> np.ndarray:
        """The leaves' parameters a tick estimates with: a network learned both ways uses its free-run set at a tick
        its sensor is missing from (NaN in ``measured``, the tick's measurements of the outputs: its virtual sensor),
        its one-step set otherwise."""
        if self.free_run_leaves_ is None:
            return self.leaves_.theta_
        out = [k for k in self.both_ if not math.isfinite(measured[k])]
        return self._with_free_run(out) if out else self.leaves_.theta_

    def _parallel_theta(self) -> np.ndarray:
        """The parameters the parallel model runs on: the free-run set of a network learned both ways."""
        if self.free_run_leaves_ is None:
            return self.leaves_.theta_
        return self.free_run_leaves_.theta_ if self._free_run_only else self._with_free_run(self.both_)

    def _globally_learned(self) -> np.ndarray | None:
        """Per leaf of the stack, whether the global error drives it (``error``): None where no leaf's does, else a
        mask of the leaves."""
        if self.error == "auto":
            report = getattr(self.identifier, "training_report_", {})
            nets = [(report.get(o) or {}).get("estimation") == "global" for o in self.outputs]
        else:
            nets = [self.error == "global"] * len(self.outputs)
        if not any(nets):
            return None
        return np.asarray(nets)[self.stack_.leaf_net]

    def _seeded_leaves(self) -> LeafEstimators:
        margins = stability_margins(getattr(self.identifier, "stability_margin", None), self.outputs)
        rho_max = np.array([1.0 - margins[o] for o in self.outputs])[self.stack_.leaf_net]
        noise = [self.identifier.noise_var_.get(o, 1.0) for o in self.outputs]
        return LeafEstimators.seeded(self.identifier, self.stack_, noise, self.seed_ridge, rho_max)

    # ------------------------------------------------------------------ the tick
    def _estimate(self, sample, measured: list) -> Tick:
        """The tick of inputs ``sample`` and the outputs' measurements ``measured`` (NaN where missing)."""
        return self.ticks_.estimate(sample, measured, self.last_valid_, self._theta(measured),
                                    self.extrapolation_margin)

    def _commit(self, tick: Tick, measured: list) -> dict:
        """Learn from the tick's measured outputs, store the history, return the estimates."""
        c = self.counters_
        c["ticks"] += 1
        c["invalid_inputs"] += tick.bad_inputs
        missing = [not math.isfinite(v) for v in measured]
        c["missing_outputs"] += missing.count(True)
        if tick.z is None:
            c["warmup"] += 1
            values = [math.nan] * len(self.outputs)
            result = {o: OutputEstimate(math.nan, "warmup", WARMUP_FLAGS | (_MISSING if missing[k] else 0), math.nan)
                      for k, o in enumerate(self.outputs)}
        else:
            result, values = self._estimate_and_learn(tick, measured, missing)  # values: what the history stores
        self.last_valid_ = self.ticks_.store(tick, measured, values, self.last_valid_)
        return result

    def _estimate_and_learn(self, tick: Tick, measured: list, missing: list):
        c, n = self.counters_, len(self.outputs)
        last = self.last_estimate_.tolist()
        values, implausible, state, self.correction_var_ = self.ticks_.bounded(tick, last, measured,
                                                                               self.correction_var_)
        excited = self.excitation_.observe(tick.z, self.ticks_.input_terms, tick.bad_inputs == 0, self.forgetting,
                                           self.min_excitation)
        update = [self.learn and not (tick.held[k] or tick.virtual[k] or missing[k]) and excited[k] for k in range(n)]
        rejected = projected = (False,) * n
        reset = self._detect_change(tick, measured, values, update) if self.learn else (False,) * n
        self.validity_ = tick.phi.copy()  # (compiled, the tick's arrays are the stack's, reused next tick)
        if self.learn and self.parallel_.learned:
            rejected, projected = self._learn_parallel(tick, measured, update)
        elif any(update):
            rejected, projected = self._learn(tick.x, tick.phi, tick.f, tick.y_hat, measured, update)
        c["estimates"] += 1
        c["unexcited"] += excited.count(False)
        c["implausible"] += implausible.count(True)
        result = {}
        for k, name in enumerate(self.outputs):
            mode, fl = mode_and_flags(tick.held[k], missing[k], tick.virtual[k], tick.extrapolating[k],
                                      update[k] and not rejected[k], rejected[k], excited[k], implausible[k],
                                      projected[k], reset[k])
            if mode != "one-step":
                c["held" if mode == "held" else "virtual"] += 1
            result[name] = OutputEstimate(values[k], mode, fl, math.nan if missing[k] else measured[k] - values[k])
        self.last_estimate_ = np.array([v if math.isfinite(v) else lv for v, lv in zip(values, last)])
        return result, state

    def _detect_change(self, tick: Tick, measured: list, values: list, update: list) -> list:
        """The tick's one-step errors into the change detector (before the tick is learned from, the networks'
        raw estimates); the one-step leaves of each network whose alarm fires get their covariances reset (a
        network learned for free run alone, ``"simulation"``, has none: it is not reset). Returns per network whether
        it was reset."""
        y_hat = tick.y_hat.tolist()
        k = self._lateral
        lateral = math.nan if k is None else measured[k] if math.isfinite(measured[k]) else values[k]
        fired = self.change_.observe([m - e for m, e in zip(measured, y_hat)], update, lateral)
        fired = [f and t for f, t in zip(fired, self._on_tick)]  # (no reset of a set learned for free run)
        if self.reset_factor > 1.0 and any(fired):
            self.leaves_.inflate(fired, self.reset_factor, self.trace_factor)
            self.counters_["covariance_resets"] += fired.count(True)
            return fired
        return [False] * len(fired)

    def _learn_parallel(self, tick: Tick, measured: list, update: list) -> tuple[tuple, tuple]:
        """The networks in ``update`` learn: by equation error on the tick's regressors (``"one-step"``, and the
        one-step set of ``"both"``), then by output error on their parallel model's (``"simulation"``, and the
        free-run set of ``"both"``); the parallel model runs on by one tick (:mod:`online_lmn.parallel`). A network
        learned one way only learns exactly as if every network were learned so."""
        par = self.parallel_
        if not par.started:
            par.start(tick.values, self.ticks_.output_columns)
        rejected = projected = (False,) * len(update)
        which = [u and m for u, m in zip(update, self._on_tick)]
        outputs = np.array(measured)  # (the measurements for both updates, as the compiled one takes them)
        if any(which):
            rejected, projected = self._learn(tick.x, tick.phi, tick.f, tick.y_hat, outputs, which)
        z = par.regressors(tick.z, tick.values)
        phi, x, f, y_hat = self.stack_.forward(z, self._parallel_theta())  # (overwrites the tick's arrays, compiled)
        estimates = self.ticks_.parallel(y_hat, tick, measured, par.estimates[:, 0], par.rows)
        for leaves, networks, count in self._on_parallel:
            which = [u and m for u, m in zip(update, networks)]
            if any(which):
                r, p = self._learn(x, phi, f, y_hat, outputs, which, leaves, count)
                if any(r) or any(p):
                    rejected = tuple(a or b for a, b in zip(rejected, r))
                    projected = tuple(a or b for a, b in zip(projected, p))
        par.advance(estimates)
        return rejected, projected

    def _learn(self, x, phi, f, y_hat, measured, update: list, leaves=None,
               count_updates: bool = True) -> tuple[tuple, tuple]:
        """RLS on the active leaves (validity ``phi`` >= ``activity_threshold``) of the networks in ``update``, from
        regressors ``x`` and the leaves' and networks' outputs ``f``, ``y_hat`` there, of the parameter set
        ``leaves`` (default: the one-step one, ``leaves_``); returns per network whether its update was rejected and
        whether a leaf was projected back to stability. A free-run set's update (``count_updates`` False) counts
        its rejected and projected leaves, not the network's update again."""
        error, blended = self._global_error
        if error != self.error:  # changed by set_params since: the rule of the new value from this tick on
            error, blended = self._global_error = (self.error, self._globally_learned())
        leaves = self.leaves_ if leaves is None else leaves
        done = leaves.update(x, measured, phi, update, self.activity_threshold, self.forgetting, self.trace_factor,
                             f, y_hat, blended)
        c = self.counters_
        if done.n_rejected or done.n_projected:
            c["rejected_updates"] += done.n_rejected
            c["projected_updates"] += done.n_projected
        if count_updates:
            c["updates"] += (sum(u and not r for u, r in zip(update, done.rejected)) if done.n_rejected
                             else update.count(True))
            c["leaf_updates"] += done.n_updated
        return done.rejected, done.projected

    def step(self, sample) -> dict[str, OutputEstimate]:
        """One 10 Hz tick: estimate the outputs from the history and the tick's inputs (an output another network
        reads at the same tick: its measurement, else its estimate), then learn from the tick's measured outputs
        (any of ``vx``, ``ay``, ``yaw_rate`` in ``sample``; missing or NaN: virtual sensor)."""
        measured = self._measured(sample, "step's sample")
        self._follow(sample, "step's sample")
        return self._commit(self._estimate(sample, measured), measured)

    def _follow(self, sample, what: str) -> None:
        """A sample that carries its time ``t`` (a drive table's row) must follow the last one by a tick. One that
        comes more than 1.5 ticks after it (a gap: rows missing) or not after it (time going back: two drives
        joined, a replay restarted) starts a new drive (:meth:`new_drive`, counted in ``gaps``), so that no lag
        reaches across, as the CAN service does at a gap; one within half a tick of it is data of another rate (100 Hz
        rows), a :class:`~online_lmn.exceptions.DataValidationError` before anything of the tick changes state. The
        last time is part of a saved state (a checkpoint resumed on the next drive's rows, from t = 0 again, starts
        that drive afresh)."""
        t = as_float(sample.get("t"))
        if not math.isfinite(t):
            return
        last = self.last_t_
        if last is not None:
            dt = t - last
            if 0.0 < dt < 0.5 * SAMPLE_PERIOD:
                raise DataValidationError(f"{what}: t = {t:g} s comes {dt:.3g} s after the last sample's: the model "
                                          f"runs at {1 / SAMPLE_PERIOD:g} Hz, a sample every {SAMPLE_PERIOD:g} s; "
                                          "resample the data to that rate")
            if not 0.0 < dt <= 1.5 * SAMPLE_PERIOD:
                self.new_drive()
                self.counters_["gaps"] += 1
        self.last_t_ = t

    def predict_one(self, x) -> dict[str, float]:
        """Estimates for a tick with inputs ``x`` (mapping of the input signals; any measured output in it is
        used where another network reads it at the same tick); no state changes."""
        measured = self._measured(x, "predict_one's x")
        tick = self._estimate(x, measured)
        if tick.z is None:
            return {o: math.nan for o in self.outputs}
        return dict(zip(self.outputs, self.ticks_.bounded(tick, self.last_estimate_.tolist(), measured,
                                                          self.correction_var_)[0]))

    def learn_one(self, x, y) -> None:
        """Advance one tick with inputs ``x`` and measured outputs ``y`` (mappings), updating the leaves."""
        measured = self._measured(y, "learn_one's y")
        _mapping(x, "learn_one's x")
        self._follow(x, "learn_one's x")
        self._commit(self._estimate(x, measured), measured)

    def _measured(self, sample, what: str) -> list[float]:
        """The outputs' measurements in ``sample`` (NaN where missing), before anything of the tick changes state:
        a sample that is not a mapping (``None``, a list) is a ``TypeError`` that says so, and the learner stays as
        it was."""
        _mapping(sample, what)
        return [as_float(sample.get(o)) for o in self.outputs]

    def run(self, df, progress=None):
        """Prequential run over a drive (:func:`online_lmn.studies.prequential`)."""
        from .studies import prequential
        return prequential(self, df, progress)

    # ------------------------------------------------------------------ introspection
    @property
    def noise_var(self) -> dict:
        """Measurement-noise variance r of each output (the offline fit's one-step residual variance)."""
        return {o: float(self.identifier.noise_var_.get(o, 1.0)) for o in self.outputs}

    def _set(self, output: str, free_run: bool) -> tuple[LeafEstimators, int]:
        k = self.outputs.index(output)
        if not free_run:
            return self.leaves_, k
        if self.modes_[k] == "both":
            return self.free_run_leaves_, k
        raise ConfigurationError(f"{output!r} is not learned both ways (training {self.training!r}): it has one "
                                 f"parameter set; ask without free_run")

    def network_parameters(self, output: str, free_run: bool = False) -> np.ndarray:
        """Current local model parameters of one output's network (M, p + 1), scaled coordinates, natural order;
        for a network learned both ways, ``free_run`` asks for the free-run set."""
        leaves, k = self._set(output, free_run)
        return leaves.parameters(k)

    def covariances(self, output: str, free_run: bool = False) -> np.ndarray:
        """Current covariances of one output's leaves (M, p + 1, p + 1), natural order (``free_run``: as for
        :meth:`network_parameters`)."""
        leaves, k = self._set(output, free_run)
        return leaves.covariances(k)

    def diagnostics(self) -> dict:
        """Per output and leaf (:meth:`LeafEstimators.diagnostics <online_lmn.leaves.LeafEstimators.diagnostics>`),
        plus the counters; per network learned both ways, its free-run set's leaves too (``"free_run"``; their
        validity the tick's, not the parallel model's); per network the change detector's statistic over the
        training residual and whether its alarm holds (``"change"``, :mod:`online_lmn.change`)."""
        out = {"counters": dict(self.counters_),
               "outputs": {o: self.leaves_.diagnostics(k, self.trace_factor, self.validity_)
                           for k, o in enumerate(self.outputs)},
               "change": {o: {"ratio": r, "alarm": a}
                          for o, r, a in zip(self.outputs, self.change_.ratios(), self.change_.alarm_)}}
        if self.free_run_leaves_ is not None:  # the free-run sets of the networks learned both ways
            out["free_run"] = {self.outputs[k]: self.free_run_leaves_.diagnostics(k, self.trace_factor, self.validity_)
                               for k in self.both_}
        return out

    def to_identifier(self, free_run: bool = True) -> VehicleIdentifier:
        """A :class:`VehicleIdentifier` with the current (adapted) local models, e.g. to save as a new model. A
        network learned both ways gives its free-run set (``free_run``, the default: the criterion of the offline
        training for free run, and what its virtual sensor used) or its one-step set."""
        ident = VehicleIdentifier.from_dict(self.identifier.to_dict())
        for k, o in enumerate(self.outputs):
            theta = self.network_parameters(o, free_run and self.modes_[k] == "both")
            ident.networks_[o] = ident.networks_[o].with_theta(theta)
        return ident


def _mapping(sample, what: str) -> None:
    """A tick's sample must be a mapping (its ``get`` reads a signal): a ``TypeError`` that says so otherwise."""
    if not callable(getattr(sample, "get", None)):
        raise TypeError(f"{what} must be a mapping of signal names to values (a dict, or a pandas row), "
                        f"got {type(sample).__name__}")


def _from_state(cls, state: dict, identifier: VehicleIdentifier) -> OnlineIdentifier:
    """A learner from its state's plain data and its model (:meth:`OnlineIdentifier.__reduce__`)."""
    return cls.from_dict(state, identifier)
