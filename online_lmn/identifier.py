"""Dynamic identification of vx, ay and yaw_rate: one local model network per output in NARX form (section 3).

Prediction modes (:data:`PREDICTION_MODES`):

``one-step``
    Every regressor uses measured past outputs: what the paper reports, the networks' one-step-ahead prediction.
    Measured output lags make even persistence look good here; judge a model by the next two.
``virtual-sensor``
    For each output in turn, its measurement is blanked after the first ``max_lag`` rows (initial conditions) and
    the network runs on its own past estimates while the other outputs stay measured: the case of one sensor
    dropping out, which the online identifier's virtual-sensor mode serves. The column of each output is that
    output's own run.
``simulation``
    A free run of all three networks at once: no measured output after the first ``max_lag`` rows.

Training (``training``):

``one-step``
    The HBT (:mod:`online_lmn.hbt`) alone: equation error, the paper's method; its size chosen by one-step
    validation error.
``simulation``
    Trained for free run: the HBT grows the tree, its size is chosen by the virtual-sensor error on the hold-out
    (runs of 10 s, :data:`HOLDOUT_WINDOW`), its local models are re-estimated on every training row, the hold-out's
    too (step V of :mod:`online_lmn.hbt`), then the local parameters are refined by output error on the whole
    training drive (:mod:`online_lmn.noe`), where that lowers the hold-out's virtual-sensor error. Kept or not, the
    model has learned from the training drive's last rows: without the refit, a rejected refinement left the leaves
    as fitted on the rows before the hold-out, and on a drive whose road turns wet half-way the hold-out holds most
    of the training part's wet rows. (On 220 development drives the refit lowered ay's and the yaw rate's virtual
    sensors 1.5 %, the friction-drop drives' ay 7.8 %; on the check drives nobody tuned on, 2.2 % and 10 %: see
    ``bench/virtual_sensor_history.md``.) The networks of ay and the yaw rate are fitted on each drive alone and
    on the drive with its mirror image (``mirror``, :mod:`online_lmn.mirror`), and the one with the image stays
    unless the drive alone's does clearly better on the hold-out (:data:`~online_lmn.mirror.IMAGE_MARGIN`). Last,
    vx's leaves are re-estimated globally on every training row (``estimation``: their parameters jointly, by least
    squares on the network's blended one-step output, all but each leaf's own lags, which keep the values and the
    stability the fit gave them), where that lowers the hold-out's virtual-sensor error.

Either way every leaf's autoregressive part is kept stable (:mod:`online_lmn.stability`), and every estimate is
held inside its output's plausibility envelope (:mod:`online_lmn.envelope`): saturated and flagged, never
published as valid, when it leaves it; a virtual sensor of ay or the yaw rate also inside its kinematic band
around the measured partner (``kinematic_band_``, fitted from the training rows), its envelope stretched toward
that partner where the partner lies beyond it (:func:`online_lmn.envelope.banded`). With ``observer`` (the default)
the virtual sensors of the yaw rate and vx are corrected by the residual of the measured ay's network
(:mod:`online_lmn.observer`: the yaw rate's reported, vx's fed back).
"""

from __future__ import annotations

import dataclasses
import math
import time
import warnings

import numpy as np
import pandas as pd

from .envelope import (EXTRAPOLATION_MARGIN, RANGE_MARGIN, check_ranges, kinematic_bands, kinematic_widths,
                       output_bounds, outside_range)
from .exceptions import ConfigurationError, DataValidationError, NotFittedError, ShortDataWarning
from .freerun import free_run
from .hbt import DIVISIONS, MIN_SAMPLES_PER_PARAMETER, fit_hbt, globally_estimated, validation_rows
from .metrics import MIN_SCORED_ROWS, score_outputs
from .mirror import ODD_OUTPUTS, keeps_image, mirrored, partners, sensor_zero
from .narx import narx_design
from .network import LocalModelNetwork
from .noe import refine_output_error
from .observer import corrections
from .outage import outage_rows, outage_windows
from .params import Hyperparameters, Interval, Options
from .persistence import MODEL_FORMAT, MODEL_READS, JSONFile, identifier_from_dict, identifier_to_dict
from .regressors import DEFAULT_PRESET, DRIVES, RegressorSpec, max_lag, resolve_regressors, signals_used
from .schema import OUTPUTS, validate_drive, warn_if_constant, warn_if_other_axle
from .stability import ARPart, stability_margins
from .wls import information_matrix

__all__ = ["VehicleIdentifier", "NARXPredictions", "as_drives", "holdout_windows", "PREDICTION_MODES", "TRAININGS",
           "PARTITIONS", "HOLDOUT_WINDOW"]

PREDICTION_MODES = ("one-step", "simulation", "virtual-sensor")
TRAININGS = ("one-step", "simulation")
ESTIMATIONS = ("local", "global")
GLOBALLY_ESTIMATED = frozenset({"vx"})
"""The outputs ``estimation="auto"`` estimates globally when trained for free run (``estimation``)."""
PARTITIONS = ("preset", "auto")
MIRRORS = ("auto", True, False)

HOLDOUT_WINDOW = 100
"""Rows (10 s at 10 Hz) of one virtual-sensor run on the hold-out when training for free run.

The hold-out chooses the tree's size and whether the output-error refinement is kept. It is scored as consecutive
runs of this length (:func:`holdout_windows`), each started from the measured values before it, not as one run over
the whole hold-out: one run's error is one realisation of how the estimate wanders, and where a free run drifts (vx
integrates the slips) its last seconds decide. On 35 s of hold-out the choices then turn on noise: on the
development drives vx's virtual sensor trained so was 0.65-2.0x (10-90 %) that of vx trained one step ahead, either
way, and on one check drive a refinement kept for 3 % on the hold-out doubled the test part's one-step error. Over
windows of 10 s, several times the settling time of the lateral dynamics, the score is a mean over several starts of
what a sensor dropout of that length costs. (On the development drives, seeds 1000-1009 of
``bench/virtual_sensor.py``: 68 of 82 saturating drive-outputs within half the single-track model's error against
65; ay's and the yaw rate's virtual sensors 0.4 % and 0.1 % lower, vx's 2.5 %. On the check drives nobody tuned on,
seeds 0-19 and the real logs: 136 of 162 as before; ay 0.2 %, the yaw rate 0.1 % and vx 3.2 % lower, the real
logs unchanged; there vx trained for free run had been 0.62-1.78x vx trained one step ahead, 10-90 %. See
``bench/virtual_sensor_history.md``.)"""


def holdout_windows(first: int, end: int, width: int = HOLDOUT_WINDOW) -> list[tuple[int, int]]:
    """Rows ``[first, end)`` cut into consecutive ``(start, stop)`` windows of ``width`` rows; a last piece shorter
    than half a window joins the one before it (a run of a few rows scores little but its initial conditions)."""
    if end - first <= 0:
        return []
    cuts = list(range(first, end, width)) + [end]
    if len(cuts) > 2 and cuts[-1] - cuts[-2] < width / 2:
        del cuts[-2]
    return list(zip(cuts[:-1], cuts[1:]))


def as_drives(data) -> list:
    """One drive (a DataFrame) or several (a list or tuple of them) as a list of drives."""
    if isinstance(data, (list, tuple)):
        if not data:
            raise DataValidationError("no drives given: expected a DataFrame or a non-empty list of them")
        return list(data)
    return [data]


def _warn_if_short(specs: dict, drives: list, lag: int, source: str) -> None:
    """A :class:`ShortDataWarning` when the drives give fewer than ``MIN_SAMPLES_PER_PARAMETER`` rows per parameter
    of a network's local model (its regressors and the offset): the HBT then cannot divide even once, and the one
    local model it fits matches its own rows and little else."""
    rows = sum(len(next(iter(d.values()))) - lag for d in drives)
    short = {o: len(s.terms) + 1 for o, s in specs.items() if rows < MIN_SAMPLES_PER_PARAMETER * (len(s.terms) + 1)}
    if short:
        first, *rest = [(o, p, math.ceil(MIN_SAMPLES_PER_PARAMETER * p)) for o, p in short.items()]
        needs = ", ".join([f"{first[0]} ({first[1]} parameters, {first[2]} rows needed)"]
                          + [f"{o} ({p}, {n})" for o, p, n in rest])
        warnings.warn(f"{source}: {rows} rows to fit (after {lag} of initial conditions per drive), fewer than "
                      f"{MIN_SAMPLES_PER_PARAMETER:g} per parameter of a local model: the networks of {needs} are "
                      "poorly determined and will not hold up as virtual sensors; fit on a longer drive or with "
                      "fewer regressors", ShortDataWarning, stacklevel=3)


def _stacked_design(drives: list, spec: RegressorSpec, lag: int, n_val) -> tuple[np.ndarray, np.ndarray, int]:
    """The NARX rows of several drives, each drive's own (its first ``lag`` rows only initial conditions, so no
    lag reaches across a boundary): every drive's fit rows in time order, then every drive's last ``n_val(n)``
    rows (the HBT's hold-out, taken per drive). Returns ``u``, ``y`` and the number of hold-out rows at the end.
    With one drive this is its design in time order."""
    fit_u, fit_y, val_u, val_y = [], [], [], []
    for signals in drives:
        u = narx_design(signals, spec, lag)
        y = signals[spec.output][lag:]
        k = len(y) - n_val(len(y))
        fit_u.append(u[:k]), fit_y.append(y[:k]), val_u.append(u[k:]), val_y.append(y[k:])
    n_hold = sum(len(v) for v in val_y)
    return np.vstack(fit_u + val_u), np.concatenate(fit_y + val_y), n_hold


def leaf_information(net: LocalModelNetwork, u: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, float]:
    """Each leaf's weighted information matrix ``R' D_i R`` (eqs. 5-6) over rows ``u`` in the network's scaled
    coordinates, shape (M, p + 1, p + 1), and the residual variance of the network on those rows.

    Kept with the model so the online learner can start each leaf as confident as its data allows.
    """
    z = net.transform(u)
    r = np.column_stack([np.ones(len(z)), z])
    phi = net.validity_scaled(z)
    info = np.stack([information_matrix(r, phi[:, i], ridge=0.0) for i in range(net.n_leaves)])  # eqs. 5-6
    resid = y - np.einsum("nm,nm->n", phi, r @ net.theta.T)
    return info, float(np.mean(resid ** 2))


def _prediction_table(df: pd.DataFrame, est: dict) -> pd.DataFrame:
    out = pd.DataFrame({"t": df["t"].to_numpy()})
    for name, v in est.items():
        out[name] = v
    return out


class NARXPredictions:
    """Prediction and scoring in the three modes, for any identifier with ``networks_`` (models with
    ``predict`` / ``predict_one`` on physical regressors), ``specs_``, ``max_lag_`` and ``bounds_``."""

    def _check_fitted(self) -> None:
        if not hasattr(self, "networks_"):
            raise NotFittedError(f"this {type(self).__name__} is not fitted yet: call fit(df) or load(path) first")

    @property
    def outputs(self) -> list[str]:
        self._check_fitted()
        return list(self.networks_)

    def _signals(self, df: pd.DataFrame, min_rows: int, source: str = "data", **check):
        columns = ("t",) + signals_used(self.specs_)
        df = validate_drive(df, min_rows=min_rows, source=source, columns=columns, **check)
        return df, {c: df[c].to_numpy(dtype=float) for c in columns[1:]}

    def _estimates(self, df: pd.DataFrame, mode: str, min_rows: int | None = None, outage=None, **check):
        """Estimates and saturation marks per output (NaN / False before the first estimated row); the drive
        needs ``min_rows`` (default ``max_lag_ + 1``). ``outage`` (seconds, virtual-sensor mode only): the drive
        as consecutive outages of that length (:mod:`online_lmn.outage`)."""
        self._check_fitted()
        if mode not in PREDICTION_MODES:
            raise ConfigurationError(f"mode must be one of {PREDICTION_MODES}, got {mode!r}")
        width = None if outage is None else outage_rows(outage, mode)
        df, signals = self._signals(df, self.max_lag_ + 1 if min_rows is None else min_rows, **check)
        lag, bounds = self.max_lag_, self.bounds_
        bands = self.kinematic_bands_
        est, sat = {}, {}
        if mode == "one-step":
            for name, net in self.networks_.items():
                lo, hi = bounds.get(name, (-np.inf, np.inf))
                raw = net.predict(narx_design(signals, self.specs_[name], lag))
                est[name] = np.concatenate((np.full(lag, np.nan), np.clip(raw, lo, hi)))
                sat[name] = np.concatenate((np.zeros(lag, bool), (raw < lo) | (raw > hi) | np.isnan(raw)))
        elif mode == "simulation":
            run = free_run(self.networks_, self.specs_, signals, self.networks_, lag, bounds, bands=bands)
            est, sat = run.estimate, run.saturated
        else:
            fixes = self.corrections_
            n = len(df)
            windows = [(lag, n)] if width is None else outage_windows(n, lag, width)
            for name in self.networks_:
                est[name], sat[name] = np.full(n, np.nan), np.zeros(n, bool)
                for start, stop in windows:  # each outage from the measured rows before it
                    piece = {c: v[start - lag:stop] for c, v in signals.items()}
                    run = free_run(self.networks_, self.specs_, piece, (name,), lag, bounds, bands=bands,
                                   corrections=fixes)
                    est[name][start:stop], sat[name][start:stop] = run.estimate[name][lag:], run.saturated[name][lag:]
        return df, {o: est[o] for o in self.networks_}, {o: sat[o] for o in self.networks_}

    def predict(self, df: pd.DataFrame, mode: str = "one-step", *, outage=None) -> pd.DataFrame:
        """Estimates for every row of ``df``: columns ``t`` and one per output, NaN where none exists (the first
        ``max_lag_`` rows, whose regressors reach before the table). Estimates outside the envelope
        (:attr:`bounds_`) are saturated to it. ``outage`` (seconds; ``mode="virtual-sensor"`` only): each output's
        sensor out for that long at a time, back from the next outage's start on (:mod:`online_lmn.outage`),
        instead of once for the whole drive."""
        df, est, _ = self._estimates(df, mode, outage=outage)
        return _prediction_table(df, est)

    def score(self, df, mode: str = "one-step", *, outage=None, return_predictions: bool = False):
        """Per output over the rows that have an estimate: RMSE and NMSE (eqs. 15-17), ``n``, the largest
        ``|estimate|`` (``max_abs``) and how many estimates were saturated to the envelope (``saturated``).

        ``df`` may be a list of drives: each is run on its own (its first ``max_lag_`` rows its initial
        conditions) and the errors of all their rows are pooled (the RMSE of all rows, not a mean of RMSEs).
        ``outage``: as in :meth:`predict`, the virtual sensor over outages of that many seconds. With
        ``return_predictions``, also the estimates that were scored (what :meth:`predict` gives; a list for a
        list of drives): ``(scores, predictions)``, one run for both."""
        self._check_fitted()
        measured, est, sat, tables = {}, {}, {}, []
        for d in as_drives(df):
            d, e, s = self._estimates(d, mode, self.max_lag_ + MIN_SCORED_ROWS, outage,
                                      needed_for=f"{self.max_lag_} of initial conditions and {MIN_SCORED_ROWS} "
                                                 f"to score")
            tables.append(_prediction_table(d, e) if return_predictions else None)
            for o in e:
                measured.setdefault(o, []).append(d[o].to_numpy(dtype=float))
                est.setdefault(o, []).append(e[o])
                sat.setdefault(o, []).append(s[o])
        scores = score_outputs({o: np.concatenate(v) for o, v in measured.items()},
                               {o: np.concatenate(v) for o, v in est.items()})
        for name, s in scores.items():
            s["saturated"] = int(np.concatenate(sat[name]).sum())
        if not return_predictions:
            return scores
        return scores, (tables if isinstance(df, (list, tuple)) else tables[0])

    def outside_training_range(self, df, margin: float = EXTRAPOLATION_MARGIN) -> dict:
        """Where a drive lies outside what the model was fitted on: per output, over the rows with an estimate
        (the first ``max_lag_`` give the initial conditions), how many have a regressor, computed from the
        measured signals, further outside its training range than ``margin`` of the range's span (``rows``, of
        ``n``; the online flag ``Flags.EXTRAPOLATION`` by the same rule), and per regressor on how many rows it is
        (``terms``, those outside on any row, most first). The local models say nothing out there: a drive with
        many such rows (another car, another speed range, a unit off) is scored on the networks' extrapolation.
        ``df`` may be a list of drives (their rows pooled); a missing output (NaN) is no regressor's value there,
        so it counts on neither side."""
        self._check_fitted()
        if not margin >= 0:
            raise ConfigurationError(f"margin must be >= 0, got {margin}")
        lag, out = self.max_lag_, {}
        for d in as_drives(df):
            _, signals = self._signals(d, lag + 1, allow_missing_outputs=True)  # (a NaN regressor is neither)
            for name, net in self.networks_.items():
                z = net.transform(narx_design(signals, self.specs_[name], lag))
                outside = outside_range(z, margin)  # (NaN regressors are neither)
                o = out.setdefault(name, {"rows": 0, "n": 0, "terms": np.zeros(z.shape[1], dtype=int)})
                o["rows"] += int(outside.any(axis=1).sum())
                o["n"] += int(z.shape[0])
                o["terms"] += outside.sum(axis=0)
        for name, o in out.items():
            names = self.specs_[name].names
            order = np.argsort(-o["terms"], kind="stable")
            o["terms"] = {names[j]: int(o["terms"][j]) for j in order if o["terms"][j] > 0}
        return out

    def _virtual_sensor_var(self, drives, lag) -> dict:
        """Per output, the mean square error of its uncorrected virtual sensor over the training drives' rows."""
        bounds, bands, out = self.bounds_, self.kinematic_bands_, {}
        for name in self.networks_:
            e = np.concatenate([free_run(self.networks_, self.specs_, d, (name,), lag, bounds, bands=bands)
                                .estimate[name][lag:] - d[name][lag:] for d in drives])
            out[name] = float(np.mean(e ** 2))
        return out

    @property
    def kinematic_bands_(self) -> dict:
        """The kinematic bands as the estimators apply them (:func:`online_lmn.envelope.kinematic_bands`: the
        fitted widths, ``kinematic_band_``, with the physical ranges)."""
        return kinematic_bands(getattr(self, "kinematic_band_", None), getattr(self, "plausible_range", None))

    @property
    def corrections_(self) -> dict:
        """The virtual-sensor corrections that apply (:func:`online_lmn.observer.corrections`): none with
        ``observer=False`` or for a model file written before them."""
        if not getattr(self, "observer", True):
            return {}
        return corrections(self.specs_, getattr(self, "virtual_sensor_var_", {}), getattr(self, "noise_var_", {}))

    @property
    def bounds_(self) -> dict:
        """The plausibility envelope ``output -> (low, high)`` (:func:`online_lmn.envelope.output_bounds`)."""
        if not hasattr(self, "output_range_"):
            self._check_fitted()
        return output_bounds(getattr(self, "output_range_", None), getattr(self, "plausible_range", None),
                             getattr(self, "range_margin", RANGE_MARGIN))


class VehicleIdentifier(NARXPredictions, Hyperparameters, JSONFile):
    """Three local model networks, grown by HBT, that identify vx, ay and yaw_rate from slips and steering.

    Parameters
    ----------
    regressors : "extended" | "paper" | dict
        A preset of :mod:`online_lmn.regressors` or a mapping ``output -> terms``. Default ``extended``
        (:data:`~online_lmn.regressors.DEFAULT_PRESET`); ``paper`` is the seed paper's Table 1, whose virtual sensors
        the single-track model beats on most drives.
    drive : {"fwd", "rwd", "awd"}
        Driven axle: which wheels' slips the presets use (default the paper's front-wheel drive).
    training : {"one-step", "simulation"}
        Equation error (HBT alone) or trained for free run (see the module docstring).
    partition : {"preset", "auto"}
        ``preset``: the partition (scheduling) inputs the regressors name. ``auto``: also try a wider set (the
        other outputs' first lags and the current steering besides the preset's; never the output's own lag) and
        keep the one with the better validation score (virtual-sensor error with ``training="simulation"``). It
        changes nothing for presets that partition on every regressor (``paper``); measured against ``preset`` in
        the README ("Using it").
    divisions : {"half", "quantiles"}
        Candidate split positions (:func:`online_lmn.hbt.fit_hbt`).
    max_leaves, smoothness, criterion, validation_fraction, patience, min_improvement, shrinkage
        HBT settings, see :func:`online_lmn.hbt.fit_hbt`.
    stability_margin : float or dict, optional
        Every leaf's autoregressive part keeps a spectral radius <= 1 - margin (per output; default
        :data:`online_lmn.stability.STABILITY_MARGIN`).
    plausible_range : dict, optional
        Physical range per output (default :data:`online_lmn.envelope.PLAUSIBLE_RANGE`).
    range_margin : float
        Widening of the training range (share of its span per side) in the plausibility envelope; the kinematic
        band is ``1 + 2 range_margin`` times the training rows' largest deviation from the partner.
    observer : bool
        Correct the virtual sensors of the yaw rate and vx by the measured ay's network residual
        (:mod:`online_lmn.observer`; each applies where ay's regressors read its same-tick value, as the
        ``extended`` preset's do).
    estimation : {"auto", "local", "global"} or dict
        How the leaves' parameters are estimated last, per output (a mapping output -> ``"local"`` or ``"global"``;
        an output it does not name: ``"local"``). ``"local"``: as the fit left them, each leaf by its own weighted
        least squares (eq. 4, the paper's method) or refined by output error. ``"global"``: every leaf's
        parameters but its own-lag coefficients re-estimated jointly on every training row, by least squares on
        the blended output (eq. 1; :func:`online_lmn.wls.global_least_squares`, Nelles' global estimation), after
        the fit chose the tree and whether the refinement stays; the own lags keep their fitted, stable values.
        With a hold-out (``criterion="validation"``) only where it pays there: the network as fitted without the
        hold-out's rows, estimated so on the same rows, must lower the hold-out's virtual-sensor error (the
        training report's ``holdout_free_run_rmse_local`` and ``_global``, and ``estimation``, what was kept).
        Local estimation leaves the blend's one-step residual biased where the leaves overlap, and vx's free run
        integrates that bias: a few mm/s a tick is metres per second within a minute. ``"auto"`` (the default):
        vx's ``"global"`` with ``training="simulation"``; every other output's, and every output's with the
        paper's ``"one-step"``, ``"local"``. (ay's and the yaw rate's virtual sensors, whose errors do not
        integrate, were 12-14 % worse so on the development drives; see ``bench/virtual_sensor_history.md``.)
    mirror : {"auto", True, False}
        Train the networks of ay and the yaw rate on each drive and on its mirror image as well (left and right
        exchanged, :mod:`online_lmn.mirror`), for a car symmetric left to right. Each drive is mirrored about
        what its ay and yaw rate sensors read driving straight ahead: zero, unless the two sensors disagree, when
        :func:`online_lmn.mirror.sensor_zero` estimates their offsets (the training report's ``mirror_zero``, per
        drive). ``"auto"`` (the default): with ``training="simulation"`` each of the two networks is fitted
        both ways, and the one with the image stays unless its virtual sensor does worse on the measured hold-out
        by :data:`~online_lmn.mirror.IMAGE_MARGIN` (2 %) or more (the training report's ``mirrored`` and
        ``holdout_free_run_rmse_by_mirror``); with the paper's ``"one-step"`` (whose
        figures the demo reproduces) there is no mirror. ``True``: always. Measured in
        ``bench/virtual_sensor_history.md``.

    Attributes
    ----------
    kinematic_band_ : dict
        Half-width of the kinematic band per output that has a partner (:func:`online_lmn.envelope.kinematic_widths`;
        empty for a model file written before it).
    noise_var_ : dict
        Per output, the mean square of its network's one-step residual on the training rows.
    virtual_sensor_var_ : dict
        Per output, the mean square of its (uncorrected) virtual sensor's error on the training rows: the prior of
        :mod:`online_lmn.observer` (empty for a model file written before it).
    training_report_ : dict
        Per output, what the fit did: leaves, partition, whether the output-error refinement paid, and with a hold-out
        (``criterion="validation"``, the default) ``holdout_virtual_sensor_rmse``, the kept network's virtual-sensor
        RMSE on the HBT's hold-out rows before it saw them (each hold-out window run from measured initial conditions,
        the other outputs measured; the network's own estimate, without :mod:`online_lmn.observer`'s correction):
        what to expect of its virtual sensor over outages of :data:`HOLDOUT_WINDOW` rows on driving like the
        training drive's (a longer outage drifts further, vx's most); and ``estimation``, ``"local"`` or
        ``"global"``, what was kept.

    Examples
    --------
    >>> import online_lmn
    >>> df = online_lmn.load_default_dataset()
    >>> ident = online_lmn.VehicleIdentifier("paper", training="one-step").fit(df.iloc[:1750])
    >>> sorted(ident.score(df.iloc[1750:]))
    ['ay', 'vx', 'yaw_rate']
    """

    FILE_FORMAT, FILE_READS = MODEL_FORMAT, MODEL_READS

    _parameter_constraints = {"drive": Options(tuple(DRIVES)), "training": Options(TRAININGS),
                              "partition": Options(PARTITIONS), "divisions": Options(DIVISIONS),
                              "shrinkage": Interval(0.0), "observer": Options((True, False)),
                              "mirror": Options(MIRRORS), "max_leaves": Interval(1, integer=True),
                              "patience": Interval(1, integer=True), "smoothness": Interval(0.0, None, "neither"),
                              "validation_fraction": Interval(0.0, 1.0, "neither"), "min_improvement": Interval(0.0),
                              "range_margin": Interval(0.0)}

    def __init__(self, regressors=DEFAULT_PRESET, *, drive: str = "fwd", training: str = "simulation",
                 partition: str = "preset", divisions: str = "half", max_leaves: int = 15,
                 smoothness: float = 0.25, criterion: str = "validation", validation_fraction: float = 0.2,
                 patience: int = 3, min_improvement: float = 0.005, shrinkage: float = 0.0, stability_margin=None,
                 plausible_range=None, range_margin: float = RANGE_MARGIN, observer: bool = True,
                 mirror="auto", estimation="auto"):
        self.regressors = regressors
        self.drive = drive
        self.training = training
        self.partition = partition
        self.divisions = divisions
        self.max_leaves = max_leaves
        self.smoothness = smoothness
        self.criterion = criterion
        self.validation_fraction = validation_fraction
        self.patience = patience
        self.min_improvement = min_improvement
        self.shrinkage = shrinkage
        self.stability_margin = stability_margin
        self.plausible_range = plausible_range
        self.range_margin = range_margin
        self.observer = observer
        self.mirror = mirror
        self.estimation = estimation

    # ------------------------------------------------------------------ fitting
    def _validate_params(self) -> None:
        super()._validate_params()
        unknown = sorted(set(self.stability_margin) - set(OUTPUTS)) if isinstance(self.stability_margin, dict) else []
        if unknown:
            raise ConfigurationError(f"stability_margin: unknown output {unknown[0]!r}; outputs are {list(OUTPUTS)}")
        for o, m in stability_margins(self.stability_margin, OUTPUTS).items():
            if not 0.0 <= m < 1.0:
                raise ConfigurationError(f"stability_margin of {o} must be in [0, 1), got {m}")
        check_ranges(self.plausible_range)
        self._estimations(OUTPUTS)

    def fit(self, df, progress=None) -> "VehicleIdentifier":
        """Fit the three networks on a drive, or on a list of drives (every row of them trains).

        With several drives no regressor reaches across a boundary (each drive's first ``max_lag`` rows are only
        initial conditions), the HBT's hold-out is the last ``validation_fraction`` of each drive, and free runs
        (hold-out scores, output-error training) start afresh on each drive."""
        self._validate_params()
        specs = resolve_regressors(self.regressors, self.drive)
        lag = max_lag(specs)
        columns = ("t",) + signals_used(specs)
        mirror = self._mirrors()
        if mirror:
            columns += tuple(sorted(partners(columns)))
        frames = as_drives(df)
        drives, tables = [], []
        for i, d in enumerate(frames):
            source = "training data" if len(frames) == 1 else f"training drive {i}"
            d = validate_drive(d, min_rows=lag + 20, source=source, columns=columns,
                               needed_for=f"{lag} of initial conditions and 20 to fit"
                               + (" (the mirror image needs both wheels of an axle)" if mirror else ""))
            drives.append({c: d[c].to_numpy(dtype=float) for c in columns[1:]})
            tables.append(d)
        source = (frames[0].attrs.get("source") or "training data") if len(frames) == 1 \
            else f"{len(frames)} training drives"
        _warn_if_short(specs, drives, lag, source)
        warn_if_constant(drives, signals_used(specs), specs, source, "networks")
        warn_if_other_axle(tables, self.drive, source)  # (the tables: the other axle's slips are no regressors)
        # with the mirror, the odd outputs' networks may see each drive and its image (mirrored about its own
        # sensors' zero, online_lmn.mirror.sensor_zero), and the training range holds both (the envelope of ay and
        # the yaw rate is symmetric about zero anyway); the bands come from the drives alone, the images'
        # deviations from the partner being theirs with the sign changed (and, about a zero, shifted)
        zeros = [sensor_zero(d) for d in drives] if mirror else []
        both = [x for d, z in zip(drives, zeros) for x in (d, mirrored(d, z))] if mirror else drives
        self.max_lag_ = lag
        self.output_range_ = {o: (float(min(d[o].min() for d in both)), float(max(d[o].max() for d in both)))
                              for o in specs}
        self.kinematic_band_ = kinematic_widths(drives, specs, self.range_margin)
        bounds = self.bounds_
        margins = stability_margins(self.stability_margin, list(specs))
        estimations = self._estimations(list(specs))
        self.specs_, self.networks_, self.history_, self.fit_time_ = {}, {}, {}, {}
        self.leaf_information_, self.noise_var_, self.training_report_ = {}, {}, {}
        for name, spec in specs.items():
            t0 = time.perf_counter()
            rho = 1.0 - margins[name]
            variants = [drives]
            if mirror and name in ODD_OUTPUTS:
                variants = [both] if self.mirror is True else [drives, both]
            fitted, scores = {}, {}
            for own in variants:  # with mirror="auto", the drives alone, then with their images
                cand, net, hist = self._grow(spec, own, lag, bounds, rho)
                kind = "mirrored" if own is not drives else "drive"
                report = {"leaves": net.n_leaves, "partition": [cand.names[i] for i in cand.split_terms]
                          if cand.split_terms is not None else cand.names, "mirrored": kind == "mirrored"}
                judged = hist.selected_network if self.criterion == "validation" else None
                if self.training == "simulation":
                    net, noe, judged = self._refine(cand, net, hist.selected_network, own, lag, bounds, rho,
                                                    judge=drives)
                    report.update(noe)
                elif judged is not None:  # the one-step network's virtual sensor on the hold-out
                    report["holdout_score"] = self._holdout_free_run(cand, drives, lag, bounds)(judged)
                scores[kind] = report.pop("holdout_score", math.nan)
                fitted[kind] = (own, cand, net, hist, report, judged)
            if len(fitted) == 1:
                (own, spec, net, hist, report, judged), = fitted.values()
            else:
                own, spec, net, hist, report, judged = fitted["mirrored" if keeps_image(scores["drive"],
                                                                                        scores["mirrored"])
                                                              else "drive"]
                report["holdout_free_run_rmse_by_mirror"] = scores
            expected = scores["mirrored" if report["mirrored"] else "drive"]
            if math.isfinite(expected):  # (a fit with a hold-out: what the kept network's virtual sensor did there)
                report["holdout_virtual_sensor_rmse"] = expected
            if mirror and name in ODD_OUTPUTS:  # what the images were mirrored about, kept or not: a diagnosis
                report["mirror_zero"] = [dict(z) for z in zeros]
            u, y, _ = _stacked_design(own, spec, lag, lambda n: 0)  # every training row
            if estimations[name] == "global":
                net, glob = self._globally_estimated(spec, net, judged, expected, own, drives, lag, bounds, u, y)
                report.update(glob)
            else:
                report["estimation"] = "local"
            self.specs_[name], self.networks_[name], self.history_[name] = spec, net, hist
            self.leaf_information_[name], self.noise_var_[name] = leaf_information(net, u, y)
            self.fit_time_[name] = time.perf_counter() - t0
            self.training_report_[name] = report
            if progress is not None:
                progress(name)
        # on the measured drives: a network fitted on them alone is no virtual sensor of their images, and a
        # mirrored one errs on an image as on its drive
        self.virtual_sensor_var_ = self._virtual_sensor_var(drives, lag)
        self.n_train_ = int(sum(len(d) for d in frames))
        self.n_drives_ = len(drives)
        return self

    def check(self) -> "VehicleIdentifier":
        """Check every hyperparameter, the regressors included, without fitting: what ``fit`` would refuse, refused
        before any data is read (a fleet checks its options once, not once per vehicle). Returns ``self``."""
        self._validate_params()
        resolve_regressors(self.regressors, self.drive)
        return self

    def _mirrors(self) -> bool:
        """Whether the fit trains on the mirror images too (``mirror``). ``"auto"``: with free-run training and a
        hold-out to judge by, where each odd output's network is fitted both ways and the one with the image stays
        unless its virtual-sensor error on the (measured) hold-out is higher by ``IMAGE_MARGIN`` or more
        (:func:`online_lmn.mirror.keeps_image`)."""
        if self.mirror == "auto":
            return self.training == "simulation" and self.criterion == "validation"
        return bool(self.mirror)

    def _estimations(self, outputs) -> dict:
        """Each output's estimation of its leaves, ``"local"`` or ``"global"`` (``estimation``)."""
        e = self.estimation
        if e == "auto":
            return {o: "global" if o in GLOBALLY_ESTIMATED and self.training == "simulation" else "local"
                    for o in outputs}
        if isinstance(e, str) and e in ESTIMATIONS:
            return dict.fromkeys(outputs, e)
        if not isinstance(e, dict) or any(o not in OUTPUTS or m not in ESTIMATIONS for o, m in e.items()):
            raise ConfigurationError(f"estimation must be 'auto', one of {ESTIMATIONS} or a mapping output -> one of "
                                     f"them (outputs: {list(OUTPUTS)}), got {e!r}")
        return {o: e.get(o, "local") for o in outputs}

    def _n_val(self, n: int) -> int:
        return validation_rows(n, self.criterion, self.validation_fraction)

    def _holdout_start(self, n: int, lag: int) -> int:
        """The first hold-out row of a drive of ``n`` rows (its first ``lag`` rows initial conditions only)."""
        return n - self._n_val(n - lag)

    def _candidate_partitions(self, spec: RegressorSpec) -> list[RegressorSpec]:
        """The preset's partition and, with ``partition="auto"``, a wider one: the other outputs' first lags and
        the steering at its smallest lag as well. Never the output's own lag: a network scheduled by its own
        past estimate feeds them back through its validities too, and a blend of stable leaves can then still
        be unstable in free run (seen on tyre-saturation drives)."""
        if self.partition == "preset" or spec.split_terms is None:
            return [spec]
        wide = set(spec.split_terms)
        for j, t in enumerate(spec.terms):
            if not t.plain or t.signal == spec.output:
                continue
            first = min(u.lag for u in spec.terms if u.plain and u.signal == t.signal)
            if t.lag == first and (t.signal in OUTPUTS or t.signal == "steer"):
                wide.add(j)
        if wide == set(spec.split_terms):
            return [spec]
        return [spec, dataclasses.replace(spec, split_terms=tuple(sorted(wide)))]

    def _grow(self, spec, drives, lag, bounds, rho):
        """HBT on one output, for each candidate partition and shrinkage; the best by validation score is kept."""
        best = None
        for cand in self._candidate_partitions(spec):
            u, y, n_hold = _stacked_design(drives, cand, lag, self._n_val)
            score = None
            if self.training == "simulation" and self.criterion == "validation":
                score = self._holdout_free_run(cand, drives, lag, bounds)
            net, hist = fit_hbt(u, y, max_leaves=self.max_leaves, smoothness=self.smoothness,
                                criterion=self.criterion, validation_fraction=self.validation_fraction,
                                patience=self.patience, min_improvement=self.min_improvement,
                                split_features=cand.split_terms, feature_names=cand.names, divisions=self.divisions,
                                ar_part=ARPart.from_spec(cand), rho_max=rho, shrinkage=self.shrinkage,
                                validation_score=score, n_validation=n_hold, refit=self.training == "simulation")
            value = hist.validation_rmse[hist.selected_index]
            if best is None or (np.isfinite(value) and value < best[0]):
                best = (value, cand, net, hist)
        return best[1], best[2], best[3]

    def _refine(self, spec, net, grown, drives, lag, bounds, rho, judge=None):
        """Output-error refinement, accepted only where it pays on data it did not see: the network as grown
        (``grown``, its leaves fitted on the HBT's fit rows), refined on those rows, must lower the hold-out's
        virtual-sensor error; then it is refined again on every training row. Otherwise the one-step network
        ``net`` (refitted on every training row) stays (e.g. vx, whose free run integrates the slips and drifts:
        fitting the training drive's drift does not carry over). The report's ``holdout_score`` is the hold-out
        virtual-sensor error, on the drives ``judge`` (default ``drives``; the measured ones where ``drives`` hold
        their mirror images too), of the network kept, before it saw the hold-out. Returns the network, the report's
        entries, and the network as it was judged on the hold-out, fitted without its rows (None without a
        hold-out)."""
        report = {}
        if self.criterion == "validation":
            fit_part = self._before_holdout(drives, spec.output, lag)
            trial = refine_output_error(grown, spec, fit_part, lag, bounds, rho)
            score = self._holdout_free_run(spec, drives, lag, bounds)
            judged = score if judge is None or judge is drives else self._holdout_free_run(spec, judge, lag, bounds)
            refined = grown.with_theta(trial.theta)
            before, after = score(grown), score(refined)
            report.update(holdout_free_run_rmse_one_step=before, holdout_free_run_rmse_refined=after)
            if not after < before:
                report.update(refined=False, holdout_score=judged(grown))
                return net, report, grown
            report["holdout_score"] = judged(refined)
            net = refined
        res = refine_output_error(net, spec, drives, lag, bounds, rho)
        report.update(refined=True, free_run_mse_start=res.cost_start, free_run_mse_end=res.cost_end, nfev=res.nfev,
                      projected_leaves=res.projected_leaves)
        return net.with_theta(res.theta), report, net if self.criterion == "validation" else None

    def _before_holdout(self, drives, output, lag) -> list:
        """Each drive's rows before its hold-out: the rows a network judged on the hold-out was fitted on."""
        return [{c: v[:self._holdout_start(len(signals[output]), lag)] for c, v in signals.items()}
                for signals in drives]

    def _globally_estimated(self, spec, net, judged, local, own, drives, lag, bounds, u, y):
        """``net``'s leaves estimated globally on every training row (``estimation``; the own lags kept), with a
        hold-out only where that pays there: ``judged``, the network as fitted without the hold-out's rows, whose
        hold-out virtual-sensor error (on the measured drives ``drives``) the fit scored as ``local``, estimated
        globally on the same rows, must lower it, as the output-error refinement must (``u``, ``y``: every training
        row of ``own``). Returns the network kept and the report's entries."""
        ar = ARPart.from_spec(spec)
        report = {}
        if judged is not None:
            uf, yf, _ = _stacked_design(self._before_holdout(own, spec.output, lag), spec, lag, lambda n: 0)
            glob = self._holdout_free_run(spec, drives, lag, bounds)(globally_estimated(judged, uf, yf, ar))
            report.update(holdout_free_run_rmse_local=local, holdout_free_run_rmse_global=glob)
            if not glob < local:
                return net, report | {"estimation": "local"}
            report["holdout_virtual_sensor_rmse"] = glob  # the network kept, before it saw the hold-out
        return globally_estimated(net, u, y, ar), report | {"estimation": "global"}

    def _holdout_free_run(self, spec, drives, lag, bounds):
        """The virtual-sensor RMSE of a candidate network on the HBT's hold-out rows, pooled over the drives and
        over windows of :data:`HOLDOUT_WINDOW` rows (each window run from the ``lag`` measured rows before it as
        initial conditions)."""
        out = spec.output
        parts = []
        for signals in drives:
            n = len(signals[out])
            parts.extend({c: v[start - lag:stop] for c, v in signals.items()}
                         for start, stop in holdout_windows(self._holdout_start(n, lag), n))
        y = np.concatenate([p[out][lag:] for p in parts])

        def score(net) -> float:
            e = np.concatenate([free_run({out: net}, {out: spec}, p, (out,), lag, bounds).estimate[out][lag:]
                                for p in parts])
            return float(np.sqrt(np.mean((e - y) ** 2)))
        return score

    # ------------------------------------------------------------------ introspection
    def summary(self) -> dict:
        self._check_fitted()
        return {name: {"leaves": net.n_leaves, "regressors": self.specs_[name].names,
                       "splits": net.describe_splits(), "fit_time_s": self.fit_time_.get(name),
                       "training": self.training_report_.get(name)}
                for name, net in self.networks_.items()}

    # ------------------------------------------------------------------ persistence (online_lmn.persistence)
    def to_dict(self) -> dict:
        """The fitted model as plain data (:func:`~online_lmn.persistence.identifier_to_dict`)."""
        self._check_fitted()
        return identifier_to_dict(self)

    @classmethod
    def from_dict(cls, d: dict, source: str = "<dict>") -> "VehicleIdentifier":
        """Inverse of :meth:`to_dict`; errors name ``source`` and the problem."""
        return identifier_from_dict(cls, d, source)
