"""NARX regressor gathering: the one place where a term ``signal(k - lag)`` becomes a number.

- :func:`narx_design`: rows k = start .. n-1 of a whole drive (fit, one-step prediction, free run);
- :class:`LagBuffer`: the last ``max_lag + 1`` samples of the signals, tick by tick (the online learner), and
  :meth:`LagBuffer.gather`, the positions a spec's terms are computed from.

Both compute a term the same way: the product of its factors' values ``lag`` samples before the row estimated, a
divisor ``vx`` floored at :data:`~online_lmn.regressors.V_MIN`, and its absolute value where the term says so
(:func:`term_value` for one term from any source of lagged values). Nothing here does I/O.
"""

from __future__ import annotations

import numpy as np

from .regressors import V_MIN

__all__ = ["narx_design", "term_value", "factor", "LagBuffer"]


def _factor(values, power: int):
    return values if power > 0 else 1.0 / np.maximum(values, V_MIN)


def factor(v: float, power: int) -> float:
    """One factor of a term from its value: ``v``, or for a divisor (``power < 0``) ``1 / max(v, V_MIN)``; the
    scalar arithmetic of :func:`narx_design`'s (every scalar path of the tick computes a term's factors with it)."""
    return v if power > 0 else 1.0 / max(v, V_MIN)


def term_value(term, value_of) -> float:
    """One term from ``value_of(signal, lag)``."""
    out = 1.0
    for sig, lag, power in term.parts:
        out *= factor(value_of(sig, lag), power)
    return abs(out) if term.absolute else out


def narx_design(signals, spec, start: int) -> np.ndarray:
    """Rows k = start .. n-1 of the regressors of ``spec``: column j is term j at sample k.

    Parameters
    ----------
    signals : mapping of signal name to ndarray (n,)
    spec : RegressorSpec
    start : int
        First row with a full history (at least the spec's largest lag).

    Returns
    -------
    ndarray, shape (n - start, p)
    """
    n = len(next(iter(signals.values())))
    cols = []
    for t in spec.terms:
        col = np.ones(max(n - start, 0))
        for sig, lag, power in t.parts:
            col = col * _factor(np.asarray(signals[sig], dtype=float)[start - lag:n - lag], power)
        cols.append(np.abs(col) if t.absolute else col)
    return np.column_stack(cols) if cols else np.empty((max(n - start, 0), 0))


class LagBuffer:
    """The last ``max_lag + 1`` samples of ``signals`` (row l holds lag l, newest first) and, per value, whether it
    is a real measurement or a stand-in.

    The tick-by-tick counterpart of :func:`narx_design`: :meth:`gather` turns a spec's terms into positions in the
    flattened buffer, :meth:`advanced` opens row 0 for a new tick *without* storing anything (so an estimate can be
    computed and thrown away), :meth:`store` keeps an advanced buffer. Memory is fixed: O(max_lag x signals).
    """

    def __init__(self, signals, max_lag: int):
        self.signals = tuple(signals)
        self.max_lag = int(max_lag)
        shape = (self.max_lag + 1, len(self.signals))
        self.values = np.zeros(shape)
        self.measured = np.zeros(shape, dtype=bool)
        self.filled = 0  #: ticks stored, saturating at max_lag (the history is full when equal)
        self._complete = 0  # newest stored rows all measured, counted up to max_lag, for the array ``_counted``
        self._counted = self.measured
        self._shift = np.arange(-1, self.max_lag).clip(0)  # row l of an advanced buffer: the stored row l - 1

    def gather(self, spec) -> tuple[np.ndarray, np.ndarray]:
        """Positions (T, K) of every term's K factors in ``values.ravel()`` (padded with the position one past
        the end, where the reader appends a constant 1) and their powers (T, K; 0 for padding)."""
        n_sig = len(self.signals)
        k = max(len(t.parts) for t in spec.terms)
        pos = np.full((len(spec.terms), k), self.values.size, dtype=np.intp)
        powers = np.zeros((len(spec.terms), k), dtype=np.int8)
        for i, t in enumerate(spec.terms):
            for j, (sig, lag, power) in enumerate(t.parts):
                pos[i, j] = lag * n_sig + self.signals.index(sig)
                powers[i, j] = power
        return pos, powers

    @property
    def history_measured(self) -> bool:
        """Every signal of the ``max_lag`` newest stored ticks, the lags the next tick reads, is a measurement.
        Kept as a count by :meth:`store`; recounted when ``measured`` was replaced (a loaded state, :meth:`clear`),
        which is never written in place."""
        if self._counted is not self.measured:
            n = 0
            while n < self.max_lag and self.measured[n].all():
                n += 1
            self._complete, self._counted = n, self.measured
        return self._complete >= self.max_lag

    @property
    def full(self) -> bool:
        """True once ``max_lag`` ticks are stored: every lag of the next tick is known."""
        return self.filled >= self.max_lag

    def advanced(self) -> tuple[np.ndarray, np.ndarray]:
        """New arrays for the next tick: every row moved one lag older, row 0 a copy of the old row 0 and marked
        not measured (to be filled by the caller)."""
        values = self.values.take(self._shift, axis=0)  # one call: at these sizes numpy's per-call cost is the cost
        measured = self.measured.take(self._shift, axis=0)
        measured[0] = False
        return values, measured

    def clear(self) -> None:
        """Forget every stored tick (a new drive: no lag may reach into the last one)."""
        self.values = np.zeros_like(self.values)
        self.measured = np.zeros_like(self.measured)
        self.filled = 0

    def store(self, values: np.ndarray, measured: np.ndarray, complete: bool | None = None) -> None:
        """Keep the arrays of an advanced tick (row 0 filled in); ``complete``: whether every signal of row 0 is a
        measurement (``measured[0].all()``, found from the array when not given)."""
        if complete is None:
            complete = bool(measured[0].all())
        if self._counted is self.measured:
            self._complete = min(self._complete + 1, self.max_lag) if complete else 0
            self._counted = measured
        self.values, self.measured = values, measured
        if self.filled < self.max_lag:
            self.filled += 1
