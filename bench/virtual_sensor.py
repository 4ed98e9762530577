"""Virtual sensors on drives nobody tuned on: the LMN trained one-step and for free run, a linear ARX, an MLP, the
linear single-track model and that model online (an EKF), over both simulated vehicles, every scenario, 20 seeds, and
the real logs.

Run: ``python bench/virtual_sensor.py [--seeds 0-19] [--jobs 2] [--out vs.csv]`` (12-39 minutes on this 2-core
machine with the defaults, depending on the day: 13-20 on 2026-12-23, the drives simulated afresh; with the MLP on
2026-12-24, 12.4 with the drives cached and 20 simulating them on a fresh machine. Half of the CPU time
is the single-track filter's fit, which tries four process-noise scales on each drive, and most of the rest the LMN
trained for free run; ``--seeds 0-2`` for a quick look). Needs ``../shared/real`` beside the
repository for the real logs (skipped with a note otherwise). ``--fit KEY=VALUE`` (repeatable) gives both LMNs
another setting (a mapping or list as JSON: ``--fit 'stability_margin={"ay": 0.1}'`` changes ay's alone), to compare
it with the defaults on the same drives: decide on the development seeds (``--seeds 1000-1009 --no-real``, half the
simulated drives of the default run), then check on these.

Protocol per drive: the first 70 % of the rows fit every method, the last 30 % test it. Virtual sensor: each output
in turn blanked after the first rows (initial conditions), the others measured, the frozen model run tick by tick
(``VehicleIdentifier.score(test, mode="virtual-sensor")``); the single-track model never reads a measured ay or yaw
rate, so its estimates of both are virtual sensors by construction; it is fitted with its defaults, the zero errors
of the sensors and the steering and a weak prior on the parameters (:mod:`online_lmn.singletrack`). ``SingleTrack-EKF``
(:class:`online_lmn.baselines.SingleTrackEKF`) is that model seeded from the same fit and run as a filter that
tracks its stiffness, steering gain and offset; its virtual sensor of each output reads the other output, as the
LMN's does. It is compared with the LMN after the targets, which are the issue's (against the offline model). ``MLP``
(:class:`online_lmn.baselines.MLPIdentifier`, its defaults: the change y(k) - y(k-1) learnt by 10 tanh units on the
same regressors) is the nonlinear black box of issue 7's point 5, which the LMN must not lose to; the comparison is
printed after the targets too, one step ahead beside the virtual sensor. One-step RMSE is printed beside every
virtual-sensor figure.

Drives: ``simulate(2500, seed, scenario, vehicle)`` for seeds 0-19, scenarios default, limit, drift, highway, city,
vehicles ``v70`` (front-wheel drive, the default data's car) and ``rwd`` (another car, rear-wheel drive); the
``extended`` preset with the vehicle's driven axle. The development of the free-run training looked only at seeds
1000 and up; these seeds and the real logs were checked, never tuned on. Real logs: the comma2k19 RAV4 (front-wheel
drive, highway) converted through the CAN adapter with the shipped Toyota map, and the Indy Autonomous Challenge
race car's oval (rear-wheel drive), each split 70/30 the same way. Their sensor noise is unknown: sigma is
estimated from the second differences (white noise: var(d2 y) = 6 sigma^2), marked ``~``.

Targets (issue 7), checked on the ``LMN-sim`` (extended, trained for free run) rows and printed at the end:

- bounded: no virtual-sensor estimate outside the plausible range, and none above 1.5 x the drive's largest
  measured |value| + 3 sigma, the issue's bound: the largest of the whole drive, whose first part the model was
  fitted on. The same bound from the test part's largest alone is printed beside it: stricter, and out of any
  estimator's reach by construction, since what the test part will reach is not known at the fit (the envelope of
  ay and the yaw rate is 1.5 x the training part's largest |value|, which can exceed the test part's);
- ay and yaw_rate RMSE <= 0.5 x the single-track model's on drives where the tyres saturate (|ay| >= 0.8 mu g on
  some row, with that row's friction: :func:`tyres_saturate`),
  <= 1.0 x on every other drive, and <= 3 sigma on default-like driving (scenario ``default``).

The targets score against the measurements, as a user can. A simulated drive also knows its noise-free outputs
(measured minus :func:`online_lmn.simulator.sensor_noise`): every estimate is scored against those too
(``vs_rmse_true`` in ``--out``), and the same comparisons are printed that way after the targets. They show what
the sensor noise hides: a measured RMSE never falls below the sensor's sigma, so where the single-track model is
within 2 sigma, half of its RMSE lies under that floor and no estimator can meet 0.5 x there (the targets count
those drive-outputs).
"""

from __future__ import annotations

import os

# one BLAS thread per worker process: the workers already use every core
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from concurrent.futures import ProcessPoolExecutor  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402

import online_lmn  # noqa: E402
from online_lmn.baselines import MLPIdentifier, SingleTrack, SingleTrackEKF, linear_arx  # noqa: E402
from online_lmn.envelope import PLAUSIBLE_RANGE  # noqa: E402
from online_lmn.simulator import NOISE_STD, REVISION, SCENARIOS, VEHICLES, sensor_noise  # noqa: E402
from online_lmn.studies import split_train_test  # noqa: E402

REAL = Path(__file__).resolve().parents[1].parent / "shared" / "real"
METHODS = ("LMN-sim", "LMN-1s", "ARX", "MLP", "SingleTrack", "SingleTrack-EKF")
OUTPUTS = ("ay", "yaw_rate", "vx")
CACHE = Path(tempfile.gettempdir()) / "online_lmn_bench_drives"


def _model(method: str, drive: str, fit: dict | None = None):
    if method == "LMN-sim":
        return online_lmn.VehicleIdentifier("extended", drive=drive, training="simulation", **(fit or {}))
    if method == "LMN-1s":
        return online_lmn.VehicleIdentifier("extended", drive=drive, training="one-step", **(fit or {}))
    if method == "ARX":
        return linear_arx("extended", drive)
    if method == "MLP":
        return MLPIdentifier("extended", drive=drive)
    return SingleTrack()


def gmean(x) -> float:
    """Geometric mean, the benches' average of ratios."""
    return float(np.exp(np.mean(np.log(x))))


def sigma_estimate(y: np.ndarray) -> float:
    """Noise std from second differences (robust: the median absolute deviation)."""
    d2 = np.diff(y, 2)
    return float(1.4826 * np.median(np.abs(d2 - np.median(d2))) / math.sqrt(6.0))


def tyres_saturate(df: pd.DataFrame, share: float = 0.8) -> bool:
    """The tyres saturate on the drive: on some row ``|ay| >= share mu g``, with the road's friction of that row
    (a simulated drive's ``mu``; 1 on a real log, which does not know it). Against the drive's lowest friction
    instead, a drive whose road turns wet half-way counted as saturating from its dry part's ordinary turns: 34 of
    the 40 ``drift`` check drives, whose driver keeps within 80 % of the grip, where 9 reach 0.8 of it (none of the
    rear-wheel-drive car's: 0.67 in the median drive)."""
    mu = df["mu"].to_numpy(float) if "mu" in df else 1.0
    return bool(np.max(np.abs(df["ay"].to_numpy(float)) / (9.81 * mu)) >= share)


def evaluate(name: str, df: pd.DataFrame, drive: str, sigma: dict, meta: dict, fit: dict | None = None,
             truth: dict | None = None) -> list[dict]:
    """Every method on one drive; one row per output and method (``fit``: more VehicleIdentifier settings of
    both LMNs). ``truth``: output -> the drive's noise-free values, known on a simulated drive: each estimate is
    then also scored against them (``vs_rmse_true``), on the same rows."""
    train, test = split_train_test(df)
    saturating = tyres_saturate(df)
    rows = []
    single_track, st_fit_s = None, 0.0  # METHODS fits SingleTrack before it seeds SingleTrack-EKF
    for method in METHODS:
        t0 = time.perf_counter()
        if method == "SingleTrack-EKF":  # seeded from the offline fit just made: its fit time counts too
            model = SingleTrackEKF().seed(single_track, train)
            fit_s = st_fit_s + time.perf_counter() - t0
        else:
            model = _model(method, drive, fit)
            model.fit(train)
            fit_s = time.perf_counter() - t0
        if method == "SingleTrack":
            single_track, st_fit_s = model, fit_s
        if method.startswith("SingleTrack"):
            (vs, pred), one = model.score(test, return_predictions=True), {}
        else:
            vs, pred = model.score(test, "virtual-sensor", return_predictions=True)  # one run for both
            one = model.score(test, "one-step")
        for out in OUTPUTS:
            if out not in vs:
                continue
            y = test[out].to_numpy(float)
            est = pred[out].to_numpy(float)
            true_rmse = np.nan
            if truth is not None:
                scored = np.isfinite(est)
                scored[:getattr(model, "warmup", 0)] = False  # the rows its score skips
                e = est[scored] - np.asarray(truth[out], float)[len(train):][scored]
                true_rmse = float(np.sqrt(np.mean(e * e)))
            lo, hi = PLAUSIBLE_RANGE[out]
            s = vs[out]
            rows.append({"drive": name, **meta, "output": out, "method": method, "saturating": saturating,
                         "vs_rmse": s["rmse"], "vs_nmse": s["nmse"], "sigma": sigma[out],
                         "vs_rmse_sigma": s["rmse"] / sigma[out], "vs_rmse_true": true_rmse,
                         "max_abs": s["max_abs"],
                         "y_max_abs": float(np.abs(y).max()),
                         "bound": 1.5 * float(np.abs(y).max()) + 3.0 * sigma[out],
                         "bound_drive": 1.5 * float(np.abs(df[out]).max()) + 3.0 * sigma[out],
                         "outside_plausible": int(np.sum((est < lo) | (est > hi))),
                         "saturated": s.get("saturated", 0), "one_step_rmse": one.get(out, {}).get("rmse", np.nan),
                         "fit_s": fit_s})
    return rows


def simulated_drive(vehicle: str, scenario: str, seed: int, n: int) -> pd.DataFrame:
    """``simulate(n, seed, scenario, vehicle)``, cached on disk (keyed on the simulator's ``REVISION``)."""
    CACHE.mkdir(parents=True, exist_ok=True)
    path = CACHE / f"{vehicle}_{scenario}_{seed}_{n}_r{REVISION}.csv"
    if path.exists():
        return pd.read_csv(path)
    df = online_lmn.simulate(n, seed=seed, scenario=scenario, params=vehicle)
    tmp = path.with_suffix(f".{os.getpid()}.tmp")
    online_lmn.write_drive_csv(df, tmp)
    os.replace(tmp, path)
    return df


def _simulated(job):
    vehicle, scenario, seed, n, fit = job
    df = simulated_drive(vehicle, scenario, seed, n)
    meta = {"vehicle": vehicle, "scenario": scenario, "seed": seed, "real": False}
    noise = sensor_noise(len(df), seed)
    truth = {o: df[o].to_numpy(float) - noise[o] for o in OUTPUTS}
    return evaluate(f"{vehicle}/{scenario}/{seed}", df, VEHICLES[vehicle].drive, NOISE_STD, meta, fit, truth)


def real_drives(real: Path = REAL) -> list[tuple]:
    """(name, drive table, drive layout) of the real logs that are present."""
    out = []
    log, dbc = real / "comma2k19_rav4_seg40.log", real / "toyota_2017.dbc"
    if log.exists() and dbc.exists():
        import can

        from online_lmn.canbus.convert import convert_messages
        from online_lmn.canbus.database import LMNCodec, load_dbc
        from online_lmn.canbus.signal_map import load_signal_map
        smap = load_signal_map("toyota_rav4")
        with can.LogReader(str(log)) as reader:
            df, _ = convert_messages(list(reader), smap, load_dbc(dbc, strict=smap.strict), LMNCodec())
        out.append(("real/rav4-highway", df, "fwd"))
    race = real / "iac_lvms_drive.csv"
    if race.exists():
        out.append(("real/race-oval", online_lmn.read_drive_csv(race), "rwd"))
    return out


def _real(item, fit=None):
    name, df, drive = item
    sigma = {o: sigma_estimate(df[o].to_numpy(float)) for o in OUTPUTS}
    return evaluate(name, df, drive, sigma, {"vehicle": name.split("/")[1], "scenario": "real", "seed": -1,
                                             "real": True}, fit)


def _setting(text: str) -> tuple[str, object]:
    key, sep, value = text.partition("=")
    if not sep:
        raise SystemExit(f"--fit takes KEY=VALUE, got {text!r}")
    if value.lstrip().startswith(("{", "[")):  # a mapping or list, e.g. stability_margin={"ay": 0.1}
        try:
            return key, json.loads(value)
        except json.JSONDecodeError as err:
            raise SystemExit(f"--fit {key}: cannot read {value!r} as JSON ({err})") from None
    for conv in (int, float):
        try:
            return key, conv(value)
        except ValueError:
            pass
    return key, value


def _seeds(text: str) -> list[int]:
    if "-" in text:
        a, b = text.split("-")
        return list(range(int(a), int(b) + 1))
    return [int(s) for s in text.split(",")]


def print_tables(res: pd.DataFrame) -> None:
    pd.set_option("display.width", 200)
    sim = res[~res["real"]]
    if len(sim):
        g = sim.groupby(["vehicle", "scenario", "output", "method"])
        table = pd.DataFrame({"drives": g.size(), "VS RMSE median": g["vs_rmse"].median(),
                              "RMSE/sigma median": g["vs_rmse_sigma"].median(),
                              "RMSE/sigma worst": g["vs_rmse_sigma"].max(), "max|est| worst": g["max_abs"].max(),
                              "1-step RMSE median": g["one_step_rmse"].median()})
        print("\nSimulated drives: virtual-sensor RMSE over the seeds (test part), per vehicle, scenario, output, "
              "method")
        print(table.to_string(float_format=lambda v: f"{v:.4g}"))
    real = res[res["real"]]
    if len(real):
        print("\nReal logs (sigma estimated from second differences)")
        cols = ["drive", "output", "method", "vs_rmse", "vs_nmse", "vs_rmse_sigma", "max_abs", "y_max_abs",
                "one_step_rmse"]
        print(real[cols].to_string(index=False, float_format=lambda v: f"{v:.4g}"))


def check_targets(res: pd.DataFrame) -> bool:
    lmn = res[res["method"] == "LMN-sim"].set_index(["drive", "output"])
    st = res[res["method"] == "SingleTrack"].set_index(["drive", "output"])
    print("\nTargets (LMN-sim, extended preset trained for free run)")
    bounded = (lmn["max_abs"] <= lmn["bound_drive"]).all()
    plausible = int(lmn["outside_plausible"].sum()) == 0
    worst = (lmn["max_abs"] / lmn["bound_drive"]).max()
    print(f"  [{'ok' if bounded else 'MISSED'}] no virtual-sensor estimate above 1.5 x the drive's max|y| + 3 sigma "
          f"(worst max|est| / bound = {worst:.3f} over {len(lmn)} drive-outputs)")
    over_test = lmn[lmn["max_abs"] > lmn["bound"]]
    print(f"      (from the test part's max|y| alone, which the fit cannot know: {len(over_test)} above it"
          + "".join(f"; {d} {o} at {r:.3f}x" for (d, o), r in (over_test["max_abs"] / over_test["bound"]).items())
          + ")")
    print(f"  [{'ok' if plausible else 'MISSED'}] no virtual-sensor estimate outside the plausible range")
    ok = bounded and plausible
    both = lmn.join(st[["vs_rmse"]].rename(columns={"vs_rmse": "vs_rmse_st"}), how="inner")
    both = both[both.index.get_level_values("output").isin(["ay", "yaw_rate"])]
    both["ratio"] = both["vs_rmse"] / both["vs_rmse_st"]
    for label, sel, bar in (("tyres saturate", both["saturating"], 0.5), ("other drives", ~both["saturating"], 1.0)):
        part = both[sel]
        if not len(part):
            continue
        met = int((part["ratio"] <= bar).sum())
        print(f"  [{'ok' if met == len(part) else 'MISSED'}] {label}: RMSE <= {bar} x SingleTrack on {met} of "
              f"{len(part)} drive-outputs (median ratio {part['ratio'].median():.3f}, worst {part['ratio'].max():.3f})")
        unreachable = int(((part["ratio"] > bar) & (bar * part["vs_rmse_st"] < part["sigma"])).sum())
        if unreachable:  # a virtual sensor's error is independent of its own sensor's noise: RMSE^2 = e^2 + sigma^2
            print(f"      of the misses, {unreachable} are out of any estimator's reach: {bar} x SingleTrack's RMSE is "
                  f"below the sensor's sigma there")
        ok &= met == len(part)
    default = both[both["scenario"] == "default"]
    if len(default):
        met = int((default["vs_rmse_sigma"] <= 3.0).sum())
        print(f"  [{'ok' if met == len(default) else 'MISSED'}] default-like driving: RMSE <= 3 sigma on {met} of "
              f"{len(default)} drive-outputs (median {default['vs_rmse_sigma'].median():.2f} sigma, worst "
              f"{default['vs_rmse_sigma'].max():.2f})")
        ok &= met == len(default)
    _against_truth(both, st)
    _against_filter(both, res)
    _against_mlp(lmn, res)
    return bool(ok)


def _against_mlp(lmn: pd.DataFrame, res: pd.DataFrame) -> None:
    """The LMN against the MLP on the same regressors (issue 7, point 5: the LMN must not lose to it; not one of the
    targets' lines): virtual sensor and one step ahead, every output, geometric means of the ratio."""
    mlp = res[res["method"] == "MLP"].set_index(["drive", "output"])
    if not len(mlp):
        return
    part = lmn.join(mlp[["vs_rmse", "one_step_rmse"]].rename(columns={"vs_rmse": "mlp", "one_step_rmse": "mlp_1s"}),
                    how="inner")
    part = part.assign(r=part["vs_rmse"] / part["mlp"], r1=part["one_step_rmse"] / part["mlp_1s"])
    print(f"\nBeside the MLP ({MLPIdentifier().describe()}; the same regressors and rows; not a target line)")
    for out in OUTPUTS:
        p = part[part.index.get_level_values("output") == out]
        if not len(p):
            continue
        print(f"  {out}: virtual sensor LMN <= 1.0 x MLP on {int((p['r'] <= 1.0).sum())} of {len(p)} drive-outputs "
              f"(geometric mean {gmean(p['r']):.3f}, worst {p['r'].max():.3f}); one step ahead on "
              f"{int((p['r1'] <= 1.0).sum())} (geometric mean {gmean(p['r1']):.3f}, worst {p['r1'].max():.3f})")


def _against_filter(both: pd.DataFrame, res: pd.DataFrame) -> None:
    """The LMN's virtual sensors against the single-track model run online (not a target of the issue, which asks
    for the offline model): the filter reads the other output as the LMN does, and follows a change of stiffness."""
    ekf = res[res["method"] == "SingleTrack-EKF"].set_index(["drive", "output"])
    if not len(ekf):
        return
    part = both.join(ekf[["vs_rmse"]].rename(columns={"vs_rmse": "ekf"}), how="inner")
    part = part.assign(r=part["vs_rmse"] / part["ekf"], ekf_st=part["ekf"] / part["vs_rmse_st"])
    print("\nBeside the single-track model online (SingleTrack-EKF; not a target)")
    for label, sel in (("tyres saturate", part["saturating"]), ("other drives", ~part["saturating"])):
        p = part[sel]
        if len(p):
            print(f"  {label}: LMN <= 1.0 x SingleTrack-EKF on {int((p['r'] <= 1.0).sum())} of {len(p)} drive-outputs "
                  f"(median ratio {p['r'].median():.3f}, worst {p['r'].max():.3f}); the filter's RMSE is "
                  f"{p['ekf_st'].median():.3f} x the offline model's in the median")


def _against_truth(both: pd.DataFrame, st: pd.DataFrame) -> None:
    """The comparisons of the targets scored against the simulated drives' noise-free outputs instead of their
    measurements (not the issue's targets, which score against the measurements): a measured RMSE can never go
    below the sensor's own sigma, so where SingleTrack is within 2 sigma, 0.5 x its RMSE is under that floor."""
    sim = both[~both["real"].astype(bool)].join(st[["vs_rmse_true"]].rename(columns={"vs_rmse_true": "true_st"}))
    if not len(sim) or sim["vs_rmse_true"].isna().all():
        return
    sim = sim.assign(true_ratio=sim["vs_rmse_true"] / sim["true_st"])
    print("\nThe same comparisons against the noise-free outputs (simulated drives; not the targets above)")
    for label, sel, bar in (("tyres saturate", sim["saturating"], 0.5), ("other drives", ~sim["saturating"], 1.0)):
        part = sim[sel]
        if len(part):
            met = int((part["true_ratio"] <= bar).sum())
            floor = int(((part["ratio"] > bar) & (part["true_ratio"] <= bar)).sum())
            print(f"  {label}: RMSE <= {bar} x SingleTrack on {met} of {len(part)} drive-outputs (median ratio "
                  f"{part['true_ratio'].median():.3f}); of the measured misses, {floor} meet it against the truth")
    default = sim[sim["scenario"] == "default"]
    if len(default):
        rel = default["vs_rmse_true"] / default["sigma"]
        print(f"  default-like driving: error of the estimate itself <= 3 sigma on {int((rel <= 3).sum())} of "
              f"{len(default)} drive-outputs (median {rel.median():.2f} sigma, worst {rel.max():.2f})")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="0-19", help="seeds, '0-19' or '0,3,7' (default 0-19)")
    ap.add_argument("--scenarios", default=",".join(SCENARIOS), help="comma-separated (default: all)")
    ap.add_argument("--vehicles", default=",".join(VEHICLES), help="comma-separated (default: all)")
    ap.add_argument("--samples", type=int, default=2500, help="rows per simulated drive (default 2500)")
    ap.add_argument("--jobs", type=int, default=os.cpu_count() or 1, help="worker processes (default: cores)")
    ap.add_argument("--no-real", action="store_true", help="skip the real logs")
    ap.add_argument("--real", type=Path, default=REAL, help=f"folder of the real logs (default {REAL})")
    ap.add_argument("--out", help="write every row (drive x output x method) to this CSV")
    ap.add_argument("--fit", action="append", default=[], metavar="KEY=VALUE",
                    help="a VehicleIdentifier setting of both LMNs, e.g. --fit divisions=quantiles --fit patience=5 "
                         "--fit 'stability_margin={\"ay\": 0.1}' (a mapping or list as JSON) "
                         "(to compare settings; the defaults are what the package ships)")
    args = ap.parse_args(argv)
    fit = dict(_setting(kv) for kv in args.fit)
    known = set(online_lmn.VehicleIdentifier().get_params()) - {"regressors", "drive", "training"}
    if set(fit) - known:
        raise SystemExit(f"--fit: unknown or fixed settings {sorted(set(fit) - known)}; settable: {sorted(known)}")
    try:  # a bad value fails here, once, not in every worker
        online_lmn.VehicleIdentifier(**fit)._validate_params()
    except online_lmn.ConfigurationError as err:
        raise SystemExit(f"--fit: {err}") from None
    jobs = [(v, s, seed, args.samples, fit) for v in args.vehicles.split(",") for s in args.scenarios.split(",")
            for seed in _seeds(args.seeds)]
    t0 = time.perf_counter()
    rows: list[dict] = []
    with ProcessPoolExecutor(max_workers=max(1, args.jobs)) as pool:
        for i, part in enumerate(pool.map(_simulated, jobs, chunksize=1)):
            rows += part
            print(f"\r{i + 1}/{len(jobs)} simulated drives", end="", file=sys.stderr, flush=True)
    print(file=sys.stderr)
    if not args.no_real:
        real = real_drives(args.real)
        if not real:
            print(f"note: no real logs at {args.real}; skipped", file=sys.stderr)
        for item in real:
            rows += _real(item, fit)
    res = pd.DataFrame(rows)
    if args.out:
        res.to_csv(args.out, index=False)
    print_tables(res)
    ok = check_targets(res)
    print(f"\n{len(jobs)} simulated drives, {res['drive'].nunique() - len(jobs)} real, in "
          f"{time.perf_counter() - t0:.0f} s")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
