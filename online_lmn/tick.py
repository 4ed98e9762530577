"""One tick's estimates, computed from the lag history and the tick's sample before anything is learned or stored.

1. The tick's inputs enter a copy of the lag history (:meth:`LagBuffer.advanced
   <online_lmn.narx.LagBuffer.advanced>`); a NaN, inf or missing input is replaced by the signal's last valid value
   and marked.
2. Every network's estimate: eqs. 1, 2, 7-13 of all networks at once (:class:`~online_lmn.stack.NetworkStack`). An
   output another network reads at the same tick (ay for the yaw rate in the extended preset) enters as measured
   or, when its sensor is out, as its own estimate, saturated to its envelope, in further passes in evaluation
   order; one estimated *after* the network that reads it (the yaw rate for ay) enters, when its sensor is out,
   as its previous value (:func:`~online_lmn.regressors.deferred_reads`), which row 0 of the advanced history
   holds.
3. The estimates held inside their plausibility envelope (:mod:`online_lmn.envelope`: saturated, flagged
   implausible, never valid; :meth:`TickEstimator.bounded`); a virtual sensor's narrowed to the kinematic band
   where the tick measured the output's partner (``ay`` and ``vx`` for the yaw rate, ``vx`` and the yaw rate for
   ay). The virtual sensors of the yaw rate and vx, where the tick measured ay, are reported corrected by the ay
   network's residual (:mod:`online_lmn.observer`) and held inside them again; the yaw rate's uncorrected estimate
   is the one stored, vx's corrected one (its correction is fed back, with an error variance that the learner
   carries from tick to tick: :meth:`TickEstimator.bounded`).
4. Per network, what its estimate rests on: a substituted input (``held``), an output regressor that is not a
   measurement (``virtual``), a regressor outside the training range by more than the margin (``extrapolating``).

After the learner has used the tick, :meth:`TickEstimator.store` enters the tick's measured outputs into the history,
or, where one is missing, the network's own (saturated) estimate: the virtual sensor. Apart from that, nothing here
changes state; nothing does I/O.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from .envelope import KINEMATIC_PARTNER, banded, partner_signals, saturate
from .narx import factor
from .observer import EPS, Correction, updated
from .regressors import deferred_reads, evaluation_order, same_tick_outputs

__all__ = ["Tick", "TickEstimator", "as_float"]


def as_float(v) -> float:
    """A sample's value as a float; None or anything that is not a number is NaN (a missing value)."""
    try:
        return math.nan if v is None else float(v)
    except (TypeError, ValueError):
        return math.nan


class Tick(NamedTuple):
    """What one tick computed before anything is stored. With the compiled kernels, ``z``, ``phi``, ``x``, ``f``
    and ``y_hat`` are the stack's own arrays, valid until the next estimate: copy what is kept longer."""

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
    theta: np.ndarray | None = None  # the leaves' parameters the estimates were computed with


class _TickCorrection(NamedTuple):
    """A network's virtual-sensor correction (:mod:`online_lmn.observer`) as the tick evaluates it."""

    correction: Correction
    reader: int  # the reader's index among the outputs
    plan: tuple  # per reader term that reads a value the correction moves: _CorrectedTerm
    z: np.ndarray  # (2, all regressors): the two rows the correction evaluates, its own buffer
    rows: tuple  # its two rows, views of z


class _CorrectedTerm(NamedTuple):
    """A reader's term that reads a value of the corrected output the correction moves (at the same tick; for a
    fed-back correction at every lag), as :meth:`TickEstimator._corrected` recomputes it:
    :func:`~online_lmn.narx.term_value`'s arithmetic, factor by factor in the term's order."""

    index: int  # in the stack's z
    parts: tuple  # per factor: (whether the correction moves it, lag, column in the history, power)
    absolute: bool
    offset: float
    scale: float


def _moves(fix: Correction, output: str, signal: str, lag: int) -> bool:
    """Whether correction ``fix`` of ``output`` moves a reader's factor ``signal(k - lag)``: the output's same-tick
    value, and for a fed-back correction its every lag (:mod:`online_lmn.observer`)."""
    return signal == output and (lag == 0 or fix.fed_back)


class TickEstimator:
    """The estimates of one tick (:meth:`estimate`) for a learner whose history is ``lags`` (a
    :class:`~online_lmn.narx.LagBuffer` over ``signals``: the inputs first, then ``outputs``)."""

    def __init__(self, specs: dict, outputs: list, signals: tuple, lags, stack, bounds: list,
                 bands: dict | None = None, corrections: dict | None = None):
        self.outputs, self.signals, self.lags, self.stack, self.bounds = outputs, signals, lags, stack, bounds
        # per network: its kinematic band (online_lmn.envelope.KinematicBand), its partner term's factors (whether
        # an output, its index in the measured outputs or column in the history, power) and whether the term is an
        # absolute value, or None
        self.bands = [(bands[o], tuple((s in outputs, outputs.index(s) if s in outputs else signals.index(s), power)
                                       for s, _, power in KINEMATIC_PARTNER[o].parts), KINEMATIC_PARTNER[o].absolute)
                      if bands and o in bands and set(partner_signals(o)) <= set(signals) else None
                      for o in outputs]
        self.n_inputs = len(signals) - len(outputs)
        self.output_columns = [signals.index(o) for o in outputs]
        read_now = set().union(*(same_tick_outputs(specs[o]) for o in outputs)) & set(outputs)
        deferred = deferred_reads({o: specs[o] for o in outputs})
        ahead = {o: (same_tick_outputs(specs[o]) & set(outputs)) - deferred[o] for o in outputs}  # estimated before o
        read_ahead = set().union(*ahead.values())
        # per output read at the same tick: its index, its column, whether a network after it reads its estimate
        self.same_tick = [(k, self.output_columns[k], o in read_ahead) for k, o in enumerate(outputs)
                          if o in read_now]
        self.estimated_first = [(k, col) for k, col, first in self.same_tick if first]
        depth = {}
        for o in evaluation_order({o: specs[o] for o in outputs}):
            depth[o] = 1 + max((depth[d] for d in ahead[o]), default=-1)
        self.passes = max(depth.values(), default=0)  # further passes a missing same-tick output needs
        self.input_terms = np.flatnonzero(~stack.term_is_output)
        self.columns = {sig: i for i, sig in enumerate(signals)}
        self._stand_ins = {}  # measured pattern of the history (bytes) -> NetworkStack.stand_ins
        self._extrapolating = {}  # NetworkStack.regressors' bits -> per network whether it extrapolates
        # per network: its virtual-sensor correction (online_lmn.observer), or None
        self.corrections = []
        for o in outputs:
            fix = (corrections or {}).get(o)
            if fix is None or fix.reader not in outputs:
                self.corrections.append(None)
                continue
            reader = outputs.index(fix.reader)
            base = int(np.flatnonzero(stack.term_net == reader)[0])
            reads = [(base + j, t) for j, t in enumerate(specs[fix.reader].terms)
                     if any(_moves(fix, o, sig, lag) for sig, lag, _ in t.parts)]
            plan = tuple(_CorrectedTerm(i, tuple((_moves(fix, o, sig, lag), lag, self.columns[sig], power)
                                                 for sig, lag, power in t.parts),
                                            t.absolute, float(stack.offset[i]), float(stack.scale[i]))
                         for i, t in reads)
            z = np.empty((2, stack.offset.size))
            self.corrections.append(_TickCorrection(fix, reader, plan, z, (z[0], z[1])))

    def estimate(self, sample, outputs: list, last_valid: np.ndarray, theta: np.ndarray, margin: float) -> Tick:
        """The tick's history and estimates from ``sample`` (its inputs; ``outputs``: the tick's measurements of
        the outputs, NaN where missing, for those read at the same tick), the inputs' last valid values and the
        leaves' parameters."""
        values, measured = self.lags.advanced()
        same_measured, refill = True, False
        for k, col, first in self.same_tick:
            v = outputs[k]
            if math.isfinite(v):
                values[0, col], measured[0, col] = v, True
            else:
                same_measured, refill = False, refill or first
        bad = 0
        for j in range(self.n_inputs):
            v = as_float(sample.get(self.signals[j]))
            if math.isfinite(v):
                values[0, j], measured[0, j] = v, True
            else:
                values[0, j] = last_valid[j]
                bad += 1
        if not self.lags.full:
            return Tick(values, measured, bad)
        st = self.stack
        z, outside = st.regressors(values.ravel(), margin)
        common = bad == 0 and same_measured and self.lags.history_measured  # every regressor is a measurement
        phi, x, f, y_hat = st.forward(z, theta)
        if refill:  # a same-tick output read after it is estimated is missing: its estimate stands in, in order
            for _ in range(self.passes):
                moved = False
                for k, col in self.estimated_first:
                    if not measured[0, col]:
                        v = saturate(float(y_hat[k]), *self.bounds[k])[0]
                        moved = moved or not v == values[0, col]  # (NaN counts as moved)
                        values[0, col] = v
                if not moved:  # the stand-ins are those of the pass before: so would every estimate be
                    break
                z, outside = st.regressors(values.ravel(), margin)
                phi, x, f, y_hat = st.forward(z, theta)
        none = (False,) * st.n_nets
        if common:
            held = virtual = none
        else:  # from which signals are measured: one pattern per dropout, met tick after tick
            key = measured.tobytes()
            flags = self._stand_ins.get(key)
            if flags is None:
                if len(self._stand_ins) >= 64:
                    self._stand_ins.clear()
                flags = self._stand_ins[key] = st.stand_ins(measured.ravel())
            held, virtual = flags
        extra = none if not outside else self._extrapolating.get(outside)
        if extra is None:  # (at most one entry per set of networks)
            extra = self._extrapolating[outside] = st.outside(outside)
        return Tick(values, measured, bad, z, phi, x, f, y_hat, held, virtual, extra, theta)

    def bounded(self, tick: Tick, last: list, measured: list, variance: list) -> tuple[list, list, list, list]:
        """Each network's estimate inside its envelope, whether it had to be saturated (implausible), what enters
        the history where the output is missing (:meth:`store`), and each correction's error variance after the
        tick (from ``variance``, the tick before's; 0 where the output is measured); a held network gives its
        ``last`` estimate, which is inside already, and keeps its variance. A virtual sensor (its output missing
        from ``measured``, the outputs' measurements with NaN where missing) is held inside its kinematic band as
        well where the tick measured the partner, and, where the tick measured its reader, reported corrected
        (:mod:`online_lmn.observer`, with the parameters the tick was estimated with); its uncorrected estimate
        enters the history, or for a fed-back correction the corrected one."""
        values, implausible, state, after = [], [], [], list(variance)
        y_hat = tick.y_hat.tolist()
        for k, (lo, hi) in enumerate(self.bounds):
            held, missing = tick.held[k], not math.isfinite(measured[k])
            if self.bands[k] is not None and missing:
                lo, hi = self._banded(k, lo, hi, tick, measured)
            v = last[k] if held else y_hat[k]
            v, out = (v, False) if held or lo <= v <= hi else saturate(v, lo, hi)
            fix, published = self.corrections[k], v
            if fix is not None and not held and not missing:
                after[k] = 0.0
            elif fix is not None and not held:
                var = fix.correction.predicted_var(variance[k])
                if math.isfinite(measured[fix.reader]) and not tick.held[fix.reader]:
                    fixed, var = self._corrected(v, fix, tick, measured, tick.theta, var)
                    published, out = saturate(fixed, lo, hi)
                    if fix.correction.fed_back:
                        v = published
                after[k] = var
            state.append(v)
            values.append(published)
            implausible.append(out)
        return values, implausible, state, after

    def parallel(self, y_hat: np.ndarray, tick: Tick, measured: list, previous: np.ndarray, rows: list) -> list:
        """The parallel model's estimates (:mod:`online_lmn.parallel`) of the networks ``rows`` from their outputs
        ``y_hat`` (NaN for the others): each held inside its envelope and, where the tick measured its partner, its
        kinematic band, as the virtual sensor's estimate is in :meth:`bounded` (uncorrected: the network's own free
        run, which output-error learning fits); a held network gives its ``previous`` parallel estimate."""
        out = [math.nan] * len(self.bounds)
        for k in rows:
            lo, hi = self.bounds[k]
            if tick.held[k]:
                out[k] = float(previous[k])
                continue
            if self.bands[k] is not None:
                lo, hi = self._banded(k, lo, hi, tick, measured)
            v = float(y_hat[k])
            out[k] = v if lo <= v <= hi else saturate(v, lo, hi)[0]
        return out

    def _corrected(self, v: float, fix, tick: Tick, measured: list, theta: np.ndarray,
                   var: float) -> tuple[float, float]:
        """A network's estimate ``v`` corrected by its reader's residual and its error variance after the update
        (:func:`online_lmn.observer.updated`, ``var`` the variance before it): the reader's network at
        ``v +- EPS`` (for a fed-back correction with every value of this output it reads moved by ``+- EPS``), its
        terms that read them recomputed from the tick's history (the tick's own arrays, which the learner uses after
        this, stay as they are)."""
        values, z = tick.values, fix.z
        z[:] = tick.z
        z_plus, z_minus = fix.rows
        at_plus, at_minus = v + EPS, v - EPS
        for term in fix.plan:  # scalar arithmetic: at three terms, numpy's per-call cost is most of a tick's
            plus = minus = 1.0
            for moved, lag, column, power in term.parts:
                a = b = float(values[lag, column])
                if moved:
                    a, b = (at_plus, at_minus) if lag == 0 else (a + EPS, a - EPS)
                plus, minus = plus * factor(a, power), minus * factor(b, power)
            if term.absolute:
                plus, minus = abs(plus), abs(minus)
            z_plus[term.index] = (plus - term.offset) / term.scale
            z_minus[term.index] = (minus - term.offset) / term.scale
        plus, minus = self.stack.outputs_of(fix.reader, z, theta).tolist()
        return updated(v, plus, minus, measured[fix.reader], fix.correction, var)

    def _banded(self, k: int, lo: float, hi: float, tick: Tick, measured: list) -> tuple[float, float]:
        band, factors, absolute = self.bands[k]
        u = 1.0
        for is_output, i, power in factors:  # the partner term (lag 0), factor by factor as term_value has it
            v = measured[i] if is_output else tick.values[0, i] if tick.measured[0, i] else math.nan
            if not math.isfinite(v):
                return lo, hi  # the partner is not measured at this tick: the envelope alone
            u = u * factor(v, power)
        return banded(lo, hi, abs(u) if absolute else u, band)

    def store(self, tick: Tick, measured: list, estimates: list, last_valid: np.ndarray) -> np.ndarray:
        """The tick enters the history: each measured output, or where it is missing the network's estimate (the
        virtual sensor, uncorrected: :meth:`bounded`'s third list; the previous value while there is none);
        returns the signals' last valid values."""
        complete = tick.bad_inputs == 0
        for k, col in enumerate(self.output_columns):
            ok = math.isfinite(measured[k])
            v = measured[k] if ok else estimates[k]
            tick.values[0, col] = v if math.isfinite(v) else tick.values[1, col]
            tick.measured[0, col] = ok
            complete = complete and ok
        self.lags.store(tick.values, tick.measured, complete)
        if complete:  # every signal measured at this tick (the common case)
            return tick.values[0].copy()
        return np.where(tick.measured[0], tick.values[0], last_valid)
