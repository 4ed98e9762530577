"""The parallel model the online learner learns on when it trains for free run (output error).

Two regressor vectors can drive a network's recursive least squares (the series-parallel and the parallel model of
Nelles, *Nonlinear System Identification*, Springer 2001; in Ljung's *System Identification* and Landau's output-error
adaptation, the recursive pseudo-linear regression of the output-error model):

- **equation error** (series-parallel, ``training="one-step"``): the network's own-output lags are the
  measurements; RLS then fits the one-step prediction, the HBT's own criterion (eq. 4);
- **output error** (parallel, ``training="simulation"``): the network's own-output lags are its *own earlier
  estimates*, run on from the drive's first rows as if its sensor were out, and the other outputs are measured: the
  regressors of that output's virtual sensor. RLS then moves each leaf toward what the virtual sensor needs, the
  criterion the offline training for free run (:mod:`online_lmn.noe`) minimised. Fed measured lags instead, the
  learner pulls a model trained for free run back toward the one-step fit that training moved away from;
- **both** (``training="both"``): the network keeps two sets of local parameters, each with its own covariances,
  both seeded from the offline fit: one learned by equation error, which its one-step estimate uses, and one by
  output error, which its virtual sensor and its parallel model use. Each estimate is then learned for what it is
  used for, at the cost of a second update of that network per tick; the one-step criterion and the free-run one
  never pull one set between them.

:class:`ParallelModel` holds, per output, its last ``max_lag`` parallel estimates and computes from them, beside a
tick's regressors (``z``, all networks'), the regressors each network's parallel model reads: every term of network
``j`` that reads output ``j`` recomputed with the parallel estimates in place of the history (the terms' arithmetic
of :func:`online_lmn.narx.term_value`, factor by factor), the other terms as they are. A term that reads another
output reads its history, measured where the learner learns at all. The parallel estimates are held inside the
envelope and, where the tick measured the output's partner, the kinematic band, exactly as the virtual sensor's
(:meth:`online_lmn.tick.TickEstimator.parallel`, as :meth:`~online_lmn.tick.TickEstimator.bounded` holds the virtual
sensor): frozen, they are that virtual sensor's estimates without :mod:`online_lmn.observer`'s corrections (tested),
the network's own free run, which output-error learning fits (as the offline training does).

O(1) state (``n_outputs x max_lag`` values); nothing here does I/O.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from .exceptions import ConfigurationError
from .narx import factor

__all__ = ["AUTO", "ParallelModel", "TRAININGS", "free_run_outputs", "learning_modes"]

TRAININGS = ("one-step", "simulation", "both")
"""What a network's RLS may fit: ``"one-step"`` (equation error), ``"simulation"`` (output error), ``"both"`` (two
parameter sets, one each way)."""

AUTO = {"yaw_rate": "both"}
"""The modes of ``training="auto"`` (the online learner's default; an output it does not name: ``"one-step"``),
chosen on development seeds and confirmed on the check drives of ``bench/online_virtual_sensor.py`` (README,
"Online"): learned both ways, the yaw rate's virtual sensor gains what learning it for free run gains, at no cost one
step ahead; ay's virtual sensor gains nothing by it, vx's loses."""


def learning_modes(training, outputs) -> dict:
    """Each output's mode, one of :data:`TRAININGS`: ``training`` is one of them for all ``outputs``, ``"auto"``
    (:data:`AUTO`), or a mapping output -> one of them (an output it does not name: ``"one-step"``)."""
    if training == "auto":
        return {o: AUTO.get(o, "one-step") for o in outputs}
    if isinstance(training, str) and training in TRAININGS:
        return dict.fromkeys(outputs, training)
    if not isinstance(training, dict):
        raise ConfigurationError(f"training must be 'auto', one of {TRAININGS} or a mapping output -> one of them, "
                                 f"got {training!r}")
    bad = {o: m for o, m in training.items() if o not in outputs or m not in TRAININGS}
    if bad:
        raise ConfigurationError(f"training: {bad} is not output -> one of {TRAININGS} (outputs: {list(outputs)})")
    return {o: training.get(o, "one-step") for o in outputs}


def free_run_outputs(training, outputs) -> frozenset:
    """The outputs among ``outputs`` (:func:`learning_modes`) whose networks learn for free run, on the parallel
    model: those in ``"simulation"`` or ``"both"``."""
    return frozenset(o for o, m in learning_modes(training, outputs).items() if m != "one-step")


class _OwnTerm(NamedTuple):
    """A term of network ``net`` that reads the network's own output."""

    index: int  # in the stack's z
    net: int
    parts: tuple  # per factor: (the network's own output, lag, column in the history, power)
    absolute: bool
    offset: float
    scale: float


class ParallelModel:
    """The parallel estimates of the outputs in ``learned`` (of ``outputs``, networks of ``stack`` over ``specs``,
    their history's columns in ``signals``) and the regressors they give those networks; the other networks'
    regressors stay the tick's."""

    def __init__(self, specs: dict, outputs: list, signals: tuple, stack, max_lag: int, learned=None):
        self.outputs, self.max_lag = list(outputs), int(max_lag)
        self.learned = frozenset(self.outputs if learned is None else learned)
        self.rows = [k for k, o in enumerate(self.outputs) if o in self.learned]
        column = {s: i for i, s in enumerate(signals)}
        terms = []
        for k, o in enumerate(self.outputs):
            if o not in self.learned:
                continue
            base = int(np.flatnonzero(stack.term_net == k)[0])
            for j, t in enumerate(specs[o].terms):
                if any(sig == o for sig, _, _ in t.parts):
                    i = base + j
                    parts = tuple((sig == o, lag, column[sig], power) for sig, lag, power in t.parts)
                    terms.append(_OwnTerm(i, k, parts, t.absolute, float(stack.offset[i]), float(stack.scale[i])))
        self.terms = tuple(terms)
        self.z = np.empty(stack.offset.size)
        self.estimates = np.full((len(self.outputs), self.max_lag), np.nan)  # [k, l - 1]: output k at lag l

    @property
    def estimates(self) -> np.ndarray:
        """The parallel estimates, ``[k, l - 1]``: output k's at lag l (NaN for an output not learned, and for all
        before the run has begun)."""
        return self._estimates

    @estimates.setter
    def estimates(self, values: np.ndarray) -> None:
        self._estimates = np.array(values, dtype=float).reshape(len(self.outputs), self.max_lag)
        self.started = bool(np.isfinite(self._estimates[self.rows]).all())  # (a restored state's)

    def reset(self) -> None:
        """A new drive: the run begins again from the history at the next estimated tick."""
        self._estimates[:] = np.nan
        self.started = False

    def start(self, values: np.ndarray, output_columns: list) -> None:
        """Begin from the history ``values`` (row ``l``: ``l`` ticks ago): the outputs' lags as they stand there,
        measured or the virtual sensor's, are the initial conditions, as the virtual sensor's first rows are."""
        for k in self.rows:
            self._estimates[k] = values[1:self.max_lag + 1, output_columns[k]]
        self.started = bool(np.isfinite(self._estimates[self.rows]).all())

    def regressors(self, z: np.ndarray, values: np.ndarray) -> np.ndarray:
        """Every network's regressors for its parallel model: ``z`` (the tick's, from ``values``, the advanced
        history) with each network's terms in its own output recomputed from the parallel estimates. The array is
        this object's own, overwritten by the next call."""
        out, own = self.z, self._estimates
        out[:] = z
        for term in self.terms:  # scalar arithmetic: a handful of terms, where numpy's per-call cost would dominate
            u = 1.0
            for is_own, lag, column, power in term.parts:
                u = u * factor(float(own[term.net, lag - 1]) if is_own else float(values[lag, column]), power)
            if term.absolute:
                u = abs(u)
            out[term.index] = (u - term.offset) / term.scale
        return out

    def advance(self, estimates: list) -> None:
        """The tick's parallel estimates (one per output; those of outputs not learned are ignored) enter the run
        (a non-finite one: the previous value is held)."""
        own = self._estimates
        for k in self.rows:
            v = estimates[k]
            for lag in range(self.max_lag - 1, 0, -1):  # scalars: at two lags, cheaper than numpy's slicing
                own[k, lag] = own[k, lag - 1]
            if math.isfinite(v):
                own[k, 0] = v
