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


def run(args) -> int:
    from ..datasets import load_default_dataset
    from ..report import format_offline_table, jsonable_results, offline_study, plot_paper_figures
    from .progress import Progress

    t_start = time.perf_counter()
    bar = Progress(label="demo")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    df = load_default_dataset()
    noise = df.attrs["noise_std"]
    bar.step(f"default data set: {len(df)} rows at 10 Hz ({df.attrs.get('generator', '')})")
    study = offline_study(df, with_mlp=not args.no_mlp, progress=bar.step)
    print()
    print("Offline identification, default data: first 70 % train, last 30 % test (Tables 2-4 of the paper)")
    print(format_offline_table(study["results"], noise))
    if "MLP" in study["results"]["paper"]:
        print(f"MLP: {study['results']['paper']['MLP']['description']}")
    checks = offline_checks(study["results"], noise)
    print("\nChecks:")
    for text, ok in checks:
        print(f"  [{'ok' if ok else 'FAIL'}] {text}")
    figures = []
    if not args.no_figures:
        bar.step("writing figures")
        figures = [str(p) for p in plot_paper_figures(study, out)]
    report = {"data": {"rows": len(df), "noise_std": noise, "generator": df.attrs.get("generator")},
              "protocol": {"train_fraction": 0.7, "train_rows": len(study["train"]), "test_rows": len(study["test"])},
              "offline": jsonable_results(study["results"]),
              "checks": [{"check": t, "ok": bool(ok)} for t, ok in checks],
              "figures": figures}
    for preset, models in study["models"].items():
        models["LMN"].save(out / f"model_{preset}.json")
    (out / "report.json").write_text(json.dumps(report, indent=1) + "\n")
    print(f"\nwrote {len(figures)} figures, models and report.json to {out}/ in {time.perf_counter() - t_start:.1f} s")
    return 0
