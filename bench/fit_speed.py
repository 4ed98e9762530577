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
"""

from __future__ import annotations

import argparse
import time
import tracemalloc

import numpy as np
import pandas as pd

import online_lmn
from online_lmn.baselines import MLPIdentifier
from online_lmn.studies import split_train_test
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


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--sizes", default="2500,25000,250000")
    args = ap.parse_args(argv)

    df = online_lmn.load_default_dataset()
    train, _ = split_train_test(df)
    print(f"1. LMN vs MLP fit, {len(train)} training rows of the default data, three networks, best of {args.repeat}")
    print(f"{'preset':<9} {'HBT s':>8} {'+NOE s':>8} {'MLP s':>8} {'MLP/HBT':>8} {'MLP/+NOE':>9}   leaves (+NOE)")
    for preset in ("paper", "extended"):
        one = online_lmn.VehicleIdentifier(preset, training="one-step")
        t_one = best_time(lambda m=one: m.fit(train), args.repeat)
        sim = online_lmn.VehicleIdentifier(preset, training="simulation")
        t_sim = best_time(lambda m=sim: m.fit(train), args.repeat)
        mlp = MLPIdentifier(preset)
        t_mlp = best_time(lambda mlp=mlp: mlp.fit(train), args.repeat)
        leaves = {k: v.n_leaves for k, v in sim.networks_.items()}
        print(f"{preset:<9} {t_one:>8.4f} {t_sim:>8.3f} {t_mlp:>8.3f} {t_mlp / t_one:>7.0f}x {t_mlp / t_sim:>8.2f}x   "
              f"{leaves}")
    print(f"   MLP: {MLPIdentifier().describe()}")

    print("\n2. Fit of the three networks (extended preset) against data size")
    clean = online_lmn.simulate(2500, seed=0, scenario="default", noise=False)
    print(f"{'training':<10} {'rows':>8} {'fit s':>8} {'s / 1k rows':>12} {'peak MiB':>9} {'MiB / 1k rows':>14}"
          "   leaves")
    for training in ("one-step", "simulation"):
        for n in [int(s) for s in args.sizes.split(",")]:
            data = big_drive(n, clean)
            ident = online_lmn.VehicleIdentifier("extended", training=training)
            t = best_time(lambda ident=ident, data=data: ident.fit(data), 1 if n > 50000 else args.repeat)
            tracemalloc.start()
            online_lmn.VehicleIdentifier("extended", training=training).fit(data)
            _, peak = tracemalloc.get_traced_memory()
            tracemalloc.stop()
            leaves = {k: v.n_leaves for k, v in ident.networks_.items()}
            per_k = t / (n / 1000)
            mem = peak / 2**20
            print(f"{training:<10} {n:>8} {t:>8.3f} {per_k:>12.5f} {mem:>9.1f} {mem / (n / 1000):>14.3f}   {leaves}")
    print("   linear growth shows as a constant 's / 1k rows' and 'MiB / 1k rows' (leaves may grow with more data)")


if __name__ == "__main__":
    main()
