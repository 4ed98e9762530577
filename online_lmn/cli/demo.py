"""``online-lmn demo``: the seed paper's study on the embedded default data set, tables, figures, JSON report."""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path


def add_subparser(subparsers) -> None:
    p = subparsers.add_parser("demo", help="reproduce the paper's study on the embedded default data",
                              description="LMN (HBT) vs linear ARX vs MLP on the default drive: first 70 % train, "
                                          "last 30 % test, both regressor presets, one-step, virtual-sensor and "
                                          "simulation mode; the virtual sensors against the single-track model.")
    p.add_argument("--out", default="lmn-demo", help="output folder for figures and report.json (default ./lmn-demo)")
    p.add_argument("--no-mlp", action="store_true", help="skip the MLP baseline (no scikit-learn needed)")
    p.add_argument("--no-figures", action="store_true", help="skip the PNG figures (no matplotlib needed)")
    p.set_defaults(func=run)


def offline_checks(study: dict, noise_std: dict) -> list[tuple[str, bool]]:
    """The acceptance statements of the offline study, evaluated (thresholds: :data:`online_lmn.studies.ACCEPTANCE`)."""
    from ..studies import ACCEPTANCE
    results = study["results"]
    checks = []
    paper = results.get("paper", {})
    for out, s in paper.get("LMN", {}).get("scores", {}).get("one-step", {}).items():
        arx = paper["ARX"]["scores"]["one-step"][out]["rmse"]
        checks.append((f"paper preset, {out}: LMN RMSE {s['rmse']:.5f} <= ARX {arx:.5f}", s["rmse"] <= arx))
        if "MLP" in paper:
            mlp = paper["MLP"]["scores"]["one-step"][out]["rmse"]
            checks.append((f"paper preset, {out}: LMN RMSE {s['rmse']:.5f} < MLP {mlp:.5f}", s["rmse"] < mlp))
    ext = results.get("extended", {})
    bar = ACCEPTANCE["extended_one_step_noise"]
    for out, s in ext.get("LMN", {}).get("scores", {}).get("one-step", {}).items():
        ratio = s["rmse"] / noise_std[out]
        checks.append((f"extended preset, {out}: one-step RMSE {s['rmse']:.5f} = {ratio:.2f} x noise std "
                       f"{noise_std[out]:g} (<= {bar:g})", ratio <= bar))
    st = study.get("single_track", {}).get("scores", {}).get("virtual-sensor", {})
    sim = ext.get("LMN-sim", {}).get("scores", {}).get("virtual-sensor", {})
    test = study["test"]
    for out in ("ay", "yaw_rate"):
        if out not in sim:
            continue
        s = sim[out]
        ratio = s["rmse"] / noise_std[out]
        bar = ACCEPTANCE["virtual_sensor_noise"]
        checks.append((f"extended preset trained for free run, {out}: virtual-sensor RMSE {s['rmse']:.5f} = "
                       f"{ratio:.2f} x noise std (<= {bar:g})", ratio <= bar))
        if out in st:
            r = s["rmse"] / st[out]["rmse"]
            bar = ACCEPTANCE["virtual_sensor_vs_single_track"]
            checks.append((f"extended preset trained for free run, {out}: virtual-sensor RMSE {r:.3f} x the "
                           f"single-track model's {st[out]['rmse']:.5f} (<= {bar:g})", r <= bar))
        bound = 1.5 * float(test[out].abs().max()) + 3 * noise_std[out]
        checks.append((f"extended preset trained for free run, {out}: max |virtual sensor| {s['max_abs']:.4g} <= "
                       f"1.5 x max |measured| + 3 sigma = {bound:.4g}", s["max_abs"] <= bound))
    return checks


def offline_section(df, with_mlp, bar):
    """The paper's study (LMN vs ARX vs MLP, both presets) in every mode, and the virtual sensors against the
    single-track model."""
    from ..report import format_offline_table, format_outage_table, format_virtual_sensor_table
    from ..studies import offline_study, outage_study
    noise = df.attrs["noise_std"]
    study = offline_study(df, with_mlp=with_mlp, progress=bar.step)
    print()
    print("Offline identification, default data: first 70 % train, last 30 % test (Tables 2-4 of the paper, and the "
          "free-running modes)")
    print(format_offline_table(study, noise))
    if "MLP" in study["results"]["paper"]:
        print(f"MLP, paper preset: {study['results']['paper']['MLP']['description']}; extended preset: "
              f"{study['results']['extended']['MLP']['description']}")
    print("\nVirtual sensors (each output's measurement blanked after 2 rows, the others measured), extended preset, "
          "test data")
    print(format_virtual_sensor_table(study, "extended", noise))
    p, zero = study["single_track"]["parameters"], study["single_track"]["offsets"]
    print("single-track model: " + ", ".join(f"{k} {v:.4g}" for k, v in p.items()) + " (cf, cr: C/m in 1/s^2; a, b: "
          "m; kappa: m/J in 1/m^2; g: steering gain); zero errors: ay "
          f"{zero['ay']:.3g} m/s^2, yaw rate {zero['yaw_rate']:.3g} rad/s, steering {zero['steer']:.3g} rad")
    study["outages"] = outage_study(study)
    print("\nVirtual sensors over sensor outages of each length (the test part cut into consecutive outages, each from "
          "the measured rows before it; 'whole': one outage, the table above), RMSE (RMSE / sigma):")
    print(format_outage_table(study["outages"], noise))
    return study, offline_checks(study, noise)


def online_section(study, bar):
    """Offline vs online on the default test data, and across the friction drop of the drift scenario."""
    from ..online import OnlineIdentifier
    from ..report import format_online_table
    from ..studies import ACCEPTANCE, DRIFT_SETTINGS, drift_study, online_vs_offline
    bar.step("online identifier on the default test data")
    rows, report, drifts, checks = {}, {}, {}, []
    for preset, models in study["models"].items():
        scores, _, _ = online_vs_offline(models["LMN"], study["test"])
        rows[f"default test, {preset}"] = report[f"default_{preset}"] = scores["all"]
    for preset in study["models"]:
        bar.step(f"drift scenario ({preset} regressors)")
        d = drifts[preset] = drift_study(preset)
        for seg in ("before", "after"):
            rows[f"drift {seg} drop, {preset}"] = d["scores"][seg]
    for preset, d in drifts.items():  # below the one-step rows: the virtual sensors on the wet road
        rows[f"drift wet, virtual sensor, {preset}"] = d["virtual_sensor"]["scores"]
        report[f"drift_{preset}"] = {"scores": d["scores"], "ratios": d["ratios"], "fit_rows": d["fit_rows"],
                                     "drop_row": d["drop_row"], "virtual_sensor": d["virtual_sensor"],
                                     "covariance_resets": d["resets"], **DRIFT_SETTINGS}
        r = d["ratios"]
        worst_after = max(r["after"]["ay"], r["after"]["yaw_rate"])
        checks.append((f"drift, {preset}: after the drop online/offline RMSE ay {r['after']['ay']:.3f}, yaw_rate "
                       f"{r['after']['yaw_rate']:.3f} (<= {ACCEPTANCE['drift_after']:g})",
                       worst_after <= ACCEPTANCE["drift_after"]))
        checks.append((f"drift, {preset}: before the drop online/offline RMSE at most "
                       f"{max(r['before'].values()):.3f} (<= {ACCEPTANCE['drift_before']:g})",
                       max(r["before"].values()) <= ACCEPTANCE["drift_before"]))
        rows_reset = sorted(row for rs in d["resets"].values() for row in rs)
        drop = d["drop_row"] + d["fit_rows"]
        checks.append((f"drift, {preset}: covariances reset on the wet road only ({len(rows_reset)} resets, the "
                       f"first at row {rows_reset[0] if rows_reset else '-'}; the drop at row {drop})",
                       bool(rows_reset) and rows_reset[0] >= drop))
    lam = OnlineIdentifier(study["models"]["paper"]["LMN"]).forgetting
    d = drifts["paper"]
    vs = d["virtual_sensor"]
    print(f"\nOnline identifier (validity-weighted RLS, lambda {lam}) vs the offline network: one-step, prequential; "
          "on the wet road also as virtual sensors")
    print(f"drift: simulate({DRIFT_SETTINGS['n_samples']}, seed={DRIFT_SETTINGS['seed']}, scenario='drift'), "
          f"mu 1.0 -> 0.45 at row {d['drop_row'] + d['fit_rows']}; fit on the first {d['fit_rows']} rows; "
          "'after' starts when the 2 s ramp ends; 'wet, virtual sensor': the learner's state after row "
          f"{vs['learned_rows'] + d['fit_rows']}, then each output's sensor out in turn over the last {vs['rows']} "
          "rows (the other networks learning), against the offline network's virtual sensor")
    print(format_online_table(rows))
    ekf = d["virtual_sensor"]["single_track_ekf"]
    print("wet road, beside the online baseline (the single-track EKF fitted on the same rows, learning across the "
          "drop): its virtual sensors' RMSE " + ", ".join(f"{o} {v['rmse']:.5f}" for o, v in ekf["scores"].items())
          + "; the learner's / the filter's: "
          + "; ".join(f"{preset} " + ", ".join(f"{o} {r:.2f}" for o, r in dd["virtual_sensor"]["single_track_ekf"]
                                              ["learner_ratios"].items()) for preset, dd in drifts.items()))
    print(f"covariance resets on a change detected in mild driving (online_lmn.change), at the drive's rows (the drop "
          f"at row {d['drop_row'] + d['fit_rows']}): " + "; ".join(
              f"{preset} " + ", ".join(f"{o} {' '.join(map(str, rs)) or 'none'}" for o, rs in dd["resets"].items())
              for preset, dd in drifts.items()))
    return report, drifts, checks


def bus_section(study, bar):
    """Replay -> virtual bus -> serve -> estimate frames, against the Python API's online run."""
    from ..canbus.demo import bus_round_trip
    bar.step("replaying the default test data through the CAN stack")
    trip = bus_round_trip(study["models"]["extended"]["LMN-sim"], study["test"])
    print("\nOn the bus (in-process): lmn-replay -> virtual CAN bus -> serve -> LMN_ESTIMATE frames, extended model "
          "trained for free run")
    print(f"{trip['cycles_sent']} cycles ({trip['frames_sent']} frames) replayed, {trip['estimates_received']} "
          f"estimate frames received, {trip['ticks_lost']} ticks lost, "
          f"{trip['stats']['frames']['rejected_total']} frames rejected")
    for o, d in trip["diff"].items():
        print(f"  {o:<9} max |published - OnlineIdentifier| = {d['max_abs_diff']:.3g} "
              f"(half the DBC resolution: {d['half_resolution']:.3g})")
    ok = trip["ticks_lost"] == 0 and trip["bad_crc"] == 0 and all(
        d["same_validity"] and d["max_abs_diff"] <= d["half_resolution"] * (1 + 1e-9) for d in trip["diff"].values())
    return trip, [(f"bus: {trip['ticks_lost']} ticks lost, published estimates within half the DBC resolution "
                   "of the API's online run", ok)]


def _check_extras(args) -> None:
    """What the demo's parts need beyond the in-vehicle runtime, checked before any work: the MLP baseline
    scikit-learn, the figures matplotlib (the ``report`` extra), each with the option that skips it."""
    from importlib.util import find_spec

    from ..exceptions import ConfigurationError
    parts = (("the MLP baseline needs", "scikit-learn", "sklearn", "--no-mlp", args.no_mlp),
             ("the figures need", "matplotlib", "matplotlib", "--no-figures", args.no_figures))
    missing = [f"{what} {package} (or run with {option})" for what, package, module, option, skipped in parts
               if not skipped and find_spec(module) is None]
    if missing:
        raise ConfigurationError(f"the demo: {'; '.join(missing)}: pip install 'online-lmn[report]'")


def run(args) -> int:
    import shutil
    import tempfile

    from .paths import check_outputs
    from .progress import Progress

    t_start = time.perf_counter()
    bar = Progress(label="demo")
    final = Path(args.out)
    check_outputs({}, {}, folders={"--out": final})
    _check_extras(args)
    created = not final.exists()
    final.mkdir(exist_ok=True)
    # everything is written into a temporary folder beside it and moved in at the end: an interrupted or failed
    # demo leaves the output folder as it was, never half-written
    out = Path(tempfile.mkdtemp(prefix=f".{final.name}.partial-", dir=final))
    try:
        _run(args, final, out, t_start, bar)
    except BaseException:
        shutil.rmtree(out, ignore_errors=True)
        if created:  # as it was: not there (unless something else has been put in it meanwhile)
            try:
                final.rmdir()
            except OSError:
                pass
        print(f"demo did not finish: nothing was written to {final}/", file=sys.stderr)
        raise
    for f in sorted(out.iterdir()):
        os.replace(f, final / f.name)
    out.rmdir()
    return 0


def _run(args, final: Path, out: Path, t_start: float, bar) -> None:
    from ..datasets import load_default_dataset
    from ..report import jsonable_results, plot_drift, plot_paper_figures, plot_virtual_sensor
    df = load_default_dataset()
    bar.step(f"default data set: {len(df)} rows at 10 Hz ({df.attrs.get('generator', '')})")
    study, checks = offline_section(df, not args.no_mlp, bar)
    online_report, drifts, more = online_section(study, bar)
    trip, bus_checks = bus_section(study, bar)
    checks += more + bus_checks
    print("\nChecks:")
    for text, ok in checks:
        print(f"  [{'ok' if ok else 'FAIL'}] {text}")
    figures = []
    if not args.no_figures:
        bar.step("writing figures")
        figures = [Path(p).name for p in plot_paper_figures(study, out)]
        figures += [Path(plot_drift(d, out)).name for d in drifts.values()]
        figures.append(Path(plot_virtual_sensor(study, out)).name)
    report = {"data": {"rows": len(df), "noise_std": df.attrs["noise_std"], "generator": df.attrs.get("generator")},
              "protocol": {"train_fraction": 0.7, "train_rows": len(study["train"]), "test_rows": len(study["test"])},
              "offline": jsonable_results(study["results"]),
              "single_track": jsonable_results({k: v for k, v in study["single_track"].items()
                                                if k in ("parameters", "offsets", "scores", "fit_time_s")}),
              "single_track_ekf": jsonable_results({k: v for k, v in study["single_track_ekf"].items()
                                                    if k in ("scores", "fit_time_s")}),
              "outages": jsonable_results(study["outages"]),
              "online": jsonable_results(online_report),
              "bus": jsonable_results({k: v for k, v in trip.items()
                                       if k not in ("estimates", "status", "reference")}),
              "checks": [{"check": t, "ok": bool(ok)} for t, ok in checks],
              "figures": figures}
    for preset, models in study["models"].items():
        models["LMN-sim"].save(out / f"model_{preset}.json")
        models["LMN"].save(out / f"model_{preset}_one_step.json")
    study["single_track"]["model"].save(out / "model_single_track.json")
    study["single_track_ekf"]["model"].save(out / "model_single_track_ekf.json")
    from ..persistence import report_json
    (out / "report.json").write_text(report_json(report, indent=1) + "\n")
    print(f"\nwrote {len(figures)} figures, models and report.json to {final}/ in "
          f"{time.perf_counter() - t_start:.1f} s")
