"""Latency of one online tick, and memory over a million ticks.

Run: ``python bench/tick_latency.py [--ticks 1000000]``.

1. Median and 99th percentile of one ``OnlineIdentifier.step`` (three networks, estimate + update), at the
   default model sizes (the ``extended`` and ``paper`` presets fitted on the default data's training rows), over
   the default test rows: with the compiled kernels (:mod:`online_lmn.kernels`, the ``[fast]`` extra, numba), with
   the numpy code alone (``ONLINE_LMN_COMPILED=0``), and a straightforward implementation: the same networks'
   validities per network, and a per-leaf loop over filterpy ``KalmanFilter`` objects used as RLS (x = theta,
   F = I, Q = 0, H = x', R = lambda_i / Phi_i, alpha = 1 / sqrt(lambda_i); update then predict), which is what
   the online identifier computes by equation error (``training="one-step"``; the default learner, ``"auto"``, is
   timed below). The three take turns pass by pass over the test rows (each keeps its own state), so that all see
   the same machine: this one's speed drifts by up to 2x within minutes, which the printed probe (10^6 Python
   additions, timed before each preset) shows.
   Then the ticks that learn for free run (:mod:`online_lmn.parallel`: ``training="simulation"``, every network by
   output error; ``"auto"``, the default, the yaw rate's network with a parameter set learned each way, and the
   default error, vx's globally estimated network learning by the blended one) against equation error, and the
   virtual-sensor ticks of the ``extended`` preset (the yaw-rate sensor out, then the vx sensor, ay measured),
   with the corrections of :mod:`online_lmn.observer` and without them, and by the default learner, taking turns
   the same way.
2. Resident memory (``/proc/self/statm``) every 100,000 ticks over ``--ticks`` ticks: flat means bounded state.
"""

from __future__ import annotations

import argparse
import math
import os
import time
from functools import partial

import numpy as np

import online_lmn
from online_lmn import OnlineIdentifier, kernels
from online_lmn.studies import split_train_test
from online_lmn.narx import term_value
from online_lmn.rls import leaf_forgetting
from online_lmn.stability import ARPart, spectral_radius, stability_margins


class FilterpyBaseline:
    """Per-leaf loop over filterpy KalmanFilter objects; estimates and learns like OnlineIdentifier (local error,
    same activity threshold, same forgetting, no excitation gate, the same stability projection after an update:
    the AR part's poles scaled onto the disc, the other parameters to their conditional mean; the same covariance
    resetting, :class:`online_lmn.change.ChangeDetector` on the networks' errors, each filter's P scaled by the
    reset factor up to 100 x its seed's trace)."""

    def __init__(self, ident, forgetting=0.995, threshold=0.01):
        from filterpy.kalman import KalmanFilter
        self.ident, self.lam, self.threshold = ident, forgetting, threshold
        seed = OnlineIdentifier(ident, forgetting=forgetting)
        self.change, self.reset_factor = seed.change_, seed.reset_factor  # (the seed's own, still fresh)
        self.trace_max = {}
        self.filters = {}
        for o in ident.networks_:
            net = ident.networks_[o]
            q = net.n_features + 1
            kfs = []
            for i, (theta, p) in enumerate(zip(net.theta, seed.covariances(o))):
                kf = KalmanFilter(dim_x=q, dim_z=1)
                kf.x = theta.copy()[:, None]
                kf.P = p.copy()
                kf.F = np.eye(q)
                kf.Q = np.zeros((q, q))
                kfs.append(kf)
            self.trace_max[o] = [seed.trace_factor * float(np.trace(kf.P)) for kf in kfs]
            self.filters[o] = kfs
        self.r = {o: ident.noise_var_[o] for o in ident.networks_}
        margins = stability_margins(ident.stability_margin, list(ident.networks_))
        self.ar = {o: (ARPart.from_spec(ident.specs_[o]), 1.0 - margins[o]) for o in ident.networks_}
        self.hist = []

    def _stable(self, kf, net, part, rho):
        theta = kf.x[:, 0]
        a = part.coefficients(theta[None, :], net.scale)[0]
        radius = spectral_radius(a[None, :])[0]
        if part.order == 0 or radius <= rho:
            return
        cols = np.array([1 + j for j in part.columns if j >= 0])
        present = np.array([j >= 0 for j in part.columns])
        target = (a * (rho * (1 - 1e-6) / radius) ** np.arange(1, a.size + 1))[present] * net.scale[cols - 1]
        rest = np.array([i for i in range(theta.size) if i not in set(cols.tolist())])
        new = theta.copy()
        new[cols] = target
        new[rest] += kf.P[np.ix_(rest, cols)] @ np.linalg.solve(kf.P[np.ix_(cols, cols)], target - theta[cols])
        kf.x = new[:, None]

    def step(self, sample):
        lag = self.ident.max_lag_
        self.hist.append(sample)
        self.hist = self.hist[-(lag + 1):]
        out, seen = {}, {}
        if len(self.hist) <= lag:
            return out
        for o, net in self.ident.networks_.items():
            terms = self.ident.specs_[o].terms
            u = np.array([term_value(t, lambda s, lag: self.hist[-1 - lag][s]) for t in terms])
            z = net.transform(u)
            x = np.concatenate([[1.0], z])
            phi = net.validity_one_scaled(z)
            out[o] = sum(p * float(kf.x[:, 0] @ x) for p, kf in zip(phi, self.filters[o]))
            seen[o] = x, phi
        nets = list(self.ident.networks_)
        fired = self.change.observe([sample[o] - out[o] for o in nets], [True] * len(nets), sample["ay"])
        for (o, net), reset in zip(self.ident.networks_.items(), fired):
            x, phi = seen[o]
            kfs = self.filters[o]
            if reset:
                for kf, most in zip(kfs, self.trace_max[o]):
                    kf.P = kf.P * min(self.reset_factor, max(1.0, most / float(np.trace(kf.P))))
            y = sample[o]
            for p, kf in zip(phi, kfs):
                if p < self.threshold:
                    continue
                lam = float(leaf_forgetting(np.array([p]), self.lam)[0])
                kf.H = x[None, :]
                kf.R = np.array([[self.r[o] * lam / p]])
                kf.alpha = 1.0 / math.sqrt(lam)
                kf.update(np.array([[y]]))
                kf.predict()
                self._stable(kf, net, *self.ar[o])
        return out


def time_steps(steps, rows, repeat):
    """Microseconds of each tick of each of ``steps``, taking turns pass by pass over ``rows``."""
    n = len(rows)
    ts = np.empty((len(steps), n * repeat))
    for k in range(repeat):
        for j, step in enumerate(steps):
            for i, r in enumerate(rows):
                t0 = time.perf_counter()
                step(r)
                ts[j, k * n + i] = time.perf_counter() - t0
    return ts * 1e6


def learner(ident, compiled, training="one-step", error="local"):
    """An always-learning OnlineIdentifier (the worst case per tick), with or without the compiled kernels; by
    equation error unless told (``training``) and every leaf by its local error unless told (``error="local"``,
    what the filterpy loop computes; the default ``"auto"`` drives a globally estimated network by the blended
    error)."""
    old = os.environ.get("ONLINE_LMN_COMPILED")
    os.environ["ONLINE_LMN_COMPILED"] = "1" if compiled else "0"
    try:
        return OnlineIdentifier(ident, min_excitation=0.0, training=training, error=error)
    finally:
        if old is None:
            del os.environ["ONLINE_LMN_COMPILED"]
        else:
            os.environ["ONLINE_LMN_COMPILED"] = old


def probe_ms():
    t0 = time.perf_counter()
    s = 0
    for i in range(1_000_000):
        s += i
    return (time.perf_counter() - t0) * 1e3


def rss_mib():
    with open("/proc/self/statm") as fh:
        return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ticks", type=int, default=1_000_000, help="ticks of the memory run (default 1,000,000)")
    ap.add_argument("--repeat", type=int, default=10, help="passes over the test rows for the latency")
    args = ap.parse_args(argv)
    df = online_lmn.load_default_dataset()
    train, test = split_train_test(df)
    rows = test.to_dict("records")
    compiled = kernels.enabled()
    print("1. one tick (three networks, estimate + update), default test rows, microseconds")
    if not compiled:
        print("   the compiled kernels are off (numba not installed: pip install '.[fast]'; or ONLINE_LMN_COMPILED=0; "
              "or numba failed, see the warning): not timed")
    print(f"{'preset':<9} {'leaves':<34} {'compiled median':>15} {'p99':>7} | {'numpy median':>12} {'p99':>7} | "
          f"{'filterpy median':>15} {'p99':>7} | {'speed-up':>8} {'(numpy)':>7} | probe")
    for preset in ("extended", "paper"):
        ident = online_lmn.VehicleIdentifier(preset).fit(train)
        leaves = {o: n.n_leaves for o, n in ident.networks_.items()}
        # compiled (if on), numpy, the filterpy loop: timed, then checked on fresh learners
        makers = ([partial(learner, ident, True)] if compiled else []) + [partial(learner, ident, False),
                                                                          partial(FilterpyBaseline, ident)]
        probe = probe_ms()
        ts = time_steps([make().step for make in makers], rows, args.repeat)
        runs = [make() for make in makers]
        diff = 0.0
        for r in rows:
            *ours, base = (run.step(r) for run in runs)
            if base:
                diff = max(diff, max(abs(e[o].value - base[o]) for e in ours for o in base))
        assert diff < 1e-6, f"the implementations disagree by {diff}"
        med, p99 = np.median(ts, axis=1), np.percentile(ts, 99, axis=1)
        fast = f"{med[0]:>15.1f} {p99[0]:>7.1f}" if compiled else f"{'-':>15} {'-':>7}"
        speed = f"{med[-1] / med[0]:>7.1f}x" if compiled else f"{'-':>8}"
        print(f"{preset:<9} {str(leaves):<34} {fast} | {med[-2]:>12.1f} {p99[-2]:>7.1f} | {med[-1]:>15.1f} "
              f"{p99[-1]:>7.1f} | {speed} {med[-1] / med[-2]:>6.1f}x | {probe:.0f} ms")
    print("   budget: one tick is 100,000 us at 10 Hz; the implementations give the same estimates (checked); the "
          "target: <= 100 us median")

    ident = online_lmn.VehicleIdentifier("extended").fit(train)
    both = "auto"  # the default: the yaw rate both ways (online_lmn.parallel.AUTO)
    print("\n   learning for free run (online_lmn.parallel) against equation error (training='one-step'), extended "
          "preset, every sensor working")
    makers = [partial(learner, ident, compiled, "simulation"), partial(learner, ident, compiled, both, "auto"),
              partial(learner, ident, compiled, "one-step")]
    probe = probe_ms()
    ts = time_steps([make().step for make in makers], rows, args.repeat)
    med, p99 = np.median(ts, axis=1), np.percentile(ts, 99, axis=1)
    kind = "compiled" if compiled else "numpy"
    for name, i in (("every network by output error ('simulation')", 0),
                    ("the default learner (training and error 'auto': the yaw rate both ways)", 1)):
        print(f"   {kind}: {name} median {med[i]:.1f} us (p99 {p99[i]:.1f}), equation error {med[2]:.1f} us "
              f"(p99 {p99[2]:.1f}): {med[i] / med[2]:.2f}x, +{med[i] - med[2]:.1f} us | {probe:.0f} ms")

    plain = online_lmn.VehicleIdentifier.from_dict(ident.to_dict()).set_params(observer=False)
    for out, what in (("yaw_rate", "reported"), ("vx", "fed back")):
        print(f"\n   a virtual-sensor tick (extended preset, the {out} sensor out, ay measured): the correction by "
              f"the ay network's residual (online_lmn.observer, {what}) against none")
        blank = [dict(r, **{out: math.nan}) for r in rows]
        makers = [partial(learner, ident, compiled, "one-step"), partial(learner, plain, compiled, "one-step"),
                  partial(learner, ident, compiled, both, "auto")]
        probe = probe_ms()
        ts = time_steps([make().step for make in makers], blank, args.repeat)
        med, p99 = np.median(ts, axis=1), np.percentile(ts, 99, axis=1)
        print(f"   {kind}: corrected median {med[0]:.1f} us (p99 {p99[0]:.1f}), uncorrected {med[1]:.1f} us "
              f"(p99 {p99[1]:.1f}): {med[0] / med[1]:.2f}x, +{med[0] - med[1]:.1f} us | {probe:.0f} ms")
        print(f"   {kind}: the default learner (training and error 'auto') median "
              f"{med[2]:.1f} us (p99 {p99[2]:.1f}): {med[2] / med[0]:.2f}x the one-step learner's")

    print(f"\n2. resident memory over {args.ticks:,} ticks (extended preset, every network learned both ways: the "
          "largest state)")
    online = learner(ident, compiled, "both")
    t0 = time.perf_counter()
    marks = []
    for k in range(args.ticks):
        online.step(rows[k % len(rows)])
        if k % 100_000 == 0 or k == args.ticks - 1:
            marks.append((k + 1, rss_mib()))
            print(f"   tick {k + 1:>9,}: RSS {marks[-1][1]:7.1f} MiB", flush=True)
    dt = time.perf_counter() - t0
    growth = marks[-1][1] - marks[1][1] if len(marks) > 1 else 0.0
    print(f"   {args.ticks:,} ticks in {dt:.1f} s ({dt / args.ticks * 1e6:.1f} us per tick); "
          f"RSS growth after the first 100k ticks: {growth:+.2f} MiB")


if __name__ == "__main__":
    main()
