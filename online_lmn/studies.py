"""Study protocols: the seed paper's offline study, the online identifier against the offline network, the
friction-drop (drift) study, and the acceptance thresholds the demo checks. Numbers only: tables and figures are
:mod:`online_lmn.report`'s.

Protocol (section 4 of the paper): the first 70 % of the rows train, the last 30 % test; RMSE and NMSE
(eqs. 15-17) on the test part, in one-step (NARX, as the paper reports), virtual-sensor and simulation (free-run)
mode. One-step scores are reported beside the free-run ones, never instead of them: the measured output lags
make even persistence look good one step ahead.
"""

from __future__ import annotations

import copy
import functools
import time

import numpy as np
import pandas as pd

from .baselines import MLPIdentifier, SingleTrack, SingleTrackEKF, linear_arx
from .flags import Flags
from .identifier import PREDICTION_MODES, VehicleIdentifier
from .metrics import score_outputs
from .outage import outage_rows, outage_windows
from .schema import INPUTS, OPTIONAL, OUTPUTS, SAMPLE_PERIOD, validate_drive

__all__ = ["ACCEPTANCE", "split_train_test", "prequential", "online_virtual_sensor", "offline_study",
           "online_vs_offline", "drift_study", "DRIFT_SETTINGS", "MODEL_NAMES"]

ACCEPTANCE = {
    "extended_one_step_noise": 2.0,  # extended preset, one-step RMSE at most this many sensor-noise std
    "virtual_sensor_noise": 3.0,  # extended preset trained for free run, ay and yaw_rate virtual sensors
    "virtual_sensor_vs_single_track": 1.0,  # ... RMSE at most this share of the single-track model's
    "drift_after": 0.75,  # online / offline RMSE after the friction drop (ay, yaw_rate)
    "drift_before": 1.05,  # ... before it (every output)
}
"""The demo's acceptance thresholds (one place; the demo, the tests and the benchmarks read them here)."""

MODEL_NAMES = ("LMN", "LMN-sim", "ARX", "MLP")
"""``LMN``: trained by the paper's method (one-step, equation error); ``LMN-sim``: trained for free run."""

DRIFT_SETTINGS = {"n_samples": 4000, "seed": 0, "fit_fraction": 0.7, "settle_s": 2.0}


def split_train_test(df: pd.DataFrame, train_fraction: float = 0.7) -> tuple[pd.DataFrame, pd.DataFrame]:
    """First ``train_fraction`` of the rows, and the rest (time order kept)."""
    k = int(round(train_fraction * len(df)))
    return df.iloc[:k].reset_index(drop=True), df.iloc[k:].reset_index(drop=True)


def prequential(online, df: pd.DataFrame, progress=None) -> pd.DataFrame:
    """Prequential run of an :class:`~online_lmn.online.OnlineIdentifier` over a drive: each row is estimated,
    then learned. A NaN output in the table is a missing measurement (virtual sensor). Returns ``t``, the
    estimates, and ``<output>_mode`` / ``<output>_flags`` per output."""
    inputs = tuple(s for s in online.signals if s not in online.outputs)
    present = tuple(c for c in OUTPUTS if c in df.columns)
    df = validate_drive(df, min_rows=1, source="data", allow_missing_outputs=True, columns=("t",) + inputs + present)
    cols = [c for c in INPUTS + OPTIONAL + OUTPUTS if c in df.columns]
    arr = df[cols].to_numpy(dtype=float)
    n, names = len(df), online.outputs
    est = np.full((n, len(names)), np.nan)
    modes = np.empty((n, len(names)), dtype=object)
    flags = np.zeros((n, len(names)), dtype=np.int64)
    for i in range(n):
        res = online.step(dict(zip(cols, arr[i])))
        for k, name in enumerate(names):
            r = res[name]
            est[i, k], modes[i, k], flags[i, k] = r.value, r.mode, int(r.flags)
        if progress is not None and i % 500 == 0:
            progress(i)
    out = pd.DataFrame({"t": df["t"].to_numpy()})
    for k, name in enumerate(names):
        out[name] = est[:, k]
    for k, name in enumerate(names):
        out[f"{name}_mode"] = modes[:, k]
        out[f"{name}_flags"] = flags[:, k]
    return out


def online_virtual_sensor(make, df: pd.DataFrame, progress=None) -> tuple[pd.DataFrame, dict]:
    """Each output's virtual sensor as the online learner runs it: for each output in turn, a learner from
    ``make()`` (an :class:`~online_lmn.online.OnlineIdentifier`, fresh or resumed) runs :func:`prequential` over
    ``df`` with that output's measurement blanked after the first ``max_lag`` rows, the other outputs measured and
    their networks learning. Returns the table of :func:`prequential` with each output's columns (estimate, mode,
    flags) from its own run, and each run's counters (output -> counters). The rows before ``max_lag`` are initial
    conditions, as in ``VehicleIdentifier.predict(mode="virtual-sensor")``: their estimates are NaN here.
    ``progress(i)`` is told the rows done over all the runs (``len(outputs) * len(df)`` in all)."""
    out, counters, first = None, {}, make()
    for k, name in enumerate(first.outputs):
        online = first if k == 0 else make()
        blanked = df.copy()
        if name in blanked.columns:
            blanked.loc[blanked.index[online.max_lag:], name] = np.nan
        else:
            blanked[name] = np.nan
        run = prequential(online, blanked, None if progress is None else lambda i, k=k: progress(k * len(df) + i))
        run.loc[run.index[:online.max_lag], name] = np.nan
        if out is None:
            out = run
        else:
            out[[name, f"{name}_mode", f"{name}_flags"]] = run[[name, f"{name}_mode", f"{name}_flags"]]
        counters[name] = dict(online.counters_)
    return out, counters


def online_outages(online, df: pd.DataFrame, outage, progress=None) -> tuple[pd.DataFrame, dict]:
    """Each output's virtual sensor over sensor outages of ``outage`` seconds (:mod:`online_lmn.outage`) as the
    online learner runs them: ``online`` runs :func:`prequential` over ``df`` with every sensor, learning; at each
    outage's start a copy of it runs the outage's rows once per output, that output's measurement blanked and the
    others measured (their networks learning, in the copy), and is dropped, so every outage meets the learner as
    every sensor left it. Returns the table of the learner's run, each output's columns (estimate, mode, flags)
    those of its outages (NaN over the first ``max_lag`` rows, the initial conditions), and per output what its
    outages' copies counted, summed. ``progress(i)`` is told the rows done over all the runs (``(1 + outputs) *
    len(df)``)."""
    width = outage_rows(outage)
    names, lag = online.outputs, online.max_lag
    parts, outs = [], {o: [] for o in names}
    counters = {o: dict.fromkeys(online.counters_, 0) for o in names}
    done = [0]

    def step(learner, rows):
        run = prequential(learner, rows)
        done[0] += len(rows)
        if progress is not None:
            progress(done[0])
        return run

    cuts = [(0, lag)] + outage_windows(len(df), lag, width)
    for start, stop in cuts:
        rows = df.iloc[start:stop]
        if start >= lag:
            for o in names:
                learner, blanked = copy.deepcopy(online), rows.copy()
                blanked[o] = np.nan
                before = dict(learner.counters_)
                outs[o].append(step(learner, blanked)[[o, f"{o}_mode", f"{o}_flags"]])
                for key, v in learner.counters_.items():
                    counters[o][key] += v - before[key]
        parts.append(step(online, rows))
    out = pd.concat(parts, ignore_index=True)
    for o in names:
        cols = [o, f"{o}_mode", f"{o}_flags"]
        mine = pd.concat(outs[o], ignore_index=True)
        out.loc[out.index[lag:], cols] = mine.to_numpy()
        out.loc[out.index[:lag], o] = np.nan
    return out, counters


def _models(preset: str, with_mlp: bool, names) -> dict:
    makers = {"LMN": lambda: VehicleIdentifier(preset, training="one-step"),
              "LMN-sim": lambda: VehicleIdentifier(preset, training="simulation"),
              "ARX": lambda: linear_arx(preset),
              "MLP": lambda: MLPIdentifier(preset, target="delta" if preset == "extended" else "level")}
    return {n: makers[n]() for n in names if n in makers and (with_mlp or n != "MLP")}


def offline_study(df: pd.DataFrame, presets=("paper", "extended"), with_mlp: bool = True, progress=None,
                  with_single_track: bool = True, models=MODEL_NAMES) -> dict:
    """Fit every model on the first 70 %, score it on the last 30 % in every mode; returns results and models.

    Returns
    -------
    dict
        ``results[preset][model]`` = ``{"fit_time_s", "leaves": {output: M}, "scores": {mode: {output: {rmse,
        nmse, n, max_abs, saturated}}}}``; ``models[preset][model]`` the fitted identifiers;
        ``predictions[preset][model][mode]`` the test predictions; ``single_track`` the fitted single-track model
        with its scores and predictions (virtual-sensor mode only: it never reads a measured ay or yaw rate).
    """
    train, test = split_train_test(df)
    results, fitted, predictions = {}, {}, {}
    for preset in presets:
        results[preset], fitted[preset], predictions[preset] = {}, {}, {}
        for name, model in _models(preset, with_mlp, models).items():
            if progress:
                progress(f"{preset}: fitting {name}")
            t0 = time.perf_counter()
            model.fit(train)
            fit_time = time.perf_counter() - t0
            scores, preds = {}, {}
            for mode in PREDICTION_MODES:  # one run per mode for both the scores and the figures
                scores[mode], preds[mode] = model.score(test, mode, return_predictions=True)
            results[preset][name] = {"fit_time_s": fit_time,
                                     "leaves": {c: int(model.networks_[c].n_leaves) for c in OUTPUTS},
                                     "scores": scores}
            if name == "MLP":
                results[preset][name]["description"] = model.describe()
            fitted[preset][name] = model
            predictions[preset][name] = preds
    study = {"results": results, "models": fitted, "predictions": predictions, "train": train, "test": test}
    if with_single_track:
        if progress:
            progress("fitting the single-track model")
        t0 = time.perf_counter()
        st = SingleTrack().fit(train)
        fit_time = time.perf_counter() - t0
        st_scores, st_pred = st.score(test, return_predictions=True)
        study["single_track"] = {"model": st, "fit_time_s": fit_time, "parameters": st.params_, "offsets": st.offsets_,
                                 "scores": {"virtual-sensor": st_scores}, "prediction": st_pred}
        t0 = time.perf_counter()
        ekf = SingleTrackEKF().seed(st, train)
        fit_time += time.perf_counter() - t0
        ekf_scores, ekf_pred = ekf.score(test, return_predictions=True)
        study["single_track_ekf"] = {"model": ekf, "fit_time_s": fit_time, "scores": {"virtual-sensor": ekf_scores},
                                     "prediction": ekf_pred}
    return study


DEMO_OUTAGES = (1.0, 2.0, 5.0, 10.0, 30.0, None)
"""The outage lengths (s) of the demo's table; None: one outage as long as the test part (the plain virtual sensor)."""


def outage_study(study: dict, preset: str = "extended", outages=DEMO_OUTAGES) -> dict:
    """The virtual sensors of :func:`offline_study`'s LMN of ``preset`` (trained for free run), single-track model and
    filter over sensor outages of each length (:mod:`online_lmn.outage`) on its test part:
    ``{model: {label: scores}}``, the label ``"whole"`` for None."""
    models = {"LMN": study["models"][preset]["LMN-sim"]}
    for key, name in (("single_track", "1-track"), ("single_track_ekf", "EKF")):
        if key in study:
            models[name] = study[key]["model"]
    return {name: {("whole" if s is None else f"{s:g} s"): model.score(study["test"], "virtual-sensor", outage=s)
                   for s in outages} for name, model in models.items()}


def _score(test: pd.DataFrame, pred: pd.DataFrame, rows: slice = slice(None)) -> dict:
    """RMSE, NMSE, n of every output over ``rows``."""
    return score_outputs({c: test[c].to_numpy()[rows] for c in OUTPUTS}, {c: pred[c].to_numpy()[rows] for c in OUTPUTS})


def _segment_scores(test: pd.DataFrame, offline: pd.DataFrame, online: pd.DataFrame, segments: dict) -> dict:
    """``scores[segment][model][output]`` of the offline and the online estimates over each segment's rows."""
    return {seg: {"offline": _score(test, offline, sl), "online": _score(test, online, sl)}
            for seg, sl in segments.items()}


def online_vs_offline(ident: VehicleIdentifier, test: pd.DataFrame, segments: dict | None = None, **online_kw):
    """Offline (one-step) against online (prequential RLS) estimates on ``test``, scored per segment.

    ``segments`` maps a name to a slice of rows (default: the whole drive). Returns ``(scores, offline, online)``
    with ``scores[segment][model][output] = {rmse, nmse, n}``.
    """
    from .online import OnlineIdentifier

    offline = ident.predict(test, "one-step")
    online = prequential(OnlineIdentifier(ident, **online_kw), test)
    scores = _segment_scores(test, offline, online, segments or {"all": slice(0, len(test))})
    return scores, offline, online


@functools.lru_cache(maxsize=2)
def _drift_drive(n_samples: int, seed: int) -> pd.DataFrame:
    """The drift study's drive, simulated once per process: the demo studies it with both presets (its 4000 rows
    take the simulator about 7 s here). Callers take a copy."""
    from .simulator import simulate

    return simulate(n_samples, seed=seed, scenario="drift")


def drift_study(preset: str = "paper", n_samples: int = DRIFT_SETTINGS["n_samples"],
                seed: int = DRIFT_SETTINGS["seed"], training: str = "one-step", **online_kw) -> dict:
    """The ``drift`` scenario: fit offline on the first 70 % of the rows before the friction drop, then run the
    offline and the online identifier over the rest of the drive, across the drop.

    Scored separately before the drop (rows after the fit, before the ramp starts) and after it (from the end
    of the 2 s ramp on), one step ahead. Then the virtual sensors on the wet road (``virtual_sensor``): the
    learner's state after the first half of the rows after the drop (every sensor working), each output's sensor
    out in turn over the second half (:func:`online_virtual_sensor`, the other networks still learning), against
    the offline network's virtual sensor on the same rows, and the online baseline's (``virtual_sensor
    ["single_track_ekf"]``: the single-track EKF fitted on the LMN's rows, learning across the drop). ``resets``:
    per output, the drive's rows at which the learner reset its covariances on a detected change
    (:mod:`online_lmn.change`; the drop is at row ``fit_rows + drop_row``).
    """
    from .online import OnlineIdentifier

    df = _drift_drive(int(n_samples), int(seed)).copy()
    k_drop = df.attrs["drop_index"]
    n_fit = int(DRIFT_SETTINGS["fit_fraction"] * k_drop)
    fit, run = df.iloc[:n_fit], df.iloc[n_fit:].reset_index(drop=True)
    ident = VehicleIdentifier(preset, training=training).fit(fit)
    k = k_drop - n_fit
    settle = int(round(DRIFT_SETTINGS["settle_s"] / SAMPLE_PERIOD))
    segments = {"before": slice(0, k), "after": slice(k + settle, len(run))}
    # one prequential run over the whole drive (online_vs_offline's), paused half-way through the wet road to keep
    # a copy of the learner for the virtual sensors
    split = k + settle + (len(run) - k - settle) // 2
    offline = ident.predict(run, "one-step")
    learner = OnlineIdentifier(ident, **online_kw)
    head = prequential(learner, run.iloc[:split])
    wet = copy.deepcopy(learner)
    online = pd.concat([head, prequential(learner, run.iloc[split:])], ignore_index=True)
    scores = _segment_scores(run, offline, online, segments)
    ratios = {seg: {c: scores[seg]["online"][c]["rmse"] / scores[seg]["offline"][c]["rmse"] for c in OUTPUTS}
              for seg in segments}
    wet_vs = _wet_virtual_sensors(ident, wet, run.iloc[split:].reset_index(drop=True), split)
    wet_vs["single_track_ekf"] = ekf = dict(_wet_single_track(int(n_samples), int(seed), n_fit, split,
                                                             ident.max_lag_))  # a copy: cached for both presets
    ekf["learner_ratios"] = {c: wet_vs["scores"]["online"][c]["rmse"] / ekf["scores"][c]["rmse"] for c in ekf["scores"]}
    resets = {c: (np.flatnonzero(online[f"{c}_flags"].to_numpy() & int(Flags.RESET)) + n_fit).tolist()
              for c in OUTPUTS}
    return {"preset": preset, "training": training, "scores": scores, "ratios": ratios, "run": run,
            "offline": offline, "online": online, "drop_row": k, "fit_rows": n_fit, "n_samples": n_samples,
            "seed": seed, "virtual_sensor": wet_vs, "resets": resets}


@functools.lru_cache(maxsize=2)
def _wet_single_track(n_samples: int, seed: int, n_fit: int, split: int, lag: int) -> dict:
    """The online baseline on :func:`drift_study`'s wet rows: the single-track EKF fitted on the drive's first
    ``n_fit`` rows, run over the rest with both its sensors up to row ``split`` of it (learning across the drop, as
    the learner does) and on, for each of its outputs in turn, with that output's sensor blanked from ``split + lag``;
    scored on the rows the learner's virtual sensors are. Cached: it does not depend on the LMN's preset."""
    df = _drift_drive(n_samples, seed)
    fit, run = df.iloc[:n_fit], df.iloc[n_fit:].reset_index(drop=True)
    ekf = SingleTrackEKF().fit(fit)
    test = run.iloc[split:].reset_index(drop=True)
    pred = {}
    for o in ekf.outputs:
        est = ekf.run(run, measured=tuple(x for x in ekf.outputs if x != o), after=split + lag)[o].to_numpy(float)
        pred[o] = est[split:].copy()
        pred[o][:lag] = np.nan  # initial conditions, as the learner's
    scores = score_outputs({o: test[o].to_numpy() for o in ekf.outputs}, pred)
    return {"scores": scores, "q_scale": ekf.q_scale_}


def _wet_virtual_sensors(ident: VehicleIdentifier, learner, test: pd.DataFrame, learned_rows: int) -> dict:
    """:func:`drift_study`'s virtual sensors over ``test``: each output's run by a copy of ``learner`` (its state
    after the drive's rows before ``test``), and the offline network's, from the same measured initial conditions
    and scored on the same rows."""
    online, _ = online_virtual_sensor(lambda: copy.deepcopy(learner), test)
    offline = ident.predict(test, "virtual-sensor")
    scores = {"offline": _score(test, offline), "online": _score(test, online)}
    return {"scores": scores, "ratios": {c: scores["online"][c]["rmse"] / scores["offline"][c]["rmse"]
                                         for c in OUTPUTS}, "learned_rows": learned_rows, "rows": len(test)}
