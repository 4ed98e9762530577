"""``online-lmn demo``: the seed paper's study on the embedded default data set, tables, figures, JSON report."""

from __future__ import annotations

import json
import time
from pathlib import Path


def add_subparser(subparsers) -> None:
    p = subparsers.add_parser("demo", help="reproduce the paper's study on the embedded default data",
                              description="LMN (HBT) vs linear ARX vs MLP on the default drive: first 70 %% train, "
                                          "last 30 %% test, both regressor presets, one-step and simulation.")
    p.add_argument("--out", default="lmn-demo", help="output folder for figures and report.json (default ./lmn-demo)")
    p.add_argument("--no-mlp", action="store_true", help="skip the MLP baseline (no scikit-learn needed)")
    p.add_argument("--no-figures", action="store_true", help="skip the PNG figures (no matplotlib needed)")
    p.set_defaults(func=run)


def offline_checks(results: dict, noise_std: dict) -> list[tuple[str, bool]]:
    """The acceptance statements of the offline study, evaluated."""
    checks = []
    paper = results.get("paper", {})
    for out, s in paper.get("LMN", {}).get("scores", {}).get("one-step", {}).items():
        arx = paper["ARX"]["scores"]["one-step"][out]["rmse"]
        checks.append((f"paper preset, {out}: LMN RMSE {s['rmse']:.5f} <= ARX {arx:.5f}", s["rmse"] <= arx))
        if "MLP" in paper:
            mlp = paper["MLP"]["scores"]["one-step"][out]["rmse"]
            checks.append((f"paper preset, {out}: LMN RMSE {s['rmse']:.5f} < MLP {mlp:.5f}", s["rmse"] < mlp))
    ext = results.get("extended", {})
    for out, s in ext.get("LMN", {}).get("scores", {}).get("one-step", {}).items():
        ratio = s["rmse"] / noise_std[out]
        checks.append((f"extended preset, {out}: one-step RMSE {s['rmse']:.5f} = {ratio:.2f} x noise std "
                       f"{noise_std[out]:g} (<= 2)", ratio <= 2.0))
    return checks


def offline_section(df, with_mlp, bar):
    """The paper's study: LMN vs ARX vs MLP, both presets, both modes."""
    from ..report import format_offline_table, offline_study
    noise = df.attrs["noise_std"]
    study = offline_study(df, with_mlp=with_mlp, progress=bar.step)
    print()
    print("Offline identification, default data: first 70 % train, last 30 % test (Tables 2-4 of the paper)")
    print(format_offline_table(study["results"], noise))
    if "MLP" in study["results"]["paper"]:
        print(f"MLP: {study['results']['paper']['MLP']['description']}")
    return study, offline_checks(study["results"], noise)


def online_section(study, bar):
    """Offline vs online on the default test data, and across the friction drop of the drift scenario."""
    from ..online import OnlineIdentifier
    from ..report import DRIFT_SETTINGS, drift_study, format_online_table, online_vs_offline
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
        report[f"drift_{preset}"] = {"scores": d["scores"], "ratios": d["ratios"], "fit_rows": d["fit_rows"],
                                     "drop_row": d["drop_row"], **DRIFT_SETTINGS}
        r = d["ratios"]
        worst_after = max(r["after"]["ay"], r["after"]["yaw_rate"])
        checks.append((f"drift, {preset}: after the drop online/offline RMSE ay {r['after']['ay']:.3f}, yaw_rate "
                       f"{r['after']['yaw_rate']:.3f} (<= 0.75)", worst_after <= 0.75))
        checks.append((f"drift, {preset}: before the drop online/offline RMSE at most "
                       f"{max(r['before'].values()):.3f} (<= 1.05)", max(r["before"].values()) <= 1.05))
    lam = OnlineIdentifier(study["models"]["paper"]["LMN"]).forgetting
    d = drifts["paper"]
    print(f"\nOnline identifier (validity-weighted RLS, lambda {lam}) vs the offline network, one-step, prequential")
    print(f"drift: simulate({DRIFT_SETTINGS['n_samples']}, seed={DRIFT_SETTINGS['seed']}, scenario='drift'), "
          f"mu 1.0 -> 0.45 at row {d['drop_row'] + d['fit_rows']}; fit on the first {d['fit_rows']} rows; "
          "'after' starts when the 2 s ramp ends")
    print(format_online_table(rows))
    return report, drifts, checks


def bus_section(study, bar):
    """Replay -> virtual bus -> serve -> estimate frames, against the Python API's online run."""
    from ..canbus.demo import bus_round_trip
    bar.step("replaying the default test data through the CAN stack")
    trip = bus_round_trip(study["models"]["extended"]["LMN"], study["test"])
    print("\nOn the bus (in-process): lmn-replay -> virtual CAN bus -> serve -> LMN_ESTIMATE frames, extended model")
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


def run(args) -> int:
    from ..datasets import load_default_dataset
    from ..report import jsonable_results, plot_drift, plot_paper_figures
    from .progress import Progress

    t_start = time.perf_counter()
    bar = Progress(label="demo")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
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
        figures = [str(p) for p in plot_paper_figures(study, out)]
        figures += [str(plot_drift(d, out)) for d in drifts.values()]
    report = {"data": {"rows": len(df), "noise_std": df.attrs["noise_std"], "generator": df.attrs.get("generator")},
              "protocol": {"train_fraction": 0.7, "train_rows": len(study["train"]), "test_rows": len(study["test"])},
              "offline": jsonable_results(study["results"]), "online": jsonable_results(online_report),
              "bus": jsonable_results({k: v for k, v in trip.items()
                                       if k not in ("estimates", "status", "reference")}),
              "checks": [{"check": t, "ok": bool(ok)} for t, ok in checks],
              "figures": figures}
    for preset, models in study["models"].items():
        models["LMN"].save(out / f"model_{preset}.json")
    (out / "report.json").write_text(json.dumps(report, indent=1) + "\n")
    print(f"\nwrote {len(figures)} figures, models and report.json to {out}/ in {time.perf_counter() - t_start:.1f} s")
    return 0
