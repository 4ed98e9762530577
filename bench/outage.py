"""How long a virtual sensor can stand in for its sensor: the error against the length of the outage.

Run: ``python bench/outage.py [--seeds 0-4] [--jobs 2] [--out outage.csv]`` (about 7 minutes on this 2-core machine
with the defaults and the drives cached by ``bench/virtual_sensor.py``). Needs ``../shared/real`` beside the
repository for the real logs (skipped with a note otherwise).

Protocol per drive, as in ``bench/virtual_sensor.py`` (whose drives, fits and noise estimates it shares): the
first 70 % fit the LMN (``extended``, its defaults: trained for free run), the single-track model and its filter;
the last 30 % test them. Each output's virtual sensor is scored over consecutive outages of 1, 2, 5, 10 and 30 s
(``score(test, "virtual-sensor", outage=s)``, :mod:`online_lmn.outage`: each outage from the measured rows before
it, the other outputs measured) and over one outage as long as the test part (``whole``, what
``bench/virtual_sensor.py`` scores). The filter meets each outage as both sensors left it. Printed: per output and
outage, the geometric mean over the simulated drives of RMSE / sigma per method, the LMN's ratio to the
single-track model's and to the filter's, and each real log's RMSE / sigma (``~``: sigma estimated from the log).
Drives: the default data, both simulated vehicles, every scenario, the seeds given (checked on, never tuned on),
and the real logs.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from concurrent.futures import ProcessPoolExecutor  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
import virtual_sensor as vsb  # noqa: E402

import online_lmn  # noqa: E402
from online_lmn.baselines import SingleTrack, SingleTrackEKF  # noqa: E402
from online_lmn.simulator import NOISE_STD, SCENARIOS, VEHICLES  # noqa: E402
from online_lmn.studies import split_train_test  # noqa: E402

OUTAGES = (1.0, 2.0, 5.0, 10.0, 30.0, None)
METHODS = ("LMN", "SingleTrack", "SingleTrack-EKF")


def evaluate(name: str, df: pd.DataFrame, drive: str, sigma: dict, real: bool) -> list[dict]:
    train, test = split_train_test(df)
    models = {"LMN": online_lmn.VehicleIdentifier("extended", drive=drive).fit(train),
              "SingleTrack": SingleTrack().fit(train), "SingleTrack-EKF": SingleTrackEKF().fit(train)}
    rows = []
    for method, model in models.items():
        for outage in OUTAGES:
            for o, s in model.score(test, "virtual-sensor", outage=outage).items():
                rows.append({"drive": name, "real": real, "output": o, "method": method,
                             "outage_s": np.inf if outage is None else outage, "rmse": s["rmse"],
                             "rmse_sigma": s["rmse"] / sigma[o], "max_abs": s["max_abs"]})
    return rows


def _simulated(job):
    vehicle, scenario, seed = job
    df = vsb.simulated_drive(vehicle, scenario, seed, 2500)
    return evaluate(f"{vehicle}/{scenario}/{seed}", df, VEHICLES[vehicle].drive, NOISE_STD, False)


def _default(_):
    return evaluate("default data", online_lmn.load_default_dataset(), "fwd", NOISE_STD, False)


def _real(item):
    name, df, drive = item
    return evaluate(name, df, drive, {o: vsb.sigma_estimate(df[o].to_numpy(float)) for o in vsb.OUTPUTS}, True)


def print_tables(res: pd.DataFrame) -> None:
    label = {s: ("whole" if np.isinf(s) else f"{s:g} s") for s in res["outage_s"].unique()}
    sim = res[~res["real"]]
    wide = sim.pivot_table(index=["output", "outage_s", "drive"], columns="method", values="rmse_sigma")
    si = sim[sim["method"] == "LMN"].groupby(["output", "outage_s"])["rmse"].apply(vsb.gmean)
    print(f"\nvirtual-sensor RMSE / sigma by outage, geometric mean over {sim['drive'].nunique()} simulated drives; "
          "the LMN's RMSE in SI units (m/s, m/s^2, rad/s; geometric mean) and its ratio to each single-track model "
          "(geometric mean of per-drive ratios)")
    print(f"{'output':<9} {'outage':>7} | {'LMN':>8} {'ST':>8} {'ST-EKF':>8} | {'LMN (SI)':>9} | {'LMN/ST':>7} "
          f"{'LMN/EKF':>8}")
    for (out, outage), g in wide.groupby(level=["output", "outage_s"]):
        lmn, units = vsb.gmean(g["LMN"]), f"{si[(out, outage)]:>9.3g}"
        if out == "vx":
            print(f"{out:<9} {label[outage]:>7} | {lmn:>8.3g} {'':>8} {'':>8} | {units} |")
            continue
        st, ekf = vsb.gmean(g["SingleTrack"]), vsb.gmean(g["SingleTrack-EKF"])
        print(f"{out:<9} {label[outage]:>7} | {lmn:>8.3g} {st:>8.3g} {ekf:>8.3g} | {units} | "
              f"{vsb.gmean(g['LMN'] / g['SingleTrack']):>7.3f} {vsb.gmean(g['LMN'] / g['SingleTrack-EKF']):>8.3f}")
    for drive, g in res[res["real"]].groupby("drive"):
        print(f"\n{drive}: RMSE / ~sigma (LMN, SingleTrack, SingleTrack-EKF) and the LMN's RMSE in SI units")
        t = g.pivot_table(index=["output", "outage_s"], columns="method", values="rmse_sigma")
        units = g[g["method"] == "LMN"].set_index(["output", "outage_s"])["rmse"]
        for (out, outage), r in t.iterrows():
            others = f"{'':>8} {'':>8}" if out == "vx" else f"{r['SingleTrack']:>8.3g} {r['SingleTrack-EKF']:>8.3g}"
            print(f"{out:<9} {label[outage]:>7} | {r['LMN']:>8.3g} {others} | {units[(out, outage)]:>9.3g}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", default="0-4", help="seeds of the simulated drives, e.g. 0-4 or 0,3,7")
    ap.add_argument("--jobs", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--out", help="write every row (drive, output, method, outage) as CSV")
    ap.add_argument("--no-real", action="store_true", help="skip the real logs")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    jobs = [(v, s, seed) for v in VEHICLES for s in SCENARIOS for seed in vsb._seeds(args.seeds)]
    real = [] if args.no_real else vsb.real_drives()
    if not args.no_real and not real:
        print(f"note: no real logs under {vsb.REAL}: simulated drives only")
    with ProcessPoolExecutor(args.jobs) as pool:
        parts = list(pool.map(_simulated, jobs)) + list(pool.map(_default, [None])) + list(pool.map(_real, real))
    res = pd.DataFrame([r for p in parts for r in p])
    if args.out:
        res.to_csv(args.out, index=False)
    print_tables(res)
    print(f"\n{len(jobs) + 1} simulated drives, {len(real)} real logs, {time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
