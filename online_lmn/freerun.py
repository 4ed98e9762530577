"""Free run (parallel model) of NARX networks: the past values of some outputs are the networks' own estimates.

Two of :class:`~online_lmn.identifier.VehicleIdentifier`'s modes are free runs:

- ``simulation``: every output is free (no measured output at all after the first ``start`` rows);
- ``virtual-sensor``: one output is free, the others stay measured (one sensor has dropped out), run for each
  output in turn.

The first ``start`` rows are initial conditions: measured. From row ``start`` on, a free output's estimate enters
the history in place of its measurement; within a row the outputs are estimated in their evaluation order
(:func:`online_lmn.regressors.evaluation_order`), so an output that reads another's same-tick value reads its
estimate; where two free outputs read each other's (ay and the yaw rate of the ``extended`` preset), the one
estimated first reads the other's previous value (:func:`online_lmn.regressors.deferred_reads`), as the online
learner does. An estimate outside its output's bounds (the plausibility envelope, see
:mod:`online_lmn.envelope`, narrowed to the kinematic band where its partner's signals are measured) is saturated
to them before it is fed back and reported as saturated: a runaway estimate can then neither grow without limit nor
poison the estimates that follow. A free output with a correction (:mod:`online_lmn.observer`: the yaw rate, whose
reader ay stays measured) is reported corrected by its reader's residual and held inside its bounds again; its
uncorrected estimate is what is fed back.

Two ways to compute the same run:

- the general step loop: regressors, validities (eqs. 7-11, 13) and output (eq. 1) row by row;
- when no fed-back signal schedules a free network (it is not a split axis, the usual case: ``ay`` and
  ``yaw_rate`` are scheduled by ``vx(k-1)``, which a virtual sensor of ``ay`` keeps measured), the validities are
  known in advance, the network is linear in the fed-back values along the run, and the loop reduces to
  ``y_hat(k) = c(k) + sum_j b_j(k) y(k - lag_j)`` on Python floats, much faster. A test asserts both agree.

With ``linearise`` the run also returns what output-error training needs for its sensitivities
(:mod:`online_lmn.noe`): each row's validities, regressors and the derivatives of the estimate with respect to the
fed-back past estimates. Nothing here does I/O.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .envelope import banded, partner_signals, partner_values, saturate
from .narx import narx_design, term_value
from .network import LocalModelNetwork, validities, validity_gradient
from .observer import EPS, corrected
from .regressors import deferred_reads, evaluation_order, with_deferred_at_previous_tick

__all__ = ["free_run", "FreeRun", "Linearisation"]


@dataclass
class Linearisation:
    """One free output's network along its free run, rows ``start .. n-1``.

    ``x`` is ``[1, z]`` with the fed-back values in place, so that ``d y_hat(k) / d theta_i = phi[k, i] x[k]``
    for an unsaturated row; ``feedback[k, l] = d y_hat(k) / d y_hat(k - lags[l])`` (zero where that past value
    is a measured initial condition or the row is saturated).
    """

    phi: np.ndarray  # (N, M)
    x: np.ndarray  # (N, p + 1)
    feedback: np.ndarray  # (N, L)
    lags: tuple[int, ...]
    saturated: np.ndarray  # (N,) bool


@dataclass
class FreeRun:
    estimate: dict  # output -> (n,), NaN before start
    saturated: dict  # output -> (n,) bool: the estimate left its bounds and was saturated
    linearisation: Linearisation | None = None


def _plan(spec, signals, free, start):
    u = narx_design(signals, spec, start)  # measured regressors, physical
    fb = [(j, t) for j, t in enumerate(spec.terms) if any(sig in free for sig, _, _ in t.parts)]
    return u, fb


def free_run(networks: dict, specs: dict, signals: dict, free, start: int, bounds: dict | None = None,
             linearise: str | None = None, vectorise: bool = True, bands: dict | None = None,
             corrections: dict | None = None) -> FreeRun:
    """Run the networks of the ``free`` outputs with their own estimates fed back.

    Parameters
    ----------
    networks, specs : mappings output -> model, RegressorSpec
        A model is a :class:`~online_lmn.network.LocalModelNetwork`, or anything with ``predict_one(u)`` on
        physical regressors (the MLP baseline): those run in the general step loop and cannot be linearised.
    signals : mapping signal -> ndarray (n,)
        Measured signals; a free output's values are read only before ``start`` (initial conditions).
    free : iterable of str
        Outputs whose estimates are fed back.
    start : int
        First estimated row (at least the largest lag).
    bounds : mapping output -> (low, high), optional
        Saturation of fed-back estimates.
    linearise : str, optional
        A free output (the only one) whose :class:`Linearisation` to return.
    vectorise : bool
        Use the precomputed-validity path where it applies (False forces the general step loop).
    bands : mapping output -> KinematicBand, optional
        The kinematic bands (:func:`online_lmn.envelope.kinematic_bands`): a free output whose partner's signals
        are all measured (none of them free) is held to its band as well (:func:`online_lmn.envelope.banded`).
    corrections : mapping output -> Correction, optional
        Virtual-sensor corrections (:func:`online_lmn.observer.corrections`): each applies to its free output while
        its reader is modelled (in ``networks``) and not free; such a run takes the step loop.
    """
    modelled = {o: specs[o] for o in networks}
    free = tuple(o for o in evaluation_order(modelled) if o in set(free))
    deferred = deferred_reads(modelled)
    if linearise is not None and free != (linearise,):
        raise ValueError("linearise needs exactly that one output free")
    n = len(next(iter(signals.values())))
    bounds = bounds or {}
    sim = {o: np.asarray(signals[o], dtype=float).copy() for o in free}
    est = {o: np.full(n, np.nan) for o in free}
    sat = {o: np.zeros(n, dtype=bool) for o in free}
    plans = {o: _plan(with_deferred_at_previous_tick(specs[o], deferred[o] & set(free)), signals, free, start)
             for o in free}
    limits = {o: _row_bounds(o, bounds, bands, signals, free, start) for o in free}
    readers = {o: (c, networks[c.reader], specs[c.reader]) for o, c in (corrections or {}).items()
               if o in free and c.reader in networks and c.reader not in free}
    if readers and linearise is not None:
        raise ValueError("a corrected free run cannot be linearised")
    lmn = all(isinstance(networks[o], LocalModelNetwork) for o in free)
    linear = lmn and not readers and all(t.plain and j not in set(networks[o].tree.feature.tolist())
                                         for o in free for j, t in plans[o][1])
    if vectorise and linear:
        lin = _linear_recursion(networks, plans, sim, est, sat, limits, start, n, linearise)
    else:
        lin = _step_loop(networks, plans, signals, sim, est, sat, limits, start, n, linearise, readers)
    return FreeRun(est, sat, lin)


def _row_bounds(o, bounds, bands, signals, free, start) -> tuple[list, list]:
    """Each row's bounds of output ``o`` from row ``start`` on (lists of floats): its envelope, narrowed to the
    kinematic band where it has one and its partner's signals are measured (none of them free)."""
    n = len(next(iter(signals.values())))
    lo, hi = (float(b) for b in bounds.get(o, (-math.inf, math.inf)))
    band, need = (bands or {}).get(o), set(partner_signals(o))
    if band is None or not need or need & set(free) or not need <= set(signals):
        return [lo] * (n - start), [hi] * (n - start)
    rows = [banded(lo, hi, float(p), band) for p in partner_values(signals, o, start)]
    return [r[0] for r in rows], [r[1] for r in rows]


def _step_loop(networks, plans, signals, sim, est, sat, limits, start, n, linearise, readers=None):
    rows = []
    readers = readers or {}
    split_axes = set(networks[linearise].tree.feature.tolist()) if linearise else set()
    for k in range(start, n):
        r = k - start

        def value_of(sig, lag, k=k):
            return (sim[sig] if sig in sim else signals[sig])[k - lag]
        for o, (u_all, fb) in plans.items():
            net = networks[o]
            u = u_all[r].copy()
            for j, t in fb:
                u[j] = term_value(t, value_of)
            v, clipped = saturate(net.predict_one(u), limits[o][0][r], limits[o][1][r])  # eqs. 1, 2, 7-13
            shown = v
            if o in readers:  # published corrected; the uncorrected estimate stays the run's state
                shown, clipped = saturate(_corrected(o, v, readers[o], sim, value_of, signals, k), limits[o][0][r],
                                          limits[o][1][r])
            sim[o][k], est[o][k] = v, shown
            sat[o][k] = clipped
            if o == linearise:
                z = net.transform(u)
                phi = validities(z, net.tree)
                f = net.theta[:, 0] + net.theta[:, 1:] @ z
                feed = []
                for j, t in fb:  # own lags only: a product term may not contain its own output
                    lag = t.lag
                    d = float(phi @ net.theta[:, 1 + j])
                    if j in split_axes:
                        d += float(validity_gradient(z, net.tree, j, phi) @ f)
                    feed.append(0.0 if clipped or k - lag < start else d / net.scale[j])
                rows.append((phi, z, feed))
    if linearise is None:
        return None
    phi, z, feed = zip(*rows) if rows else ((), (), ())
    m = networks[linearise].n_leaves
    return _linearisation(np.array(phi).reshape(-1, m), np.array(z).reshape(len(phi), -1),
                          np.array(feed).reshape(len(phi), -1), plans[linearise][1], sat[linearise][start:])


def _corrected(o, v, reader, sim, value_of, signals, k) -> float:
    """Row ``k``'s estimate ``v`` of ``o`` corrected by its reader's residual
    (:func:`online_lmn.observer.corrected`)."""
    correction, net, spec = reader
    at = []
    for value in (v + EPS, v - EPS):
        sim[o][k] = value
        at.append(net.predict_one(np.array([term_value(t, value_of) for t in spec.terms])))
    return corrected(v, at[0], at[1], float(signals[correction.reader][k]), correction)


def _linear_recursion(networks, plans, sim, est, sat, limits, start, n, linearise):
    coef = {}
    for o, (u, fb) in plans.items():
        net = networks[o]
        z = net.transform(u)
        phi = validities(z, net.tree)
        fb = [(j, t.signal, t.lag) for j, t in fb]  # plain terms only on this path
        cols = [j for j, _, _ in fb]
        zm = z.copy()
        zm[:, cols] = 0.0
        base = np.einsum("nm,nm->n", phi, net.theta[:, 0] + zm @ net.theta[:, 1:].T)
        # along the run, y_hat(k) = base(k) + sum_j b_j(k) (u_j - offset_j) with b_j = sum_i phi_i theta_ij / scale_j
        b = (phi @ net.theta[:, 1:][:, cols]) / net.scale[cols] if cols else np.zeros((len(z), 0))
        c = base - (b @ net.offset[cols] if cols else 0.0)
        coef[o] = (c.tolist(), b.tolist(), [(sig, lag) for _, sig, lag in fb], phi, z)
    for k in range(start, n):
        r = k - start
        for o, (c, b, fb, _, _) in coef.items():
            v = c[r]
            br = b[r]
            for i, (sig, lag) in enumerate(fb):
                v += br[i] * sim[sig][k - lag]
            v, clipped = saturate(v, limits[o][0][r], limits[o][1][r])
            est[o][k] = sim[o][k] = v
            sat[o][k] = clipped
    if linearise is None:
        return None
    net = networks[linearise]
    _, b, fb, phi, z = coef[linearise]
    z = z.copy()
    ks = np.arange(start, n)
    feed = np.array(b, dtype=float).reshape(len(ks), -1)
    clipped = sat[linearise][start:]
    for i, (j, t) in enumerate(plans[linearise][1]):
        z[:, j] = (sim[t.signal][ks - t.lag] - net.offset[j]) / net.scale[j]
        feed[:, i] = np.where(clipped | (ks - t.lag < start), 0.0, feed[:, i])
    return _linearisation(phi, z, feed, plans[linearise][1], clipped)


def _linearisation(phi, z, feed, fb, clipped) -> Linearisation:
    x = np.column_stack([np.ones(len(z)), z]) if len(z) else np.zeros((0, z.shape[1] + 1 if z.ndim == 2 else 1))
    return Linearisation(phi, x, feed, tuple(t.lag for _, t in fb), np.asarray(clipped, dtype=bool).copy())
