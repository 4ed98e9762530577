"""``online-lmn fit DATA.csv -o MODEL.json``: grow the three networks by HBT on a recorded drive (or fit the
single-track baseline, offline or as its online filter)."""

from __future__ import annotations

import argparse
import json
import math

from ..mirror import IMAGE_MARGIN
from ..regressors import DEFAULT_PRESET


def add_subparser(subparsers) -> None:
    p = subparsers.add_parser("fit", help="fit a model on one or more drive CSVs",
                              description="Fit one LMN per output (HBT) on 10 Hz drive CSVs; every row trains. With "
                                          "several drives no lag crosses a drive boundary and each drive's last "
                                          "part is the hold-out. With --model single-track, the linear bicycle "
                                          "model instead; with single-track-ekf, that model seeding its online "
                                          "filter.")
    p.add_argument("data", nargs="+", help="drive CSV(s) in the data schema")
    p.add_argument("-o", "--output", required=True, help="model JSON to write")
    p.add_argument("--model", choices=["lmn", "single-track", "single-track-ekf"], default="lmn",
                   help="lmn: the local model networks (default); single-track: the linear bicycle model fitted by "
                        "output error, the baseline for ay and yaw rate; single-track-ekf: that model run online by "
                        "an extended Kalman filter that tracks its stiffness, steering gain and steering offset")
    add_fit_arguments(p)
    g = p.add_argument_group("the single-track model (--model single-track or single-track-ekf)")
    g.add_argument("--no-zero-errors", dest="zero_errors", action="store_false", default=None,
                   help="fit the six parameters alone; by default a steering offset is fitted too, and the ay and "
                        "yaw-rate sensors' zeros where the drive shows the two disagree")
    g.add_argument("--prior-std", type=_prior_std, default=None, metavar="STD|none",
                   help="the weak prior on each log-parameter about the starting car (default 3: a factor of 20 at "
                        "one standard deviation; 'none': the pure output-error fit)")
    g.add_argument("--initial", action="append", type=_initial_value, default=None, metavar="NAME=VALUE",
                   help="a known value of the car, where the fit starts and the prior pulls, repeatable: cf, cr "
                        "(cornering stiffness over mass, 1/s^2), a, b (centre of gravity to front and rear axle, m), "
                        "kappa (mass over yaw inertia, 1/m^2), g (steering gain); the rest a compact car's "
                        "(online_lmn.singletrack.INITIAL). A smaller --prior-std holds them where the drive cannot "
                        "tell the parameters apart")
    add_data_arguments(p)
    p.set_defaults(func=run)


def _prior_std(text: str):
    if text.lower() == "none":
        return "none"
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"a positive number or 'none', got {text!r}") from None


def _initial_value(text: str) -> tuple[str, float]:
    from ..singletrack import PARAMETERS
    name, sep, value = text.partition("=")
    name = name.strip()
    if not sep or name not in PARAMETERS:
        raise argparse.ArgumentTypeError(f"NAME=VALUE with NAME one of {', '.join(PARAMETERS)}, got {text!r}")
    try:
        number = float(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{name}: a number, got {value!r}") from None
    if not (math.isfinite(number) and number > 0):
        raise argparse.ArgumentTypeError(f"{name}: a positive, finite number, got {value!r}")
    return name, number


def add_data_arguments(p) -> None:
    """How strictly drive CSVs are read (``fit`` and ``evaluate``)."""
    p.add_argument("--time-tolerance", type=float, default=0.01, metavar="FRACTION",
                   help="accepted deviation of each time step from 0.1 s, as a share of it (default 0.01: 1 ms; "
                        "e.g. 0.05 for a log with 5 ms timestamp jitter)")
    from ..schema import PLAUSIBLE, UNITS
    limits = ", ".join(f"{lo:g} <= {c} <= {hi:g}" + ("" if UNITS[c] == "1" else f" {UNITS[c]}")
                       for c, (lo, hi, _) in PLAUSIBLE.items() if c not in ("slip_rl", "slip_rr"))
    p.add_argument("--allow-implausible", action="store_true",
                   help=f"accept values beyond the plausible physical limits ({limits}), which are refused by "
                        f"default as a likely unit mix-up")


def add_fit_arguments(p) -> None:
    """The LMN's fitting options (``fit`` and ``fleet``)."""
    p.add_argument("--regressors", default=DEFAULT_PRESET,
                   help=f"preset 'extended' (ours) or 'paper' (the seed paper's Table 1, whose virtual sensors a "
                        f"single-track model beats), or a JSON file mapping output -> terms (default "
                        f"{DEFAULT_PRESET})")
    p.add_argument("--drive", choices=["fwd", "rwd", "awd"], default="fwd",
                   help="driven axle: whose slips the presets use (default fwd, the paper's car)")
    p.add_argument("--training", choices=["one-step", "simulation"], default="simulation",
                   help="simulation (default): size chosen by virtual-sensor error, refined by output error; "
                        "one-step: the paper's equation error alone")
    p.add_argument("--partition", choices=["preset", "auto"], default="preset",
                   help="preset (default): the preset's partition inputs; auto: also try the other outputs' first lags "
                        "and the steering as partition inputs and keep the better by validation")
    p.add_argument("--divisions", choices=["half", "quantiles"], default="half",
                   help="candidate split positions: half (the paper's, default) or also the data's quartiles")
    p.add_argument("--max-leaves", type=int, default=15, help="largest number of local models per output (default 15)")
    p.add_argument("--criterion", choices=["validation", "aicc", "max_leaves"], default="validation",
                   help="how the size is chosen: hold-out validation (default), AICc, or always max-leaves")
    p.add_argument("--patience", type=int, default=3,
                   help="divisions without improvement of the hold-out score before growing stops (default 3; "
                        "a noisy hold-out may plateau longer: 5 grows the extended yaw-rate network to 9 leaves "
                        "with one-step training)")
    p.add_argument("--smoothness", type=float, default=0.25,
                   help="split transition width relative to the new region (default 0.25)")
    p.add_argument("--validation-fraction", type=float, default=0.2,
                   help="share of each drive's rows, from its end, held out for validation (default 0.2)")
    p.add_argument("--shrinkage", type=float, default=0.0,
                   help="relative ridge that pulls each new leaf's slopes towards its parent's (default 0: the "
                        "paper's plain WLS)")
    p.add_argument("--no-observer", dest="observer", action="store_false",
                   help="do not correct the yaw rate's virtual sensor by the measured ay's network residual "
                        "(online_lmn.observer; on by default where ay's regressors read the same-tick yaw rate)")
    p.add_argument("--mirror", choices=["auto", "on", "off"], default="auto",
                   help="train ay's and the yaw rate's networks on each drive's mirror image too (left and right "
                        "exchanged, online_lmn.mirror; for a symmetric car; about the sensors' estimated offsets "
                        "where ay and the yaw rate disagree). auto (default): with --training simulation, fitted "
                        "with and without it, the one with it kept unless the hold-out's virtual-sensor error is "
                        f"{100 * IMAGE_MARGIN:g} %% or more higher with it; on: always; off: never")
    p.add_argument("--estimation", choices=["auto", "local", "global"], default="auto",
                   help="how the leaves' parameters are estimated last: local (as the fit left them: each leaf by "
                        "its own weighted least squares, the paper's eq. 4, or refined by output error), global "
                        "(jointly on the network's blended output, each leaf's own lags kept as fitted; with a "
                        "hold-out only where that lowers its virtual-sensor error). auto (default): vx's global with "
                        "--training simulation (its free run integrates the blend's one-step bias), every other local")


def fit_options(args) -> dict:
    """Keyword arguments of :class:`~online_lmn.identifier.VehicleIdentifier` from :func:`add_fit_arguments`'s
    options (small and JSON-able: a fleet sends them to its workers)."""
    return {"regressors": load_regressors(args.regressors), "drive": args.drive, "training": args.training,
            "partition": args.partition, "divisions": args.divisions, "max_leaves": args.max_leaves,
            "criterion": args.criterion, "smoothness": args.smoothness, "patience": args.patience,
            "validation_fraction": args.validation_fraction, "shrinkage": args.shrinkage, "observer": args.observer,
            "mirror": {"auto": "auto", "on": True, "off": False}[args.mirror], "estimation": args.estimation}


def load_regressors(value: str):
    from pathlib import Path

    from ..exceptions import ConfigurationError
    from ..regressors import PRESET_NAMES
    if value in PRESET_NAMES:
        return value
    path = Path(value)
    if not path.exists():
        raise ConfigurationError(f"--regressors {value!r}: neither a preset {list(PRESET_NAMES)} nor a file")
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise ConfigurationError(f"{path}: not valid JSON: {err}") from err


def run(args) -> int:
    from ..exceptions import ConfigurationError
    from ..schema import read_drive_csv
    from .paths import check_outputs
    from .progress import Progress
    check_outputs({f"data {i + 1}": d for i, d in enumerate(args.data)} | {"--regressors": args.regressors},
                  {"-o": args.output})
    if args.model in ("single-track", "single-track-ekf"):
        from ..singletrack import COLUMNS, SingleTrack
        from ..singletrack_ekf import SingleTrackEKF
        if len(args.data) != 1:
            raise ConfigurationError(f"--model {args.model} fits one drive, got {len(args.data)} files")
        options = {}
        if args.zero_errors is False:
            options["offsets"] = False
        if args.prior_std is not None:
            options["prior_std"] = None if args.prior_std == "none" else args.prior_std
        if args.initial:
            options["initial"] = dict(args.initial)  # the last of a repeated name counts
        df = read_drive_csv(args.data[0], columns=COLUMNS, allow_implausible=args.allow_implausible,
                            tolerance=args.time_tolerance)
        st = SingleTrack(**options).fit(df)
        model = st if args.model == "single-track" else SingleTrackEKF().seed(st, df)
        model.save(args.output)
        report = {"model": args.output, "rows": len(df), "single_track": st.params_, "zero_errors": st.offsets_}
        if model is not st:
            report |= {"measurement_noise": model.noise_, "q_scale": model.q_scale_}
        from ..persistence import report_json
        print(report_json(report))
        return 0
    if args.zero_errors is not None or args.prior_std is not None or args.initial:
        raise ConfigurationError("--no-zero-errors, --prior-std and --initial only apply with --model single-track "
                                 "or single-track-ekf")
    from ..identifier import VehicleIdentifier
    from ..regressors import resolve_regressors, signals_used
    options = fit_options(args)
    VehicleIdentifier(**options).check()  # before the drives are read
    columns = ("t",) + signals_used(resolve_regressors(options["regressors"], args.drive))
    drives = [read_drive_csv(path, columns=columns, allow_implausible=args.allow_implausible,
                             tolerance=args.time_tolerance) for path in args.data]
    bar = Progress(label="fit")
    ident = VehicleIdentifier(**options)
    ident.fit(drives if len(drives) > 1 else drives[0], progress=lambda name: bar.step(f"fitted {name}"))
    ident.save(args.output)
    summary = {name: {"leaves": s["leaves"], "fit_time_s": round(s["fit_time_s"], 4),
                      "refined_by_output_error": (s["training"] or {}).get("refined"),
                      "estimation": (s["training"] or {}).get("estimation"),
                      "holdout_virtual_sensor_rmse": (s["training"] or {}).get("holdout_virtual_sensor_rmse")}
               for name, s in ident.summary().items()}
    from ..persistence import report_json
    print(report_json({"model": args.output, "drives": len(drives), "rows": sum(len(d) for d in drives),
                       "training": args.training, "outputs": summary}))
    return 0
