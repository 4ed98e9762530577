"""Fit speed of the HBT against the MLP baseline, and the HBT's growth with data size.

Run: ``python bench/fit_speed.py`` (needs the ``report`` extra for the MLP).

1. Ratio: the fit of all three networks, by the HBT alone (``training="one-step"``, the paper's method) and trained
   for free run (``training="simulation"``, the default: HBT plus output-error refinement), against the MLP fit
   (``online_lmn.baselines.MLPIdentifier``, the demo's MLP) on the same rows, the default data's 1750 training rows,
   both regressor presets; best of ``--repeat`` runs each, measured in the same run. (The paper reports its LMN
   1.16x faster than its MLP.)
2. Scaling: fit time and peak traced memory (tracemalloc; numpy reports its buffers to it) of the three networks at
   2.5k, 25k and 250k rows, both trainings. The rows are copies of the default drive's noise-free signals, each copy
   with its own sensor noise (a 250k-row simulation would take minutes; the fit does not care where the rows come
   from). Output-error training works on at most 6k rows (evenly spaced 150 s free runs), so its cost levels off.
3. Free run: output-error training runs each output's virtual sensor over the training rows, linearised, at every
   iteration (``online_lmn.noe``). Its fast paths (``online_lmn.freerun``: the banded solve of a network linear in
   its fed-back lags, the scheduled recursion of one they schedule) against the general step loop
   (``vectorise=False``), and the sensitivity recursion as one banded solve against the row-by-row loop it
   replaced (kept here as the baseline), per output; then the whole fit (extended preset, trained for free run)
   with output-error training's free run forced onto the step loop and its sensitivities onto the row loop,
   against the fit as it ships. Best of ``--repeat`` each, measured in the same run.
4. The single-track baselines' discretisation: the closed form (``online_lmn.singletrack.zoh_exponential``) against
   the scaling and squaring of a Taylor series it replaced (``expm_batch``, still its fallback), for the training
   rows at once (the offline model's free run, at every evaluation of its fit) and for the filter's two matrices of
   a tick; then the offline model's fit and the filter's seeding (``q_scale="auto"``: the training drive under four
   scales) with the Taylor series patched back in, against both as they ship. Best of ``--repeat`` each.
"""

from __future__ import annotations

import argparse
import functools
import time
import tracemalloc
from unittest import mock

import numpy as np
import pandas as pd

import online_lmn
import online_lmn.noe
import online_lmn.singletrack
import online_lmn.singletrack_ekf
from online_lmn.baselines import MLPIdentifier, SingleTrack, SingleTrackEKF
from online_lmn.freerun import free_run
from online_lmn.studies import split_train_test
from online_lmn.schema import SAMPLE_PERIOD
from online_lmn.simulator import NOISE_STD


def best_time(fn, repeat):
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def big_drive(n_rows, clean, seed=0):
    reps = int(np.ceil(n_rows / len(clean)))
    rng = np.random.default_rng(seed)
    parts = []
    for r in range(reps):
        part = clean.copy()
        for c, sd in NOISE_STD.items():
            part[c] = part[c] + rng.normal(0, sd, len(part))
        parts.append(part)
    df = pd.concat(parts, ignore_index=True).iloc[:n_rows].copy()
    df["t"] = np.round(np.arange(n_rows) * 0.1, 6)
    return df


def sensitivities_by_row(lin) -> np.ndarray:
    """The sensitivity recursion row by row in Python, as ``online_lmn.noe.sensitivities`` computed it before it
    became one banded solve: the baseline of section 3."""
    n, m = lin.phi.shape
    q = lin.x.shape[1]
    s = (lin.phi[:, :, None] * lin.x[:, None, :]).reshape(n, m * q)
    s[lin.saturated] = 0.0
    for k in range(n):
        row = s[k]
        for i, lag in enumerate(lin.lags):
            d = lin.feedback[k, i]
            if d != 0.0 and k >= lag:
                row += d * s[k - lag]
    return s


def free_run_section(train, repeat):
    print("\n3. Free run and sensitivities as output-error training runs them: the training rows of the default data,"
          f" extended preset; best of {repeat}")
    ident = online_lmn.VehicleIdentifier("extended").fit(train)
    sig = {c: train[c].to_numpy(float) for c in ("slip_fl", "slip_fr", "steer", "vx", "ay", "yaw_rate")}
    start = max(spec.max_lag for spec in ident.specs_.values())
    print(f"{'output':<9} {'path':<10} {'step loop ms':>13} {'fast ms':>8} {'ratio':>6}   {'row loop ms':>12} "
          f"{'banded ms':>10} {'ratio':>6}")
    for o in ("vx", "ay", "yaw_rate"):
        net, spec = ident.networks_[o], ident.specs_[o]

        def run(vectorise, o=o, net=net, spec=spec):
            return free_run({o: net}, {o: spec}, sig, (o,), start, ident.bounds_, linearise=o, vectorise=vectorise)
        scheduled = any(t.signal == o and j in set(net.tree.feature.tolist()) for j, t in enumerate(spec.terms))
        t_slow, t_fast = best_time(lambda: run(False), repeat), best_time(lambda: run(True), repeat)
        lin = run(True).linearisation
        t_row = best_time(lambda lin=lin: sensitivities_by_row(lin), repeat)
        t_band = best_time(lambda lin=lin: online_lmn.noe.sensitivities(lin), repeat)
        print(f"{o:<9} {'scheduled' if scheduled else 'linear':<10} {t_slow * 1e3:>13.2f} {t_fast * 1e3:>8.2f} "
              f"{t_slow / t_fast:>5.1f}x   {t_row * 1e3:>12.2f} {t_band * 1e3:>10.2f} {t_row / t_band:>5.1f}x")
    slow = functools.partial(free_run, vectorise=False)
    with mock.patch.object(online_lmn.noe, "free_run", slow), \
            mock.patch.object(online_lmn.noe, "sensitivities", sensitivities_by_row):
        t_before = best_time(lambda: online_lmn.VehicleIdentifier("extended").fit(train), repeat)
    t_now = best_time(lambda: online_lmn.VehicleIdentifier("extended").fit(train), repeat)
    print(f"   the fit: {t_before:.2f} s on the step loop and the row loop, {t_now:.2f} s as it ships "
          f"({t_before / t_now:.1f}x)")


def single_track_section(train, repeat):
    print(f"\n4. The single-track baselines' discretisation, the training rows of the default data; best of {repeat}")
    st_mod, ekf_mod = online_lmn.singletrack, online_lmn.singletrack_ekf
    st = SingleTrack().fit(train)
    p = [st.params_[k] for k in st_mod.PARAMETERS]
    rows = st_mod.continuous_matrices(p, train["vx"].to_numpy(float)) * SAMPLE_PERIOD
    print(f"{'matrices':<28} {'Taylor series ms':>17} {'closed form ms':>15} {'ratio':>6}")
    for label, m in ((f"{len(rows)} rows (offline model)", rows), ("2 (the filter's tick)", rows[:2])):
        t_old = best_time(lambda m=m: st_mod.expm_batch(m), 20 * repeat)
        t_new = best_time(lambda m=m: st_mod.zoh_exponential(m), 20 * repeat)
        print(f"{label:<28} {t_old * 1e3:>17.3f} {t_new * 1e3:>15.3f} {t_old / t_new:>5.1f}x")

    def fits():
        t_fit = best_time(lambda: SingleTrack().fit(train), repeat)
        model = SingleTrack().fit(train)
        return t_fit, best_time(lambda: SingleTrackEKF().seed(model, train), repeat)
    with mock.patch.object(st_mod, "zoh_exponential", st_mod.expm_batch), \
            mock.patch.object(ekf_mod, "zoh_exponential", st_mod.expm_batch):
        taylor = fits()
    for label, (t_fit, t_seed) in (("Taylor series", taylor), ("closed form (as it ships)", fits())):
        print(f"   {label:<26} SingleTrack.fit {t_fit:.2f} s, SingleTrackEKF.seed {t_seed:.2f} s")


def lmn_vs_mlp(train, repeat):
    print(f"1. LMN vs MLP fit, {len(train)} training rows of the default data, three networks, best of {repeat}")
    print(f"{'preset':<9} {'HBT s':>8} {'+NOE s':>8} {'MLP s':>8} {'MLP/HBT':>8} {'MLP/+NOE':>9}   leaves (+NOE)")
    for preset in ("paper", "extended"):
        one = online_lmn.VehicleIdentifier(preset, training="one-step")
        t_one = best_time(lambda m=one: m.fit(train), repeat)
        sim = online_lmn.VehicleIdentifier(preset, training="simulation")
        t_sim = best_time(lambda m=sim: m.fit(train), repeat)
        mlp = MLPIdentifier(preset)
        t_mlp = best_time(lambda mlp=mlp: mlp.fit(train), repeat)
        leaves = {k: v.n_leaves for k, v in sim.networks_.items()}
        print(f"{preset:<9} {t_one:>8.4f} {t_sim:>8.3f} {t_mlp:>8.3f} {t_mlp / t_one:>7.0f}x {t_mlp / t_sim:>8.2f}x   "
              f"{leaves}")
    print(f"   MLP: {MLPIdentifier().describe()}")


def scaling(sizes, repeat):
    print("\n2. Fit of the three networks (extended preset) against data size")
    clean = online_lmn.simulate(2500, seed=0, scenario="default", noise=False)
    print(f"{'training':<10} {'rows':>8} {'fit s':>8} {'s / 1k rows':>12} {'peak MiB':>9} {'MiB / 1k rows':>14}"
          "   leaves")
    for training in ("one-step", "simulation"):
        for n in sizes:
            data = big_drive(n, clean)
            ident = online_lmn.VehicleIdentifier("extended", training=training)
            t = best_time(lambda ident=ident, data=data: ident.fit(data), 1 if n > 50000 else repeat)
            tracemalloc.start()
            online_lmn.VehicleIdentifier("extended", training=training).fit(data)
            _, peak = tracemalloc.get_traced_memory()
            tracemalloc.stop()
            leaves = {k: v.n_leaves for k, v in ident.networks_.items()}
            per_k = t / (n / 1000)
            mem = peak / 2**20
            print(f"{training:<10} {n:>8} {t:>8.3f} {per_k:>12.5f} {mem:>9.1f} {mem / (n / 1000):>14.3f}   {leaves}")
    print("   linear growth shows as a constant 's / 1k rows' and 'MiB / 1k rows' (leaves may grow with more data)")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--sizes", default="2500,25000,250000")
    ap.add_argument("--sections", default="1,2,3,4", help="which sections to run, e.g. 3,4")
    args = ap.parse_args(argv)
    sections = {int(x) for x in args.sections.split(",")}

    df = online_lmn.load_default_dataset()
    train, _ = split_train_test(df)
    if 1 in sections:
        lmn_vs_mlp(train, args.repeat)
    if 2 in sections:
        scaling([int(x) for x in args.sizes.split(",")], args.repeat)
    if 3 in sections:
        free_run_section(train, args.repeat)
    if 4 in sections:
        single_track_section(train, args.repeat)


if __name__ == "__main__":
    main()
