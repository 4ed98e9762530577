"""Tables and figures of the studies (:mod:`online_lmn.studies`): an edge, plots and text only.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from .schema import INPUTS, OUTPUTS, UNITS

__all__ = ["PAPER_RESULTS", "format_offline_table", "format_virtual_sensor_table", "format_online_table",
           "plot_paper_figures", "plot_virtual_sensor", "plot_drift", "jsonable_results"]

# Table 2-4 of the paper (test data): RMSE, NMSE and size of the LMN; RMSE, NMSE of the MLP
PAPER_RESULTS = {
    "vx": {"lmn_rmse": 0.0059, "lmn_nmse": 0.0024, "mlp_rmse": 0.0203, "mlp_nmse": 0.0283, "leaves": 5},
    "ay": {"lmn_rmse": 0.0846, "lmn_nmse": 0.0827, "mlp_rmse": 0.2921, "mlp_nmse": 0.9851, "leaves": None},
    "yaw_rate": {"lmn_rmse": 0.0012, "lmn_nmse": 0.0090, "mlp_rmse": 0.0041, "mlp_nmse": 0.1097, "leaves": 4},
}


def format_offline_table(study: dict, noise_std: dict | None = None) -> str:
    """A text table like the paper's Tables 2-4, every mode side by side, the paper's own figures beside ours.

    ``fit s`` is the time to fit all three networks of the model (the same figure on each output's row).
    """
    results = study["results"]
    lines = []
    head = (f"{'output':<9} {'preset':<9} {'model':<7} {'leaves':>6} {'fit s':>6} | {'1-step RMSE':>11} "
            f"{'NMSE':>8} | {'virt.sensor':>11} {'NMSE':>8} {'max|est|':>8} | {'sim. RMSE':>10} | "
            f"{'paper RMSE':>10} {'NMSE':>7}")
    lines.append(head)
    lines.append("-" * len(head))
    st, ekf = study.get("single_track"), study.get("single_track_ekf")
    for out in OUTPUTS:
        for preset, per_model in results.items():
            for name, r in per_model.items():
                one, vs, sim = (r["scores"][m][out] for m in ("one-step", "virtual-sensor", "simulation"))
                paper = ""
                if preset == "paper" and name in ("LMN", "MLP"):
                    key = name.lower()
                    paper = f"{PAPER_RESULTS[out][key + '_rmse']:>10.4f} {PAPER_RESULTS[out][key + '_nmse']:>7.4f}"
                leaves = r["leaves"][out] if name != "MLP" else "-"
                lines.append(f"{out:<9} {preset:<9} {name:<7} {leaves!s:>6} {r['fit_time_s']:>6.2f} | "
                             f"{one['rmse']:>11.5f} {one['nmse']:>8.2e} | {vs['rmse']:>11.5f} {vs['nmse']:>8.2e} "
                             f"{vs['max_abs']:>8.4g} | {sim['rmse']:>10.5f} | {paper}")
        for name, m in (("1-track", st), ("EKF", ekf)):
            if m and out in m["scores"]["virtual-sensor"]:
                vs = m["scores"]["virtual-sensor"][out]
                sim = f"{vs['rmse']:>10.5f}" if name == "1-track" else f"{'-':>10}"
                lines.append(f"{out:<9} {'-':<9} {name:<7} {'-':>6} {m['fit_time_s']:>6.2f} | {'-':>11} {'':>8} | "
                             f"{vs['rmse']:>11.5f} {vs['nmse']:>8.2e} {vs['max_abs']:>8.4g} | {sim} |")
        if noise_std and out in noise_std:
            lines.append(f"{'':<9} noise std of {out}: {noise_std[out]:g} {UNITS[out]} "
                         f"(2x = {2 * noise_std[out]:g}, 3x = {3 * noise_std[out]:g})")
        lines.append("")
    lines.append("LMN: trained one-step (the paper's equation error); LMN-sim: trained for free run; 1-track: the "
                 "linear single-track model (output error), whose ay and yaw rate are always free-running; "
                 "EKF: that model online, tracking its stiffness, steering gain and offset, each output's virtual "
                 "sensor reading the other output; fit s: all three networks")
    return "\n".join(lines)


def format_virtual_sensor_table(study: dict, preset: str = "extended", noise_std: dict | None = None) -> str:
    """The virtual sensors of one preset against the single-track model: RMSE, RMSE / noise std, RMSE / the
    single-track model's, one-step RMSE beside them."""
    st = study.get("single_track", {}).get("scores", {}).get("virtual-sensor", {})
    ekf = study.get("single_track_ekf", {}).get("scores", {}).get("virtual-sensor", {})
    head = (f"{'output':<9} {'model':<8} | {'virt.sensor':>11} {'/ sigma':>8} {'/ 1-track':>9} | {'1-step RMSE':>11}")
    lines = [head, "-" * len(head)]
    for out in ("ay", "yaw_rate", "vx"):
        sd = (noise_std or {}).get(out)
        for name, r in study["results"][preset].items():
            vs, one = r["scores"]["virtual-sensor"][out], r["scores"]["one-step"][out]
            ratio = f"{vs['rmse'] / st[out]['rmse']:>9.3f}" if out in st else f"{'-':>9}"
            sig = f"{vs['rmse'] / sd:>8.2f}" if sd else f"{'-':>8}"
            lines.append(f"{out:<9} {name:<8} | {vs['rmse']:>11.5f} {sig} {ratio} | {one['rmse']:>11.5f}")
        if out in st:
            sig = f"{st[out]['rmse'] / sd:>8.2f}" if sd else f"{'-':>8}"
            lines.append(f"{out:<9} {'1-track':<8} | {st[out]['rmse']:>11.5f} {sig} {1.0:>9.3f} | {'-':>11}")
        if out in ekf and out in st:
            sig = f"{ekf[out]['rmse'] / sd:>8.2f}" if sd else f"{'-':>8}"
            lines.append(f"{out:<9} {'EKF':<8} | {ekf[out]['rmse']:>11.5f} {sig} "
                         f"{ekf[out]['rmse'] / st[out]['rmse']:>9.3f} | {'-':>11}")
    return "\n".join(lines)


def format_outage_table(outages: dict, noise_std: dict | None = None) -> str:
    """:func:`online_lmn.studies.outage_study`'s virtual sensors by outage length: RMSE (and / noise std) per model,
    one column per length."""
    labels = list(next(iter(outages.values())))
    head = f"{'output':<9} {'model':<8} | " + " ".join(f"{label:>15}" for label in labels)
    lines = [head, "-" * len(head)]
    for out in ("ay", "yaw_rate", "vx"):
        sd = (noise_std or {}).get(out)
        for name, by in outages.items():
            if out not in by[labels[0]]:
                continue
            cells = [by[label][out]["rmse"] for label in labels]
            lines.append(f"{out:<9} {name:<8} | " + " ".join(
                f"{f'{v:.3g} ({v / sd:.1f})' if sd else f'{v:.4g}':>15}" for v in cells))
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
            if kind == "estimate":  # the estimates sit on the measurement: their error below, on its own scale
                fig, (ax, ax_err) = plt.subplots(2, 1, figsize=(10, 5.4), sharex=True,
                                                 gridspec_kw={"height_ratios": [2, 1]})
                ax.plot(test["t"], test[out], color="k", lw=0.8, label="measured")
            else:
                fig, ax = plt.subplots(figsize=(10, 3.6))
                ax_err = None
            for name, color in (("LMN", "tab:blue"), ("MLP", "tab:red")):
                if name not in preds:
                    continue
                est = preds[name][mode][out]
                y = est if kind == "estimate" else test[out] - est
                ax.plot(test["t"], y, color=color, lw=0.8, alpha=0.8, label=name)
                if ax_err is not None:
                    ax_err.plot(test["t"], test[out] - est, color=color, lw=0.6, alpha=0.7, label=name)
            ax.set_ylabel(f"{out} {'' if kind == 'estimate' else 'error '}[{UNITS[out]}]")
            for a in (ax, ax_err):
                if a is not None:
                    a.grid(alpha=0.3)
                    a.legend(loc="upper right", fontsize=8)
            if ax_err is not None:
                ax_err.set_ylabel(f"error [{UNITS[out]}]")
            (ax_err or ax).set_xlabel("t [s]")
            ax.set_title(f"Fig. {number}: {out}, {'estimated vs actual' if kind == 'estimate' else 'estimation error'}"
                         f" ({preset} regressors, {mode}, test data)")
            fig.tight_layout()
            p = out_dir / f"fig{number:02d}_{out}_{kind}.png"
            fig.savefig(p, dpi=110)
            plt.close(fig)
            paths.append(p)
            number += 1
    return paths


def plot_virtual_sensor(study: dict, out_dir, preset: str = "extended") -> Path:
    """Fig. 13: the virtual sensors of ay and yaw rate on the test data (each output's measurement blanked, the
    other outputs measured), the LMN trained for free run and trained one-step against the single-track model;
    estimates above, errors below."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    test, preds = study["test"], study["predictions"][preset]
    st = study.get("single_track", {}).get("prediction")
    ekf = study.get("single_track_ekf", {}).get("prediction")
    series = [("LMN-sim", "tab:blue", preds.get("LMN-sim", {}).get("virtual-sensor")),
              ("LMN", "tab:green", preds.get("LMN", {}).get("virtual-sensor")),
              ("single-track", "tab:red", st), ("single-track EKF", "tab:orange", ekf)]
    fig, axes = plt.subplots(4, 1, figsize=(10, 11), sharex=True)
    for i, out in enumerate(("ay", "yaw_rate")):
        top, bottom = axes[2 * i], axes[2 * i + 1]
        top.plot(test["t"], test[out], color="k", lw=0.9, label="measured")
        for name, color, pred in series:
            if pred is None:
                continue
            top.plot(test["t"], pred[out], color=color, lw=0.7, alpha=0.85, label=name)
            bottom.plot(test["t"], test[out] - pred[out], color=color, lw=0.7, alpha=0.75, label=name)
        top.set_ylabel(f"{out} [{UNITS[out]}]")
        bottom.set_ylabel(f"{out} error [{UNITS[out]}]")
        for ax in (top, bottom):
            ax.grid(alpha=0.3)
            ax.legend(loc="upper right", fontsize=8)
    axes[0].set_title(f"Fig. 13: virtual sensors on the test data ({preset} regressors): each output's measurement "
                      "blanked, the others measured", fontsize=10)
    axes[-1].set_xlabel("t [s]")
    fig.tight_layout()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    p = out_dir / "fig13_virtual_sensor.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    return p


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


def format_online_table(rows: dict) -> str:
    """``rows[label] = scores`` (as from :func:`online_vs_offline`): RMSE offline vs online and the ratio."""
    width = max([28, *map(len, rows)])
    head = f"{'case':<{width}} {'output':<9} {'offline RMSE':>12} {'online RMSE':>12} {'online/offline':>15}"
    lines = [head, "-" * len(head)]
    for label, scores in rows.items():
        for out in OUTPUTS:
            a, b = scores["offline"][out]["rmse"], scores["online"][out]["rmse"]
            lines.append(f"{label:<{width}} {out:<9} {a:>12.5f} {b:>12.5f} {b / a:>15.3f}")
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
    axes[0].set_title(f"Fig. 12: friction drop at t = {run['t'].iloc[study['drop_row']]:.0f} s; offline vs online "
                      f"estimation error ({study['preset']} regressors)")
    for ax, out in zip(axes[1:], OUTPUTS):  # translucent, the offline error on top: neither hides the other
        ax.plot(run["t"], run[out] - on[out], color="tab:blue", lw=0.6, alpha=0.7, label="online error")
        ax.plot(run["t"], run[out] - off[out], color="tab:red", lw=0.6, alpha=0.55, label="offline error")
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
