"""The online tick's arithmetic as compiled loops: the same numbers as the numpy code, without its per-call cost.

At the online learner's sizes (a handful of leaves, some fifteen parameters each) numpy spends its time entering
and leaving calls, not computing: a tick is some sixty calls of about 1.5 us each. These kernels do the same
arithmetic in five compiled loops when numba is installed (``pip install 'online-lmn[fast]'``); without it, with
``ONLINE_LMN_COMPILED=0`` in the environment, or with a numba that fails to compile them (:func:`enabled`), the
numpy code runs, so the in-vehicle runtime needs nothing beyond numpy. Both give the same estimates, flags and
learned state to rounding (``tests/test_kernels.py``).

- :func:`regressors`: :meth:`NetworkStack.regressors <online_lmn.stack.NetworkStack.regressors>` (every network's
  scaled regressors from the lag buffer);
- :func:`forward`: :meth:`NetworkStack.forward <online_lmn.stack.NetworkStack.forward>` (eqs. 1, 2, 7-13);
- :func:`network_outputs`: :meth:`NetworkStack.outputs_of <online_lmn.stack.NetworkStack.outputs_of>` (one
  network's output at a few rows: the virtual-sensor correction's two evaluations, :mod:`online_lmn.observer`);
- :func:`rls`: :func:`online_lmn.rls.rls_step` followed by the stability test of the updated leaves
  (:func:`online_lmn.stability.unstable_rows`) and the projection of an unstable one
  (:func:`online_lmn.stability.project_posterior`), for autoregressive orders up to 2 (every preset);
- :func:`excitation`: :class:`~online_lmn.excitation.ExcitationMonitor`'s update and test.

The functions here are plain Python (they run, slowly, without numba); :func:`compiled` gives them compiled,
once per machine and cached next to the module (numba's ``cache=True``), loaded and run once on a learner's
construction, so that no tick waits for the compiler. Nothing here does I/O beyond that cache.
"""

from __future__ import annotations

import importlib.util
import logging
import math
import os
from types import SimpleNamespace

import numpy as np

from .stability import _CUSHION, _TOL

__all__ = ["available", "enabled", "compiled", "regressors", "forward", "network_outputs", "rls", "excitation",
           "MAX_ORDER"]

MAX_ORDER = 2  # the AR orders :func:`rls` projects in closed form

_HAVE_NUMBA = importlib.util.find_spec("numba") is not None  # imported only when a learner uses it (it is heavy)
_COMPILED: SimpleNamespace | None = None
_FAILED: str | None = None  # why numba could not give the kernels, once it has failed
log = logging.getLogger(__name__)


def available() -> bool:
    """numba is installed."""
    return _HAVE_NUMBA


def enabled() -> bool:
    """The compiled kernels are used: numba is installed, ``ONLINE_LMN_COMPILED`` is not ``0`` (read at each
    learner's construction, so a test or a user can compare the two implementations in one process) and the
    kernels compile (or load from the cache). A numba that fails (an incompatible numpy, a broken install) is
    logged once as a warning, and the numpy code runs."""
    if not _HAVE_NUMBA or os.environ.get("ONLINE_LMN_COMPILED", "1") == "0":
        return False
    return _load() is not None


def compiled() -> SimpleNamespace:
    """The kernels compiled (numba's ``njit``, cached on disk), loaded and warmed up on the first call: the
    namespace's ``regressors``, ``forward``, ``network_outputs``, ``rls`` and ``excitation`` are this module's
    functions of those names, compiled. Only for a caller that :func:`enabled` said yes to."""
    ns = _load()
    if ns is None:
        raise RuntimeError(f"the compiled kernels are not available: {_FAILED or 'numba is not installed'}")
    return ns


def _compile() -> SimpleNamespace:
    from numba import njit
    ns = SimpleNamespace(**{f.__name__: njit(cache=True)(f)
                            for f in (regressors, forward, network_outputs, rls, excitation)})
    _warm_up(ns)
    return ns


def _load() -> SimpleNamespace | None:
    global _COMPILED, _FAILED
    if _COMPILED is None and _FAILED is None and _HAVE_NUMBA:
        try:
            _COMPILED = _compile()
        except Exception as err:  # noqa: BLE001 - any failure of the optional accelerator falls back to numpy
            _FAILED = f"{type(err).__name__}: {err}"
            log.warning("numba could not compile the online tick's kernels (%s); the numpy code runs", _FAILED)
    return _COMPILED


def regressors(flat, first, prod_term, prod_pos, prod_neg, absolute, offset, scale, v_min, term_net, z,
               margin):  # pragma: no cover
    """``z_all`` of :meth:`NetworkStack.regressors`, written into ``z``: each term's first factor, times its
    further factors (a quotient's divisor floored at ``v_min``), absolute values where asked, scaled. Returns the
    networks with a term outside the training range widened by ``margin`` (``z < -margin`` or ``z > 1 + margin``)
    as bits (``1 << network``; 0: none)."""
    for t in range(first.size):
        z[t] = flat[first[t]]
    for k in range(prod_term.size):
        v = flat[prod_pos[k]]
        z[prod_term[k]] *= 1.0 / max(v, v_min) if prod_neg[k] else v
    for t in absolute:
        z[t] = abs(z[t])
    outside = 0
    for t in range(first.size):
        z[t] = (z[t] - offset[t]) / scale[t]
        if z[t] < -margin or z[t] > 1.0 + margin:
            outside |= 1 << term_net[t]
    return outside


def forward(z, feature, center, steepness, paths, leaf_x, theta, leaf_net, phi, x, f, y_hat):  # pragma: no cover
    """``phi, x, f, y_hat`` of :meth:`NetworkStack.forward`, written into those arrays: the splitting functions
    (eq. 13, written with tanh as :func:`online_lmn.network.validities` does), each leaf's validity as the product
    along its path (eqs. 7-11), its regressor ``[1, z]`` in the stacked layout, its local output (eq. 2) and the
    blend (eq. 1)."""
    j = feature.size
    cols = np.empty(2 * j + 1)
    for s in range(j):
        psi = 0.5 * (1.0 + math.tanh(0.5 * (steepness[s] * (z[feature[s]] - center[s]))))
        cols[s] = psi
        cols[j + s] = 1.0 - psi
    cols[2 * j] = 1.0
    m, q = theta.shape
    y_hat[:] = 0.0
    n_z = z.size
    for i in range(m):
        v = 1.0
        for d in range(paths.shape[1]):
            v *= cols[paths[i, d]]
        phi[i] = v
        acc = 0.0
        for s in range(q):
            c = leaf_x[i, s]  # index into [1, z, 0]
            xv = 1.0 if c == 0 else (z[c - 1] if c <= n_z else 0.0)
            x[i, s] = xv
            acc += xv * theta[i, s]
        f[i] = acc
        y_hat[leaf_net[i]] += v * acc


def network_outputs(z_rows, feature, center, steepness, paths, leaf_x, theta, leaf_net, net,
                    out):  # pragma: no cover
    """Network ``net``'s output (eq. 1) at each row of ``z_rows`` (n, all networks' scaled regressors), written
    into ``out`` (n,): :func:`forward`'s arithmetic for that network's leaves alone, in one call for every row."""
    j = feature.size
    cols = np.empty(2 * j + 1)
    m, q = theta.shape
    n_z = z_rows.shape[1]
    for r in range(z_rows.shape[0]):
        for s in range(j):
            psi = 0.5 * (1.0 + math.tanh(0.5 * (steepness[s] * (z_rows[r, feature[s]] - center[s]))))
            cols[s] = psi
            cols[j + s] = 1.0 - psi
        cols[2 * j] = 1.0
        y = 0.0
        for i in range(m):
            if leaf_net[i] != net:
                continue
            v = 1.0
            for d in range(paths.shape[1]):
                v *= cols[paths[i, d]]
            acc = 0.0
            for s in range(q):
                c = leaf_x[i, s]  # index into [1, z, 0]
                xv = 1.0 if c == 0 else (z_rows[r, c - 1] if c <= n_z else 0.0)
                acc += xv * theta[i, s]
            y += v * acc
        out[r] = y


def rls(theta, p, x, measured, f, y_hat, blended, phi, learn, threshold, forgetting, r, trace_max, ar_inv, ar_scale,
        used, n_used, rho, leaf_net, n_nets, lambda_, innovation_, n_updates_, status):  # pragma: no cover
    """:meth:`LeafEstimators.update <online_lmn.leaves.LeafEstimators.update>`: of the active leaves (validity
    ``phi >= threshold``, in a network that may ``learn``), the error of their network's ``measured`` output
    against the prediction (the leaf's own output ``f``, or where ``blended`` its network's ``y_hat``), the
    forgetting ``1 - (1 - forgetting) Phi_i``, one RLS step
    (:func:`online_lmn.rls.rls_step`: the update, the trace bound), the finite check (one leaf with a non-finite
    result discards its network's update), the stability test of the AR part (orders 1 and 2, the triangle of
    :func:`online_lmn.stability.is_stable`) and the projection of an unstable one
    (:func:`online_lmn.stability.project_posterior`); ``lambda_``, ``innovation_`` and ``n_updates_`` of the
    updated leaves are written in place, and so are ``theta`` and ``p`` (a discarded leaf gets its own back). A
    leaf's arithmetic runs up to its last ``used`` slot (``n_used``, per leaf; the stacked layout's padding after it
    has ``x = 0`` and rows and columns of ``P`` that are 0, which the update leaves as they are): the same numbers,
    without it.

    ``status`` receives per leaf: 0 not updated (inactive, or its error not finite), 1 updated, 2 updated and
    projected back to stability, 3 a non-finite result, 4 discarded with its network. Returns the number of
    leaves updated (status 1 or 2), of leaves with a non-finite result (3) and of leaves projected (2), and the
    networks with such leaves, as bits (network k: bit k): those whose update was discarded, and those with a leaf
    projected."""
    m, q = theta.shape
    order = ar_inv.shape[1]
    th, pn = theta, p  # updated in place; the old values of each updated leaf kept until its network is known good
    th_old = np.empty((m, q))
    p_old = np.empty((m, q, q))
    status[:] = 0
    lam_new = np.ones(m)
    err = np.zeros(m)
    bad_net = np.zeros(n_nets, dtype=np.bool_)
    px = np.empty(q)
    for i in range(m):
        if not learn[leaf_net[i]] or not phi[i] >= threshold:
            continue
        e = measured[leaf_net[i]] - (y_hat[leaf_net[i]] if blended[i] else f[i])
        if not math.isfinite(e):  # never expected (an active leaf's output is measured)
            continue
        wi = phi[i]
        lam = 1.0 - (1.0 - forgetting) * wi
        lam_new[i], err[i] = lam, e
        # up to the leaf's last slot alone: the padding after it has x = 0 and rows and columns of P that are 0,
        # which the update keeps (so do unused slots before it, which the loops run over)
        n = n_used[i]
        s = 0.0
        for a in range(n):
            th_old[i, a] = th[i, a]
            acc = 0.0
            for b in range(n):
                v = pn[i, a, b]
                p_old[i, a, b] = v
                acc += v * x[i, b]
            px[a] = acc
            s += x[i, a] * acc
        g = wi / (wi * s + r[i] * lam)
        ge = g * e
        inv_lam = 1.0 / lam
        tr = 0.0
        nan = 0.0  # the sum of v - v over the results: 0 where all are finite, NaN where one is not
        for a in range(n):
            t = th_old[i, a] + px[a] * ge
            th[i, a] = t
            nan += t - t
            for b in range(n):
                v = (px[a] * px[b] * (-g) + p_old[i, a, b]) * inv_lam
                pn[i, a, b] = v
                nan += v - v
            tr += pn[i, a, a]
        finite = nan == 0.0
        if finite and tr > trace_max[i]:  # (a finite P scaled by a factor in (0, 1) stays finite)
            c = trace_max[i] / tr
            for a in range(n):
                for b in range(n):
                    pn[i, a, b] *= c
        if not finite:
            status[i] = 3
            bad_net[leaf_net[i]] = True
            continue
        status[i] = 1
        if order == 0:
            continue
        a1 = th[i, 1] * ar_inv[i, 0]
        rh = rho[i]
        if order == 1:
            if abs(a1) <= rh + _TOL:
                continue
            radius = abs(a1)
            a2 = 0.0
        else:
            a2 = th[i, 2] * ar_inv[i, 1]
            if abs(a2) <= rh * rh + _TOL and abs(a1) <= rh - a2 / rh + _TOL:
                continue
            disc = a1 * a1 + 4.0 * a2
            if disc >= 0.0:
                root = math.sqrt(disc)
                radius = max(abs(a1 + root), abs(a1 - root)) / 2.0
            else:
                radius = math.sqrt(abs(a2))
        # project_posterior: the poles scaled by one factor onto the disc, the other parameters to their
        # conditional mean under N(theta, P) given the new AR part
        c = rh * (1.0 - _CUSHION) / radius
        has1 = ar_inv[i, 0] != 0.0
        has2 = order == 2 and ar_inv[i, 1] != 0.0
        t1 = a1 * c * ar_scale[i, 0]
        t2 = a2 * c * c * ar_scale[i, 1] if has2 else 0.0
        d1 = t1 - th[i, 1] if has1 else 0.0
        d2 = t2 - th[i, 2] if has2 else 0.0
        if has1 and has2:
            p11, p12, p21, p22 = pn[i, 1, 1], pn[i, 1, 2], pn[i, 2, 1], pn[i, 2, 2]
            det = p11 * p22 - p12 * p21
            w1 = (p22 * d1 - p12 * d2) / det
            w2 = (p11 * d2 - p21 * d1) / det
        elif has1:
            w1, w2 = d1 / pn[i, 1, 1], 0.0
        else:
            w1, w2 = 0.0, d2 / pn[i, 2, 2]
        for a in range(q):
            if used[i, a] and not ((a == 1 and has1) or (a == 2 and has2)):
                th[i, a] += pn[i, a, 1] * w1 + (pn[i, a, 2] * w2 if order == 2 else 0.0)
        if has1:
            th[i, 1] = t1
        if has2:
            th[i, 2] = t2
        status[i] = 2
    n_updated = n_bad = n_projected = rejected_bits = projected_bits = 0
    for i in range(m):
        if status[i] == 0:
            continue
        if bad_net[leaf_net[i]]:  # discarded: the leaf keeps its parameters and covariance
            if status[i] == 3:
                n_bad += 1
            else:
                status[i] = 4
            rejected_bits |= 1 << leaf_net[i]
            n = n_used[i]
            for a in range(n):
                th[i, a] = th_old[i, a]
                for b in range(n):
                    pn[i, a, b] = p_old[i, a, b]
        else:
            if status[i] == 2:
                n_projected += 1
                projected_bits |= 1 << leaf_net[i]
            lambda_[i] = lam_new[i]
            innovation_[i] = err[i]
            n_updates_[i] += 1
            n_updated += 1
    return n_updated, n_bad, n_projected, rejected_bits, projected_bits


def excitation(z_all, idx, mean, var, lam, group, threshold, update, excited):  # pragma: no cover
    """:meth:`ExcitationMonitor.update <online_lmn.excitation.ExcitationMonitor.update>` in place with the sample
    ``z_all[idx]`` (when ``update``), then :meth:`~online_lmn.excitation.ExcitationMonitor.excited` into
    ``excited`` (per group), signal j counting towards group ``group[j]``."""
    if update:
        for j in range(idx.size):
            d = z_all[idx[j]] - mean[j]
            mean[j] = mean[j] + (1.0 - lam) * d
            var[j] = lam * (var[j] + (1.0 - lam) * d * d)
    total = np.zeros(excited.size)
    for j in range(var.size):
        total[group[j]] += var[j]
    for g in range(excited.size):
        excited[g] = total[g] >= threshold


def _warm_up(k: SimpleNamespace) -> None:
    """Compile (or load from the cache) the kernels for the types the learner passes, so that no tick waits."""
    ip = np.zeros(1, dtype=np.intp)
    z = np.zeros(1)
    k.regressors(np.zeros(2), ip, ip[:0], ip[:0], np.zeros(0, dtype=np.bool_), ip[:0], np.zeros(1), np.ones(1), 1.0,
                 ip, z, 0.1)
    one, yes = np.ones(1), np.ones(1, dtype=np.bool_)
    k.forward(z, ip[:0], np.zeros(0), np.zeros(0), np.zeros((1, 1), dtype=np.intp), np.zeros((1, 1), dtype=np.intp),
              np.zeros((1, 1)), ip, np.zeros(1), np.zeros((1, 1)), np.zeros(1), np.zeros(1))
    k.network_outputs(np.zeros((2, 1)), ip[:0], np.zeros(0), np.zeros(0), np.zeros((1, 1), dtype=np.intp),
                      np.zeros((1, 1), dtype=np.intp), np.zeros((1, 1)), ip, 0, np.zeros(2))
    k.rls(np.zeros((1, 3)), np.eye(3)[None].copy(), np.ones((1, 3)), one, one, one, yes, one, yes, 0.01, 0.995, one,
          one, np.ones((1, 2)), np.ones((1, 2)), np.ones((1, 3), dtype=np.bool_), np.full(1, 3, dtype=np.intp), one,
          ip, 1, np.ones(1), np.ones(1), np.zeros(1, np.int64), np.zeros(1, np.int8))
    k.excitation(one, ip, np.ones(1), np.ones(1), 0.995, ip, 1e-4, True, np.zeros(1, dtype=np.bool_))
