"""The seed paper's study on a drive: LMN vs linear ARX vs MLP, tables and figures (an edge: plots, files).

Protocol (section 4): the first 70 % of the rows train, the last 30 % test; RMSE and NMSE (eqs. 15-17) on the test
part, in one-step (NARX, as the paper reports) and simulation (free-run) mode, for both regressor presets.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pandas as pd

from .baselines import MLPIdentifier, linear_arx
from .identifier import MODES, VehicleIdentifier
from .metrics import score_outputs
from .schema import INPUTS, OUTPUTS, UNITS

__all__ = ["PAPER_RESULTS", "split_train_test", "offline_study", "format_offline_table", "plot_paper_figures"]

# Table 2-4 of the paper (test data): RMSE, NMSE and size of the LMN; RMSE, NMSE of the MLP
PAPER_RESULTS = {
    "vx": {"lmn_rmse": 0.0059, "lmn_nmse": 0.0024, "mlp_rmse": 0.0203, "mlp_nmse": 0.0283, "leaves": 5},
    "ay": {"lmn_rmse": 0.0846, "lmn_nmse": 0.0827, "mlp_rmse": 0.2921, "mlp_nmse": 0.9851, "leaves": None},
    "yaw_rate": {"lmn_rmse": 0.0012, "lmn_nmse": 0.0090, "mlp_rmse": 0.0041, "mlp_nmse": 0.1097, "leaves": 4},
}

MODEL_NAMES = ("LMN", "ARX", "MLP")


def split_train_test(df: pd.DataFrame, train_fraction: float = 0.7) -> tuple[pd.DataFrame, pd.DataFrame]:
    """First ``train_fraction`` of the rows, and the rest (time order kept)."""
    k = int(round(train_fraction * len(df)))
    return df.iloc[:k].reset_index(drop=True), df.iloc[k:].reset_index(drop=True)


def _models(preset: str, with_mlp: bool) -> dict:
    models = {"LMN": VehicleIdentifier(preset), "ARX": linear_arx(preset)}
    if with_mlp:
        models["MLP"] = MLPIdentifier(preset)
    return models


def offline_study(df: pd.DataFrame, presets=("paper", "extended"), with_mlp: bool = True, progress=None) -> dict:
    """Fit every model on the first 70 %, score it on the last 30 %; returns results and the fitted models.

    Returns
    -------
    dict
        ``results[preset][model]`` = ``{"fit_time_s", "leaves": {output: M}, "scores": {mode: {output: {rmse,
        nmse, n}}}}``; ``models[preset][model]`` the fitted identifiers; ``predictions[preset][model][mode]`` the
        test predictions.
    """
    train, test = split_train_test(df)
    results, fitted, predictions = {}, {}, {}
    for preset in presets:
        results[preset], fitted[preset], predictions[preset] = {}, {}, {}
        for name, model in _models(preset, with_mlp).items():
            if progress:
                progress(f"{preset}: fitting {name}")
            t0 = time.perf_counter()
            model.fit(train)
            fit_time = time.perf_counter() - t0
            scores, preds = {}, {}
            for mode in MODES:
                pred = model.predict(test, mode)
                preds[mode] = pred
                scores[mode] = _score(test, pred)
            results[preset][name] = {"fit_time_s": fit_time,
                                     "leaves": {c: int(model.networks_[c].n_leaves) for c in OUTPUTS},
                                     "scores": scores}
            if name == "MLP":
                results[preset][name]["description"] = model.describe()
            fitted[preset][name] = model
            predictions[preset][name] = preds
    return {"results": results, "models": fitted, "predictions": predictions, "train": train, "test": test}


def _score(test: pd.DataFrame, pred: pd.DataFrame, rows: slice = slice(None)) -> dict:
    """RMSE, NMSE, n of every output over ``rows``."""
    return score_outputs({c: test[c].to_numpy()[rows] for c in OUTPUTS}, {c: pred[c].to_numpy()[rows] for c in OUTPUTS})


def format_offline_table(results: dict, noise_std: dict | None = None) -> str:
    """A text table like the paper's Tables 2-4, the paper's own figures beside ours."""
    lines = []
    head = (f"{'output':<9} {'preset':<9} {'model':<5} {'leaves':>6} {'fit s':>7} | {'1-step RMSE':>11} "
            f"{'NMSE':>8} | {'sim. RMSE':>10} {'NMSE':>8} | {'paper RMSE':>10} {'NMSE':>7}")
    lines.append(head)
    lines.append("-" * len(head))
    for out in OUTPUTS:
        for preset, per_model in results.items():
            for name, r in per_model.items():
                one, sim = r["scores"]["one-step"][out], r["scores"]["simulation"][out]
                paper = ""
                if preset == "paper" and name in ("LMN", "MLP"):
                    key = name.lower()
                    paper = f"{PAPER_RESULTS[out][key + '_rmse']:>10.4f} {PAPER_RESULTS[out][key + '_nmse']:>7.4f}"
                leaves = r["leaves"][out] if name != "MLP" else "-"
                lines.append(f"{out:<9} {preset:<9} {name:<5} {leaves!s:>6} {r['fit_time_s']:>7.3f} | "
                             f"{one['rmse']:>11.5f} {one['nmse']:>8.2e} | {sim['rmse']:>10.5f} {sim['nmse']:>8.2e}"
                             f" | {paper}")
        if noise_std and out in noise_std:
            lines.append(f"{'':<9} noise std of {out}: {noise_std[out]:g} {UNITS[out]} "
                         f"(2x = {2 * noise_std[out]:g})")
        lines.append("")
    return "\n".join(lines)


def plot_paper_figures(study: dict, out_dir, preset: str = "paper", mode: str = "one-step") -> list[Path]:
    """The paper's figures: fig. 5 (inputs and outputs of the data set), figs. 6-11 (per output: estimate vs
    actual, and estimation error, LMN vs MLP, on the test data). Returns the PNG paths."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    df = pd.concat([study["train"], study["test"]], ignore_index=True)
    n_train = len(study["train"])
    fig, axes = plt.subplots(6, 1, figsize=(10, 12), sharex=True)
    for ax, c in zip(axes, INPUTS + OUTPUTS):
        ax.plot(df["t"], df[c], lw=0.7)
        ax.axvline(df["t"].iloc[n_train], color="k", ls="--", lw=0.8)
        ax.set_ylabel(f"{c} [{UNITS[c]}]")
        ax.grid(alpha=0.3)
    axes[0].set_title("Fig. 5: inputs and outputs of the data set (dashed: train | test)")
    axes[-1].set_xlabel("t [s]")
    fig.tight_layout()
    p = out_dir / "fig05_dataset.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    paths.append(p)

    test = study["test"]
    preds = study["predictions"][preset]
    number = 6
    for out in OUTPUTS:
        for kind in ("estimate", "error"):
            fig, ax = plt.subplots(figsize=(10, 3.6))
            if kind == "estimate":
                ax.plot(test["t"], test[out], color="k", lw=0.8, label="measured")
            for name, color in (("LMN", "tab:blue"), ("MLP", "tab:red")):
                if name not in preds:
                    continue
                est = preds[name][mode][out]
                y = est if kind == "estimate" else test[out] - est
                ax.plot(test["t"], y, color=color, lw=0.8, label=name)
            ax.set_ylabel(f"{out} {'' if kind == 'estimate' else 'error '}[{UNITS[out]}]")
            ax.set_xlabel("t [s]")
            ax.grid(alpha=0.3)
            ax.legend(loc="upper right")
            ax.set_title(f"Fig. {number}: {out}, {'estimated vs actual' if kind == 'estimate' else 'estimation error'}"
                         f" ({preset} regressors, {mode}, test data)")
            fig.tight_layout()
            p = out_dir / f"fig{number:02d}_{out}_{kind}.png"
            fig.savefig(p, dpi=110)
            plt.close(fig)
            paths.append(p)
            number += 1
    return paths


def jsonable_results(results: dict) -> dict:
    """The results without numpy scalars (for the JSON report)."""
    def conv(o):
        if isinstance(o, dict):
            return {k: conv(v) for k, v in o.items()}
        if isinstance(o, (list, tuple)):
            return [conv(v) for v in o]
        if isinstance(o, (np.floating, np.integer)):
            return o.item()
        if isinstance(o, float) and not np.isfinite(o):
            return None
        return o
    return conv(results)


def online_vs_offline(ident: VehicleIdentifier, test: pd.DataFrame, segments: dict | None = None, **online_kw):
    """Offline (one-step) against online (prequential RLS) estimates on ``test``, scored per segment.

    ``segments`` maps a name to a slice of rows (default: the whole drive). Returns ``(scores, offline, online)``
    with ``scores[segment][model][output] = {rmse, nmse, n}``.
    """
    from .online import OnlineIdentifier

    offline = ident.predict(test, "one-step")
    online = OnlineIdentifier(ident, **online_kw).run(test)
    segments = segments or {"all": slice(0, len(test))}
    scores = {}
    for seg, sl in segments.items():
        scores[seg] = {"offline": _score(test, offline, sl), "online": _score(test, online, sl)}
    return scores, offline, online


DRIFT_SETTINGS = {"n_samples": 4000, "seed": 0, "fit_fraction": 0.7, "settle_s": 2.0}


def drift_study(preset: str = "paper", n_samples: int = DRIFT_SETTINGS["n_samples"],
                seed: int = DRIFT_SETTINGS["seed"], **online_kw) -> dict:
    """The ``drift`` scenario: fit offline on the first 70 % of the rows before the friction drop, then run the
    offline and the online identifier over the rest of the drive, across the drop.

    Scored separately before the drop (rows after the fit, before the ramp starts) and after it (from the end
    of the 2 s ramp on).
    """
    from .simulator import simulate

    df = simulate(n_samples, seed=seed, scenario="drift")
    k_drop = df.attrs["drop_index"]
    n_fit = int(DRIFT_SETTINGS["fit_fraction"] * k_drop)
    fit, run = df.iloc[:n_fit], df.iloc[n_fit:].reset_index(drop=True)
    ident = VehicleIdentifier(preset).fit(fit)
    k = k_drop - n_fit
    settle = int(round(DRIFT_SETTINGS["settle_s"] / 0.1))
    segments = {"before": slice(0, k), "after": slice(k + settle, len(run))}
    scores, offline, online = online_vs_offline(ident, run, segments, **online_kw)
    ratios = {seg: {c: scores[seg]["online"][c]["rmse"] / scores[seg]["offline"][c]["rmse"] for c in OUTPUTS}
              for seg in segments}
    return {"preset": preset, "scores": scores, "ratios": ratios, "run": run, "offline": offline,
            "online": online, "drop_row": k, "fit_rows": n_fit, "n_samples": n_samples, "seed": seed}


def format_online_table(rows: dict) -> str:
    """``rows[label] = scores`` (as from :func:`online_vs_offline`): RMSE offline vs online and the ratio."""
    head = f"{'case':<28} {'output':<9} {'offline RMSE':>12} {'online RMSE':>12} {'online/offline':>15}"
    lines = [head, "-" * len(head)]
    for label, scores in rows.items():
        for out in OUTPUTS:
            a, b = scores["offline"][out]["rmse"], scores["online"][out]["rmse"]
            lines.append(f"{label:<28} {out:<9} {a:>12.5f} {b:>12.5f} {b / a:>15.3f}")
    return "\n".join(lines)


def plot_drift(study: dict, out_dir) -> Path:
    """Offline vs online estimation error across the friction drop (one panel per output)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    run, off, on = study["run"], study["offline"], study["online"]
    fig, axes = plt.subplots(4, 1, figsize=(10, 10), sharex=True)
    axes[0].plot(run["t"], run["mu"], color="k")
    axes[0].set_ylabel("mu [1]")
    axes[0].set_title(f"Drift: friction drop at t = {run['t'].iloc[study['drop_row']]:.0f} s; offline vs online "
                      f"({study['preset']} regressors)")
    for ax, out in zip(axes[1:], OUTPUTS):
        ax.plot(run["t"], run[out] - off[out], color="tab:red", lw=0.6, label="offline error")
        ax.plot(run["t"], run[out] - on[out], color="tab:blue", lw=0.6, label="online error")
        ax.axvline(run["t"].iloc[study["drop_row"]], color="k", ls="--", lw=0.8)
        ax.set_ylabel(f"{out} error [{UNITS[out]}]")
        ax.grid(alpha=0.3)
        ax.legend(loc="upper left")
    axes[-1].set_xlabel("t [s]")
    fig.tight_layout()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    p = out_dir / f"fig12_drift_{study['preset']}.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    return p
