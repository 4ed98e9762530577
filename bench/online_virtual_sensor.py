"""Does learning online help the virtual sensors? The LMN seeded offline, then learning on new driving, against the
same model frozen and against a model refitted offline on all of it, on drives nobody tuned on.

Run: ``python bench/online_virtual_sensor.py [--seeds 0-19] [--jobs 2] [--out online_vs.csv]`` (about 15 minutes
on this 2-core machine with the defaults, 610-884 s on 2026-12-24; ``--seeds 0-2`` for a quick look). Needs
``../shared/real`` beside the repository for the real logs (skipped with a note otherwise).

Protocol per drive (the drives, preset and real logs of ``bench/virtual_sensor.py``), in three parts: A, the first
``--fit-share`` (40 %) of the rows; B, the rows from there to 70 %; C, the last 30 %, the test part of
``bench/virtual_sensor.py``. The LMN is the ``extended`` preset trained for free run.

- ``frozen A``: fitted on A, frozen, each output's virtual sensor over C (``VehicleIdentifier.score(C,
  mode="virtual-sensor")``: the output blanked after the first ``max_lag`` rows, the others measured);
- ``online``: the same fit seeds an :class:`~online_lmn.OnlineIdentifier` (its defaults: ``training="auto"``, the
  yaw rate's network learned both ways, :mod:`online_lmn.parallel`), which runs over B with every sensor working,
  learning as it would in the car; then, from that state (saved and loaded as a user would, bit for bit), over C
  with one output blanked after the same rows, the other outputs' networks still learning;
- ``online (--learning)``: the same with ``OnlineIdentifier(training=...)`` from ``--learning`` (default
  ``one-step``, every network by equation error, the learner's default before ``"auto"``; ``simulation`` every
  network for free run; or per output, e.g. ``yaw_rate=simulation``) and ``reset_factor`` from ``--reset-factor``
  (default the learner's; ``--learning auto --reset-factor 1`` is the default learner without covariance resetting,
  :mod:`online_lmn.change`);
- ``frozen A+B``: fitted on A and B, frozen (the LMN of ``bench/virtual_sensor.py``): what refitting offline on
  the new driving would give;
- ``single-track EKF``: the online baseline (:class:`~online_lmn.baselines.SingleTrackEKF`), fitted on A (its
  single-track model and its process noise's scale) and run over B with both of its sensors, then on into C with one
  blanked after the same rows: the single-track model learning online on the same rows, for ay and the yaw rate
  (it has no vx).

A ``drift`` drive's road turns wet half-way, inside B: the frozen model of A has never seen the wet road. Printed: per
vehicle, scenario and output the geometric mean of ``online / frozen A`` and ``online / frozen A+B`` over the seeds, how
many drive-outputs each way by more than 10 %, the same of ``online (--learning) / online``, then ``online /
single-track EKF`` for ay and the yaw rate, and the real logs row by row; then every method's one-step RMSE over C
(every sensor working, the learners from their state after B), since learning for free run alone (``simulation``)
trades one for the other. Nothing here was tuned: it measures the package's online learner as it ships, two ways,
beside the online baseline.

The learner must meet new rows: run over the rows its model was fitted on (A and B, with the model fitted on A and
B), it fits them again one step ahead, and on seeds 1020-1029 the yaw rate's virtual sensor was 6.5 % worse than
frozen in the geometric mean (22 of 84 drive-outputs worse by more than 10 %).
"""

from __future__ import annotations

import os

# one BLAS thread per worker process: the workers already use every core
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from concurrent.futures import ProcessPoolExecutor  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
import virtual_sensor as vsb  # noqa: E402

import online_lmn  # noqa: E402
from online_lmn import OnlineIdentifier  # noqa: E402
from online_lmn.baselines import SingleTrackEKF  # noqa: E402
from online_lmn.cli.learning import learning_mode  # noqa: E402
from online_lmn.simulator import VEHICLES  # noqa: E402
from online_lmn.studies import online_virtual_sensor, prequential, split_train_test  # noqa: E402

LATERAL = ("ay", "yaw_rate")
OUTPUTS = ("vx", "ay", "yaw_rate")
EKF = "single-track EKF"
METHODS = ("frozen A", "online", "online (--learning)", "frozen A+B", EKF)


def online_virtual_sensors(ident, new: pd.DataFrame, test: pd.DataFrame, **online_kw) -> tuple[dict, dict, dict]:
    """An :class:`OnlineIdentifier` seeded from ``ident`` runs over ``new`` (every sensor working, learning), then
    from that state (saved and loaded) over ``test``, which follows ``new`` on the same drive, once per output
    (:func:`online_lmn.studies.online_virtual_sensor`): output -> its estimates over ``test`` (NaN over the initial
    conditions); output -> its one-step estimates over ``test`` from the same state with every sensor working
    (:func:`online_lmn.studies.prequential`); and the learner's counters after ``new``."""
    online = OnlineIdentifier(ident, **online_kw)
    prequential(online, new)
    counters = dict(online.counters_)
    with tempfile.TemporaryDirectory() as tmp:
        state = Path(tmp) / "state.json"
        online.save(state)
        pred, _ = online_virtual_sensor(lambda: OnlineIdentifier.load(state, ident), test)
        one_step = prequential(OnlineIdentifier.load(state, ident), test)
    outputs = ident.outputs
    return {o: pred[o].to_numpy(float) for o in outputs}, {o: one_step[o].to_numpy(float) for o in outputs}, counters


def ekf_virtual_sensors(part_a: pd.DataFrame, new: pd.DataFrame, test: pd.DataFrame, lag: int) -> dict:
    """The single-track EKF fitted on ``part_a``, run over ``new`` with both sensors and on into ``test`` with one
    output blanked after its first ``lag`` rows, once per output: output -> its estimates over ``test``."""
    ekf = SingleTrackEKF().fit(part_a)
    both = pd.concat([new, test], ignore_index=True)
    lateral = tuple(SingleTrackEKF.outputs)
    return {o: ekf.run(both, measured=tuple(x for x in lateral if x != o), after=len(new) + lag)[o]
            .to_numpy(float)[len(new):] for o in lateral}


def _scores(y: np.ndarray, est: np.ndarray, lag: int) -> tuple[float, float]:
    e = est[lag:] - y[lag:]
    return float(np.sqrt(np.mean(e * e))), float(np.nanmax(np.abs(est[lag:])))


def evaluate(name: str, df: pd.DataFrame, drive: str, meta: dict, fit_share: float,
             learning="one-step", reset_factor=None) -> list[dict]:
    train, test = split_train_test(df)
    a = int(round(fit_share * len(df)))
    if not 0 < a < len(train):
        raise SystemExit(f"--fit-share {fit_share} leaves no rows for A or B on {name}")
    part_a, part_b = train.iloc[:a].reset_index(drop=True), train.iloc[a:].reset_index(drop=True)
    make = lambda: online_lmn.VehicleIdentifier("extended", drive=drive, training="simulation")  # noqa: E731
    t0 = time.perf_counter()
    seed = make().fit(part_a)
    lag = seed.max_lag_
    frozen_a = seed.predict(test, "virtual-sensor")
    t1 = time.perf_counter()
    online, online_1s, counters = online_virtual_sensors(seed, part_b, test)
    t2 = time.perf_counter()
    other, other_1s, _ = online_virtual_sensors(seed, part_b, test, training=learning,
                                                **({} if reset_factor is None else {"reset_factor": reset_factor}))
    t2b = time.perf_counter()
    refit = make().fit(train)
    frozen_ab = refit.predict(test, "virtual-sensor")
    t3 = time.perf_counter()
    ekf = ekf_virtual_sensors(part_a, part_b, test, lag)
    t4 = time.perf_counter()
    one_step = {"frozen A": seed.predict(test, "one-step"), "online": online_1s, "online (--learning)": other_1s,
                "frozen A+B": refit.predict(test, "one-step")}
    rows = []
    for o in OUTPUTS:
        y = test[o].to_numpy(float)
        for method, est, secs in (("frozen A", frozen_a[o].to_numpy(float), t1 - t0), ("online", online[o], t2 - t1),
                                  ("online (--learning)", other[o], t2b - t2),
                                  ("frozen A+B", frozen_ab[o].to_numpy(float), t3 - t2b),
                                  (EKF, ekf.get(o), t4 - t3)):
            if est is None:  # the single-track model has no vx
                continue
            rmse, max_abs = _scores(y, est, lag)
            rmse_1s = _scores(y, np.asarray(one_step[method][o], float), lag)[0] if method in one_step else np.nan
            rows.append({"drive": name, **meta, "output": o, "method": method, "vs_rmse": rmse, "max_abs": max_abs,
                         "one_step_rmse": rmse_1s,
                         "seconds": secs, "updates_over_B": counters["updates"], "ticks_over_B": counters["ticks"],
                         "projected_over_B": counters["projected_updates"],
                         "resets_over_B": counters["covariance_resets"]})
    return rows


def _simulated(job):
    vehicle, scenario, seed, n, fit_share, learning, reset_factor = job
    df = vsb.simulated_drive(vehicle, scenario, seed, n)
    meta = {"vehicle": vehicle, "scenario": scenario, "seed": seed, "real": False}
    return evaluate(f"{vehicle}/{scenario}/{seed}", df, VEHICLES[vehicle].drive, meta, fit_share, learning,
                    reset_factor)


def _real(item, fit_share, learning, reset_factor):
    name, df, drive = item
    return evaluate(name, df, drive, {"vehicle": name.split("/")[1], "scenario": "real", "seed": -1, "real": True},
                    fit_share, learning, reset_factor)


def ratios(res: pd.DataFrame, values: str = "vs_rmse") -> pd.DataFrame:
    """One row per drive-output: the methods' RMSEs (``values``: of the virtual sensors, or ``one_step_rmse``) and
    the online learners' ratios to both frozen models and to each other."""
    keys = ["drive", "vehicle", "scenario", "real", "output"]
    wide = res.pivot_table(index=keys, columns="method", values=values).reset_index()
    wide["online / frozen A"] = wide["online"] / wide["frozen A"]
    wide["online / frozen A+B"] = wide["online"] / wide["frozen A+B"]
    wide["frozen A / frozen A+B"] = wide["frozen A"] / wide["frozen A+B"]
    wide["--learning / online"] = wide["online (--learning)"] / wide["online"]
    wide["--learning / frozen A"] = wide["online (--learning)"] / wide["frozen A"]
    wide["--learning / frozen A+B"] = wide["online (--learning)"] / wide["frozen A+B"]
    if EKF in wide:
        wide["online / EKF"] = wide["online"] / wide[EKF]
        wide["frozen A / EKF"] = wide["frozen A"] / wide[EKF]
    return wide


def print_tables(res: pd.DataFrame) -> None:
    pd.set_option("display.width", 200)
    wide = ratios(res)
    gmean = vsb.gmean
    cols = ["online / frozen A", "online / frozen A+B", "--learning / online"]
    sim = wide[~wide["real"]]
    if len(sim):
        g = sim.groupby(["vehicle", "scenario", "output"])
        table = pd.DataFrame({"drives": g.size(), **{f"{c} (gmean)": g[c].agg(gmean) for c in cols},
                              "better than A by > 10 %": g["online / frozen A"].agg(lambda r: int((r < 0.9).sum())),
                              "worse than A by > 10 %": g["online / frozen A"].agg(lambda r: int((r > 1.1).sum())),
                              "--learning better / worse by > 10 %": g[cols[2]].agg(
                                  lambda r: f"{int((r < 0.9).sum())} / {int((r > 1.1).sum())}")})
        print("\nSimulated drives: the virtual sensors over C, online learner against the frozen models")
        print(table.to_string(float_format=lambda v: f"{v:.3f}"))
        if "resets_over_B" in res:  # covariance resets of the learner over B (online_lmn.change), per drive
            b = res[(res["method"] == "online") & (res["output"] == "vx") & ~res["real"]]
            print("covariance resets over B per drive (online): " + ", ".join(
                f"{s} {r.mean():.1f} (none on {int((r == 0).sum())} of {len(r)})"
                for s, r in b.groupby("scenario")["resets_over_B"]))
        for o in OUTPUTS:
            s = sim[sim["output"] == o]
            worst = s.loc[s[cols[0]].idxmax()]
            print(f"{o}: online / frozen A {gmean(s[cols[0]]):.3f}, online / frozen A+B {gmean(s[cols[1]]):.3f} in "
                  f"the geometric mean over {len(s)} drives; against frozen A {int((s[cols[0]] < 0.9).sum())} better "
                  f"and {int((s[cols[0]] > 1.1).sum())} worse by more than 10 % (worst {worst[cols[0]]:.3f}, "
                  f"{worst['drive']}); --learning / online {gmean(s[cols[2]]):.3f}, "
                  f"{int((s[cols[2]] < 0.9).sum())} better and {int((s[cols[2]] > 1.1).sum())} worse by more than 10 %")
        lat = sim[sim["output"].isin(LATERAL)]
        print(f"ay and yaw rate: online / frozen A {gmean(lat[cols[0]]):.3f}, online / frozen A+B "
              f"{gmean(lat[cols[1]]):.3f}, frozen A / frozen A+B {gmean(lat['frozen A / frozen A+B']):.3f}")
        for o in OUTPUTS:
            s = sim[sim["output"] == o]
            print(f"{o}, --learning: / frozen A {gmean(s['--learning / frozen A']):.3f} "
                  f"({int((s['--learning / frozen A'] < 0.9).sum())} better, "
                  f"{int((s['--learning / frozen A'] > 1.1).sum())} worse by more than 10 %), "
                  f"/ frozen A+B {gmean(s['--learning / frozen A+B']):.3f}")
        ekf = lat.dropna(subset=["online / EKF"])
        if len(ekf):
            g = ekf.groupby(["vehicle", "scenario", "output"])
            table = pd.DataFrame({"drives": g.size(), "online / EKF (gmean)": g["online / EKF"].agg(gmean),
                                  "frozen A / EKF (gmean)": g["frozen A / EKF"].agg(gmean),
                                  "online better / worse than EKF by > 10 %": g["online / EKF"].agg(
                                      lambda r: f"{int((r < 0.9).sum())} / {int((r > 1.1).sum())}")})
            print("\nBeside the single-track model online (its EKF fitted on A, run over B and on into C)")
            print(table.to_string(float_format=lambda v: f"{v:.3f}"))
            for o in LATERAL:
                r = ekf[ekf["output"] == o]
                worst = r.loc[r["online / EKF"].idxmax()]
                print(f"{o}: online / EKF {gmean(r['online / EKF']):.3f} (frozen A / EKF "
                      f"{gmean(r['frozen A / EKF']):.3f}); online at most the EKF's RMSE on "
                      f"{int((r['online / EKF'] <= 1.0).sum())} of {len(r)}, worse by more than 10 % on "
                      f"{int((r['online / EKF'] > 1.1).sum())} (worst {worst['online / EKF']:.3f}, {worst['drive']})")
        one = ratios(res, "one_step_rmse")
        one = one[~one["real"]]
        print("\nOne step ahead over C (every sensor working; the learners from their state after B, learning on):")
        for o in OUTPUTS:
            s = one[one["output"] == o]
            print(f"{o}: online / frozen A {gmean(s[cols[0]]):.3f}; --learning / online "
                  f"{gmean(s[cols[2]]):.3f} (up to {s[cols[2]].max():.3f}), / frozen A "
                  f"{gmean(s['--learning / frozen A']):.3f}")
    real = wide[wide["real"]]
    if len(real):
        print("\nReal logs (virtual sensors)")
        shown = [c for c in ("drive", "output", *METHODS, *cols, "online / EKF") if c in real]
        print(real[shown].to_string(index=False, float_format=lambda v: f"{v:.4g}"))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="0-19", help="seeds, '0-19' or '0,3,7' (default 0-19)")
    ap.add_argument("--scenarios", default=",".join(vsb.SCENARIOS), help="comma-separated (default: all)")
    ap.add_argument("--vehicles", default=",".join(VEHICLES), help="comma-separated (default: all)")
    ap.add_argument("--samples", type=int, default=2500, help="rows per simulated drive (default 2500)")
    ap.add_argument("--fit-share", type=float, default=0.4, help="share of the rows in A (default 0.4)")
    ap.add_argument("--learning", type=learning_mode, default="one-step", metavar="MODE",
                    help="the training of 'online (--learning)': one-step (default), simulation, both or auto for "
                         "every network, or OUTPUT=MODE[,...], e.g. yaw_rate=simulation")
    ap.add_argument("--reset-factor", type=float, default=None, metavar="FACTOR",
                    help="the covariance resetting of 'online (--learning)' (default the learner's; 1: none)")
    ap.add_argument("--jobs", type=int, default=os.cpu_count() or 1, help="worker processes (default: cores)")
    ap.add_argument("--no-real", action="store_true", help="skip the real logs")
    ap.add_argument("--real", type=Path, default=vsb.REAL, help=f"folder of the real logs (default {vsb.REAL})")
    ap.add_argument("--out", type=Path, help="write every row (drive x output x method) to this CSV")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    jobs = [(v, s, seed, args.samples, args.fit_share, args.learning, args.reset_factor)
            for v in args.vehicles.split(",")
            for s in args.scenarios.split(",") for seed in vsb._seeds(args.seeds)]
    reals = [] if args.no_real else vsb.real_drives(args.real)
    if not args.no_real and not reals:
        print(f"note: no real logs under {args.real}; simulated drives only")
    with ProcessPoolExecutor(max_workers=args.jobs) as pool:
        rows = [r for rs in pool.map(_simulated, jobs) for r in rs]
        n = len(reals)
        rows += [r for rs in pool.map(_real, reals, [args.fit_share] * n, [args.learning] * n,
                                      [args.reset_factor] * n) for r in rs]
    res = pd.DataFrame(rows)
    if args.out:
        res.to_csv(args.out, index=False)
    print_tables(res)
    print(f"\n{len(jobs)} simulated drives, {len(reals)} real, in {time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
