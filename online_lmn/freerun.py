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
poison the estimates that follow. A free output with a correction (:mod:`online_lmn.observer`: the yaw rate and vx,
whose reader ay stays measured) is reported corrected by its reader's residual and held inside its bounds again;
the yaw rate's uncorrected estimate is what is fed back, vx's corrected one.

Three ways to compute the same run:

- the general step loop: regressors, validities (eqs. 7-11, 13) and output (eq. 1) row by row, for any model (the
  MLP baseline too) and for a run with a correction;
- when no fed-back signal schedules a free network (it is not a split axis, the usual case: ``ay`` and
  ``yaw_rate`` are scheduled by ``vx(k-1)``, which a virtual sensor of ``ay`` keeps measured), the validities are
  known in advance, the network is linear in the fed-back values along the run, and the loop reduces to
  ``y_hat(k) = c(k) + sum_j b_j(k) y(k - lag_j)``. With one free output that is a lower triangular, banded linear
  system, solved at once up to the first row that leaves its bounds, and row by row on Python floats from there;
- when fed-back values do schedule a network (``vx``'s virtual sensor: ``vx(k-1)`` is its split axis), everything
  they do not touch is computed for all rows at once, and each row adds the rest on Python floats.

All three give the same numbers to rounding (``tests/test_freerun.py``). Output-error training runs the free run
at every iteration; ``bench/fit_speed.py`` (section 3) prints what the fast paths save it against the step loop.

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
from .network import LocalModelNetwork, split_columns, validities, validity_gradient
from .observer import EPS, updated
from .regressors import RegressorSpec, deferred_reads, evaluation_order, with_deferred_at_previous_tick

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
        Use the fast paths where they apply (the module docstring; False forces the general step loop).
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
    fast = (vectorise and not readers and all(isinstance(networks[o], LocalModelNetwork) for o in free)
            and all(t.plain for o in free for _, t in plans[o][1]))
    scheduled = fast and any(j in set(networks[o].tree.feature.tolist()) for o in free for j, _ in plans[o][1])
    if fast and not scheduled:
        lin = _linear_recursion(networks, plans, sim, est, sat, limits, start, n, linearise)
    elif fast:
        _scheduled_recursion(networks, plans, sim, est, sat, limits, start, n)
        lin = None if linearise is None else _step_linearisation(linearise, networks[linearise], plans[linearise],
                                                                 signals, sim, sat[linearise], start, n)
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
    readers = readers or {}
    var = dict.fromkeys(readers, 0.0)  # a fed-back correction's error variance (online_lmn.observer)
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
            if o in readers:  # published corrected; the uncorrected estimate stays the run's state unless fed back
                fixed, var[o] = _corrected(o, v, readers[o], sim, value_of, signals, k, var[o])
                shown, clipped = saturate(fixed, limits[o][0][r], limits[o][1][r])
                if readers[o][0].fed_back:
                    v = shown
            sim[o][k], est[o][k] = v, shown
            sat[o][k] = clipped
    if linearise is None:
        return None
    return _step_linearisation(linearise, networks[linearise], plans[linearise], signals, sim, sat[linearise], start,
                               n)


def _step_linearisation(o, net, plan, signals, sim, saturated, start, n) -> Linearisation:
    """The step loop's run linearised, all rows at once: the fed-back terms are computed from the finished run (a
    row's regressors read only values estimated before it), then eqs. 7-13 and their derivatives along the run."""
    u_all, fb = plan
    u = u_all.copy()
    if fb:
        u[:, [j for j, _ in fb]] = narx_design({**signals, **sim}, RegressorSpec(o, tuple(t for _, t in fb)), start)
    z = net.transform(u)
    phi = validities(z, net.tree)
    f = net.theta[:, 0] + z @ net.theta[:, 1:].T  # (N, M): every local model's output (eq. 2)
    split_axes = set(net.tree.feature.tolist())
    ks = np.arange(start, n)
    clipped = saturated[start:]
    feed = np.zeros((len(ks), len(fb)))
    for i, (j, t) in enumerate(fb):  # own lags only: a product term may not contain its own output
        d = phi @ net.theta[:, 1 + j]
        if j in split_axes:
            d = d + np.einsum("nm,nm->n", validity_gradient(z, net.tree, j, phi), f)
        feed[:, i] = np.where(clipped | (ks - t.lag < start), 0.0, d / net.scale[j])
    return _linearisation(phi, z, feed, fb, clipped)


def _scheduled_recursion(networks, plans, sim, est, sat, limits, start, n) -> None:
    """The step loop's run where fed-back values schedule a network (plain terms, no correction): everything the
    fed-back values do not touch is computed for all rows at once (the splits on measured axes, eq. 13; each local
    model's output without its fed-back terms, eq. 2), and each row adds only the rest, on Python floats: the
    splits on fed-back axes, the validities' products along their paths (eqs. 7-11) and the blend (eq. 1). The
    same numbers as the step loop to rounding."""
    hist = {o: sim[o].tolist() for o in plans}
    flags = {o: [False] * (n - start) for o in plans}
    runs = []
    for o, (u, fb) in plans.items():
        net = networks[o]
        tree = net.tree
        z = net.transform(u)
        cols = [j for j, _ in fb]
        known = split_columns(tree, z)  # [psi, 1 - psi, 1] of every split, the measured axes' final
        zm = z.copy()
        zm[:, cols] = 0.0
        base = net.theta[:, 0] + zm @ net.theta[:, 1:].T  # (N, M): the local models without their fed-back terms
        read = [(t.signal, t.lag, float(net.offset[j]), float(net.scale[j])) for j, t in fb]
        fed = [(int(i), cols.index(int(a)), float(tree.steepness[i]), float(tree.center[i]))
               for i, a in enumerate(tree.feature) if int(a) in cols]
        pad = 2 * tree.n_splits
        paths = [[c for c in path if c != pad] for path in tree.paths.tolist()]
        runs.append((o, known.tolist(), base.tolist(), read, fed, tree.n_splits, paths,
                     net.theta[:, 1:][:, cols].tolist()))
    tanh = math.tanh
    for k in range(start, n):
        r = k - start
        for o, known, base, read, fed, n_splits, paths, slopes in runs:
            zf = [(hist[sig][k - lag] - off) / sc for sig, lag, off, sc in read]
            row = known[r][:]
            for i, pos, steep, center in fed:
                psi = 0.5 * (1.0 + tanh(0.5 * (steep * (zf[pos] - center))))
                row[i], row[n_splits + i] = psi, 1.0 - psi
            v = 0.0
            for path, f, slope in zip(paths, base[r], slopes):
                w = 1.0
                for c in path:
                    w *= row[c]
                for a, zj in zip(slope, zf):
                    f += a * zj
                v += w * f
            v, flags[o][r] = saturate(v, limits[o][0][r], limits[o][1][r])
            hist[o][k] = v
    for o in plans:
        sim[o][start:] = est[o][start:] = hist[o][start:]
        sat[o][start:] = flags[o]


def _corrected(o, v, reader, sim, value_of, signals, k, var) -> tuple[float, float]:
    """Row ``k``'s estimate ``v`` of ``o`` corrected by its reader's residual, and the variance of its error after
    the update (:func:`online_lmn.observer.updated`; ``var``: the row before's). The reader's network at ``v +- EPS``,
    for a fed-back correction with every value of ``o`` it reads moved by ``+- EPS``."""
    correction, net, spec = reader
    at = []
    sim[o][k] = v
    for step in (EPS, -EPS):
        if correction.fed_back:
            def read(sig, lag, step=step):
                return value_of(sig, lag) + (step if sig == o else 0.0)
        else:
            sim[o][k], read = v + step, value_of
        at.append(net.predict_one(np.array([term_value(t, read) for t in spec.terms])))
    return updated(v, at[0], at[1], float(signals[correction.reader][k]), correction, correction.predicted_var(var))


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
        coef[o] = (c, b, [(sig, lag) for _, sig, lag in fb], phi, z)
    first = start
    if len(coef) == 1:  # one free output: solved at once up to the first row that leaves its bounds
        o = next(iter(coef))
        first = _solve_unsaturated(o, coef[o], sim[o], limits[o], start, n)
        est[o][start:first] = sim[o][start:first]
    if first < n:  # from there on row by row, on Python floats and lists (numpy's scalar arithmetic, without its cost)
        hist = {o: sim[o].tolist() for o in coef}
        rows = {o: (c.tolist(), b.tolist(), fb) for o, (c, b, fb, _, _) in coef.items()}
        flags = {o: [False] * (n - start) for o in coef}
        for k in range(first, n):
            r = k - start
            for o, (c, b, fb) in rows.items():
                v = c[r]
                br = b[r]
                for i, (sig, lag) in enumerate(fb):
                    v += br[i] * hist[sig][k - lag]
                v, flags[o][r] = saturate(v, limits[o][0][r], limits[o][1][r])
                hist[o][k] = v
        for o in coef:
            sim[o][first:] = est[o][first:] = hist[o][first:]
            sat[o][first:] = flags[o][first - start:]
    if linearise is None:
        return None
    net = networks[linearise]
    _, b, fb, phi, z = coef[linearise]
    z = z.copy()
    ks = np.arange(start, n)
    feed = np.array(b, dtype=float).reshape(len(ks), -1)  # a copy
    clipped = sat[linearise][start:]
    for i, (j, t) in enumerate(plans[linearise][1]):
        z[:, j] = (sim[t.signal][ks - t.lag] - net.offset[j]) / net.scale[j]
        feed[:, i] = np.where(clipped | (ks - t.lag < start), 0.0, feed[:, i])
    return _linearisation(phi, z, feed, plans[linearise][1], clipped)


def _solve_unsaturated(o, coef, y, limits, start, n) -> int:
    """The recursion ``y(k) = c(k) + sum_j b_j(k) y(k - lag_j)`` of one free output ``o`` whose fed-back terms are
    its own lags, solved for every row at once as the lower triangular, banded system it is (LAPACK's ``dtbtrs``:
    forward substitution, band width the largest lag; the measured rows before ``start`` move to the right-hand
    side). Writes the estimates into ``y`` (which holds the measured initial conditions) up to the first row outside
    its bounds (or not finite) and returns that row, from which the caller goes on row by row; the same numbers as
    the row-by-row loop to rounding."""
    c, b, fb, _, _ = coef
    rows = n - start
    if rows <= 0 or any(sig != o for sig, _ in fb):
        return start
    from scipy.linalg.lapack import dtbtrs

    rhs = np.array(c, dtype=float)
    width = max([lag for _, lag in fb], default=0)
    band = np.zeros((width + 1, rows))  # lower band storage: band[d, j] = A[j + d, j]
    band[0] = 1.0
    for i, (_, lag) in enumerate(fb):
        known = min(lag, rows)  # rows whose value lag back is a measured initial condition
        rhs[:known] += b[:known, i] * y[start - lag:start - lag + known]
        if lag < rows:
            band[lag, :rows - lag] -= b[lag:, i]
    x, info = dtbtrs(band, rhs[:, None], uplo="L", diag="U")
    x = x[:, 0]
    lo, hi = np.asarray(limits[0], dtype=float), np.asarray(limits[1], dtype=float)
    outside = np.flatnonzero(~((x >= lo) & (x <= hi))) if info == 0 else np.array([0])
    good = int(outside[0]) if outside.size else rows
    y[start:start + good] = x[:good]
    return start + good


def _linearisation(phi, z, feed, fb, clipped) -> Linearisation:
    x = np.column_stack([np.ones(len(z)), z]) if len(z) else np.zeros((0, z.shape[1] + 1 if z.ndim == 2 else 1))
    return Linearisation(phi, x, feed, tuple(t.lag for _, t in fb), np.asarray(clipped, dtype=bool).copy())
