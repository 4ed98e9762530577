"""``online-lmn evaluate MODEL.json DATA.csv``: score a model on a drive; optionally write its estimates."""

from __future__ import annotations

import json
import sys


def add_subparser(subparsers) -> None:
    from .fit import add_data_arguments
    from .learning import add_learning_argument
    p = subparsers.add_parser("evaluate", help="score a model on a drive CSV",
                              description="RMSE and NMSE (eqs. 15-17) of each output on a drive, with the largest "
                                          "|estimate| and how many estimates were saturated to the plausibility "
                                          "envelope, and (an LMN) the rows where the drive leaves the model's "
                                          "training range. Without --mode, an LMN is scored as a virtual sensor "
                                          "and one step ahead beside it (with --online: the learner one step "
                                          "ahead, and each output's sensor out in turn beside it).")
    p.add_argument("model", help="model JSON written by 'online-lmn fit' (an LMN, the single-track model or its EKF)")
    p.add_argument("data", help="drive CSV in the data schema")
    p.add_argument("--mode", choices=["one-step", "virtual-sensor", "simulation"], default=None,
                   help="virtual-sensor (each output's measurement blanked after the first rows, the others "
                        "measured; the single-track models' only mode), one-step (measured past outputs) or "
                        "simulation (no measured output at all); this mode alone. Default for an LMN: "
                        "virtual-sensor, with one-step beside it (the measured output lags flatter a one-step score: "
                        "even persistence scores well); with --online, one-step (the learner as it runs, what --state "
                        "saves), with virtual-sensor beside it")
    p.add_argument("--compare", metavar="OTHER.json",
                   help="also score this model (e.g. 'online-lmn fit --model single-track') on the same data and "
                        "mode, and print the RMSE ratio model / other; with --online the other runs as it would "
                        "(an LMN frozen, the single-track EKF adapting), so that '--online --mode virtual-sensor "
                        "--compare ekf.json' sets the learner beside the online baseline")
    p.add_argument("--online", action="store_true",
                   help="run the online identifier prequentially (estimate, then learn, tick by tick); with "
                        "--mode virtual-sensor once per output, that output's sensor out after the first rows")
    p.add_argument("--forgetting", type=float, default=None, help="with --online: forgetting factor (default 0.995)")
    p.add_argument("--reset-factor", type=float, default=None, metavar="FACTOR",
                   help="with --online: covariance resetting on a detected change of the car or road, the factor "
                        "(default 10; 1 turns it off)")
    add_learning_argument(p, " (with --online)")
    p.add_argument("--state", metavar="STATE.json", help="with --online: save the final online state here")
    p.add_argument("--resume", metavar="STATE.json",
                   help="with --online: start from this saved state (what the learner learned on earlier drives; "
                        "DATA is a new drive, so its lag history starts afresh)")
    p.add_argument("--outage", type=float, default=None, metavar="SECONDS",
                   help="score the virtual sensor over sensor outages of this length instead of one for the whole "
                        "drive: the drive is cut into consecutive outages, each from the measured rows before it "
                        "(the sensor returns at the next one's start); vx's error grows with the outage, since its "
                        "free run integrates the slips. With --online the learner runs with every sensor, and each "
                        "outage is run by a copy of it as every sensor left it")
    p.add_argument("--json", action="store_true", help="print the scores as JSON on stdout")
    p.add_argument("--predictions", metavar="PRED.csv",
                   help="write t and the estimates, one row per input row (empty: no estimate); in virtual-sensor "
                        "mode each output's column holds its own run")
    add_data_arguments(p)
    p.set_defaults(func=run)


def write_predictions(pred, path) -> None:
    pred.to_csv(path, index=False, float_format="%.10g", na_rep="")


def load_model(path):
    """A VehicleIdentifier, a SingleTrack or a SingleTrackEKF, by the file's format."""
    from ..identifier import VehicleIdentifier
    from ..singletrack import FORMAT as ST_FORMAT
    from ..singletrack import SingleTrack
    from ..singletrack_ekf import FORMAT as EKF_FORMAT
    from ..singletrack_ekf import SingleTrackEKF
    try:
        fmt = json.loads(open(path, encoding="utf-8").read()).get("format")
    except (OSError, ValueError, AttributeError):
        fmt = None  # let the identifier's loader name the problem
    if fmt == ST_FORMAT:
        return SingleTrack.load(path)
    if fmt == EKF_FORMAT:
        return SingleTrackEKF.load(path)
    return VehicleIdentifier.load(path)


def _check(args, model, other) -> tuple[str, str | None]:
    """The mode to score in, and the one to score beside it (None: none): without ``--mode`` an LMN is scored both
    as a virtual sensor and one step ahead, so that one-step scores, which measured output lags flatter, are never
    reported instead of the virtual sensor's."""
    from ..exceptions import ConfigurationError
    from ..singletrack import SingleTrack
    from ..singletrack_ekf import SingleTrackEKF
    single_track = isinstance(model, (SingleTrack, SingleTrackEKF))
    if args.online:
        if single_track:
            raise ConfigurationError("--online runs the LMN's RLS learner; the single-track models have none "
                                     "(the EKF adapts within --mode virtual-sensor)")
        if args.mode == "simulation":
            raise ConfigurationError("--online runs the prequential learner, one step ahead or (--mode "
                                     "virtual-sensor) with each output's sensor out in turn: drop --mode simulation")
        if args.mode == "virtual-sensor" and args.state:
            raise ConfigurationError("--state saves one learner; --online --mode virtual-sensor runs one per output")
        mode = "online" if args.mode in (None, "one-step") else "online virtual-sensor"
        beside = "online virtual-sensor" if args.mode is None else None
    else:
        for flag, value in (("--state", args.state), ("--forgetting", args.forgetting), ("--resume", args.resume),
                            ("--learning", args.learning), ("--reset-factor", args.reset_factor)):
            if value is not None:
                raise ConfigurationError(f"{flag} only applies with --online")
        mode = args.mode or "virtual-sensor"
        beside = "one-step" if args.mode is None and not single_track else None
        if single_track and mode == "one-step":
            raise ConfigurationError(f"{args.model}: the single-track model runs free only: use --mode virtual-sensor")
    if args.outage is not None and not any(m and "virtual-sensor" in m for m in (mode, beside)):
        raise ConfigurationError(f"--outage is a virtual sensor's: it applies with --mode virtual-sensor (or the "
                                 f"default, which scores one beside the learner with --online), not --mode {args.mode}")
    if mode in ("one-step", "online") and isinstance(other, (SingleTrack, SingleTrackEKF)):
        raise ConfigurationError(f"--compare {args.compare}: the single-track models estimate an output only "
                                 "without its sensor: add --mode virtual-sensor")
    return mode, beside


def _learner(model, resume, params: dict):
    """A fresh online learner on ``model`` with hyperparameters ``params``, or the one saved in ``resume`` with them
    replacing the state's, at the start of a new drive."""
    from ..online import OnlineIdentifier
    if resume is None:
        return OnlineIdentifier(model, **params)
    online = OnlineIdentifier.load(resume, model)
    online.set_params(**params)
    online.new_drive()
    return online


def _print_table(scores: dict, title: str, learned: dict) -> None:
    print(f"{'output':<9} {'RMSE':>10} {'NMSE':>9} {'max|est|':>9} {'n':>6}   ({title})"
          + ("   learned" if learned else ""))
    for c, s in scores.items():
        print(f"{c:<9} {s['rmse']:>10.5f} {s['nmse']:>9.5f} {s.get('max_abs', float('nan')):>9.4g} {s['n']:>6}"
              + (f"   {learned[c]}" if c in learned else ""))


def _online(model, online, learner, df, mode, outage=None):
    """The learner ``online`` over ``df``: one step ahead, prequentially (``mode`` "online"), or once per output
    with that output's sensor out after the first rows (each run on a learner from ``learner()``, the first on
    ``online``), or over outages of ``outage`` seconds (:func:`online_lmn.studies.online_outages`, on ``online``).
    Returns the scores, the estimates and what the report adds (counters, learning, modes)."""
    from ..metrics import score_outputs
    from ..studies import online_outages, online_virtual_sensor, prequential
    from .progress import Progress
    learning = dict(zip(online.outputs, online.modes_))
    if mode == "online":
        with Progress(len(df), "online") as bar:
            pred = prequential(online, df, progress=bar.update)
            bar.update(len(df))
        counters = dict(online.counters_)
    elif outage is not None:
        with Progress((1 + len(model.outputs)) * len(df), f"online, outages of {outage:g} s") as bar:
            pred, counters = online_outages(online, df, outage, progress=bar.update)
            bar.update((1 + len(model.outputs)) * len(df))
    else:
        with Progress(len(model.outputs) * len(df), "online, each sensor out in turn") as bar:
            unused = [online]  # the first output's learner: the one already built, not a second build
            pred, counters = online_virtual_sensor(lambda: unused.pop() if unused else learner(), df,
                                                   progress=bar.update)
            bar.update(len(model.outputs) * len(df))
    scores = score_outputs({c: df[c].to_numpy() for c in model.outputs},
                           {c: pred[c].to_numpy() for c in model.outputs})
    return scores, pred, {"counters": counters, "learning": learning,
                          "modes": {c: pred[f"{c}_mode"].value_counts().to_dict() for c in model.outputs}}


def run(args) -> int:
    from ..metrics import MIN_SCORED_ROWS
    from ..schema import read_drive_csv
    from .paths import check_outputs
    check_outputs({"MODEL": args.model, "DATA": args.data, "--compare": args.compare, "--resume": args.resume},
                  {"--predictions": args.predictions, "--state": args.state})
    model = load_model(args.model)
    other = load_model(args.compare) if args.compare else None
    mode, beside = _check(args, model, other)
    start = getattr(model, "max_lag_", getattr(model, "warmup", 0))  # initial conditions (LMN) or warm-up (ST)
    rows = {"allow_implausible": args.allow_implausible, "tolerance": args.time_tolerance,
            "min_rows": start + MIN_SCORED_ROWS,
            "needed_for": f"{start} of initial conditions and {MIN_SCORED_ROWS} to score"}
    if args.online:
        df = read_drive_csv(args.data, allow_missing_outputs=True, **rows)
        given = {"forgetting": args.forgetting, "training": args.learning, "reset_factor": args.reset_factor}

        def learner():
            return _learner(model, args.resume, {k: v for k, v in given.items() if v is not None})
        online = learner()  # (the first run's learner; every further run builds its own alike)
        scores, pred, extra = _online(model, online, learner, df, mode, args.outage)
        if args.resume:
            extra["resumed"] = str(args.resume)
        if args.state:
            online.save(args.state)
        if beside is not None:
            theirs, _, more = _online(model, learner(), learner, df, beside, args.outage)
            extra["beside"] = {"mode": beside, "outputs": theirs, "counters": more["counters"]}
    else:
        df = read_drive_csv(args.data, **rows)
        scores, pred = model.score(df, mode, outage=args.outage, return_predictions=True)  # one run for both
        extra = {} if beside is None else {"beside": {"mode": beside, "outputs": model.score(df, beside)}}
    if other is not None:
        theirs_mode = {"online": "one-step", "online virtual-sensor": "virtual-sensor"}.get(mode, mode)
        theirs = other.score(df, theirs_mode, outage=args.outage if theirs_mode == "virtual-sensor" else None)
        extra["compare"] = {"model": str(args.compare), "outputs": theirs,
                            "rmse_ratio": {o: scores[o]["rmse"] / theirs[o]["rmse"] for o in scores
                                           if o in theirs and theirs[o]["rmse"] > 0}}
    if args.predictions:
        write_predictions(pred[["t"] + list(model.outputs)], args.predictions)
    if hasattr(model, "outside_training_range"):  # an LMN: where the drive leaves what it was fitted on
        extra["outside_training_range"] = model.outside_training_range(df)
    report = {"model": str(args.model), "data": str(args.data), "mode": mode, "rows": len(df),
              **({} if args.outage is None else {"outage_s": args.outage}), "outputs": scores, **extra}
    if args.json:
        from ..persistence import report_json
        sys.stdout.write(report_json(report) + "\n")  # (null where a figure is undefined)
        return 0
    learned = extra.get("learning", {})
    def outages(m: str) -> str:
        return "" if args.outage is None or "virtual-sensor" not in m else f", outages of {args.outage:g} s"
    _print_table(scores, f"{mode}{outages(mode)}, {len(df)} rows", learned)
    if "beside" in extra:
        print()
        _print_table(extra["beside"]["outputs"], f"beside it: {extra['beside']['mode']}"
                     f"{outages(extra['beside']['mode'])}", learned)
    if "compare" in extra:
        print(f"\nagainst {args.compare} ({mode}{outages(mode)}):")
        for o, r in extra["compare"]["rmse_ratio"].items():
            print(f"{o:<9} {extra['compare']['outputs'][o]['rmse']:>10.5f}   RMSE ratio {r:.3f}")
    if "outside_training_range" in extra:
        _print_outside(extra["outside_training_range"])
    return 0


FAR_OUTSIDE = 0.2
"""Share of a drive's rows outside the model's training range from which evaluate says that the drive is unlike
the training drives."""


def _print_outside(outside: dict, shown: int = 3) -> None:
    """The rows whose measured regressors lie outside the training range (``outside_training_range``), per output
    with any, and its regressors most often outside."""
    from ..envelope import EXTRAPOLATION_MARGIN
    some = {o: v for o, v in outside.items() if v["rows"]}
    if not some:
        return
    print(f"\noutside the training range (a regressor beyond it by more than {EXTRAPOLATION_MARGIN:.0%} of its span, "
          f"as measured): the networks extrapolate there")
    for o, v in some.items():
        terms = ", ".join(f"{t} {c / v['n']:.0%}" for t, c in list(v["terms"].items())[:shown])
        print(f"{o:<9} {v['rows'] / v['n']:>5.1%} of {v['n']} rows   ({terms})")
    far = [o for o, v in some.items() if v["rows"] >= FAR_OUTSIDE * v["n"]]
    if far:
        print(f"{', '.join(far)}: {FAR_OUTSIDE:.0%} or more of the rows: is the drive like those the model was fitted "
              f"on (the car, its speed range, the units)?")
