"""``online-lmn fleet MANIFEST.csv -o OUT/``: a model per vehicle, fitted and checked on held-out drives, on Dask.

See :mod:`online_lmn.fleet` for the manifest, the outputs and what each vehicle's task does.
"""

from __future__ import annotations

import json

from .fit import add_fit_arguments, fit_options


def add_subparser(subparsers) -> None:
    p = subparsers.add_parser(
        "fleet", help="fit and check one model per vehicle of a manifest, on Dask",
        description="One model per vehicle: fit on its train drives, score its test drives (one-step, virtual "
                    "sensor, online) and flag vehicles that drifted. The manifest CSV has columns vehicle,drive "
                    "and optionally dbc,map,role (train/test; by default a vehicle's last drive tests). Runs on a "
                    "Dask LocalCluster (one worker process per core) or on --scheduler's cluster. Needs the "
                    "'fleet' extra: pip install 'online-lmn[fleet]'.")
    p.add_argument("manifest", help="manifest CSV: vehicle,drive[,dbc,map,role]")
    p.add_argument("-o", "--output", required=True, help="output folder: models/, scores.csv, fleet.json, fleet.png")
    where = p.add_mutually_exclusive_group()
    where.add_argument("--workers", type=int, default=None,
                       help="worker processes of the LocalCluster (default: one per core)")
    where.add_argument("--scheduler", default=None, metavar="tcp://HOST:PORT",
                       help="use the running Dask cluster of this scheduler instead of a LocalCluster")
    where.add_argument("--sequential", action="store_true",
                       help="no Dask: one vehicle after the other in this process (same results)")
    p.add_argument("--forgetting", type=float, default=None,
                   help="forgetting factor of the online runs over the test drives (default the learner's)")
    p.add_argument("--reset-factor", type=float, default=None, metavar="FACTOR",
                   help="covariance resetting of the online runs on a detected change (default the learner's, 10; "
                        "1 turns it off)")
    p.add_argument("--no-figure", action="store_true", help="do not draw fleet.png")
    add_fit_arguments(p)
    p.set_defaults(func=run)


def run(args) -> int:
    import sys

    from ..exceptions import ConfigurationError
    from ..fleet import run as run_fleet
    from .paths import check_outputs
    check_outputs({"MANIFEST": args.manifest, "--regressors": args.regressors}, {}, folders={"-o": args.output})
    if args.workers is not None and args.workers < 1:
        raise ConfigurationError(f"--workers must be at least 1, got {args.workers}")
    if not args.sequential:
        try:
            import distributed  # noqa: F401
        except ImportError as err:
            raise ConfigurationError("the fleet needs Dask: pip install 'online-lmn[fleet]' "
                                     "(or run it with --sequential)") from err
    given = {"forgetting": args.forgetting, "reset_factor": args.reset_factor}
    online = {k: v for k, v in given.items() if v is not None}
    scores = run_fleet(args.manifest, args.output, options=fit_options(args), online_options=online,
                       workers=args.workers, scheduler=args.scheduler, sequential=args.sequential,
                       progress=sys.stderr.isatty(), figure=not args.no_figure)
    with open(f"{args.output}/fleet.json") as f:
        report = json.load(f)
    print(json.dumps({"output": args.output, "vehicles": report["n_vehicles"], "fitted": report["n_fitted"],
                      "drifted": report["drifted"], "failures": len(report["failures"]),
                      "warnings": len(report["warnings"]), "score_rows": len(scores),
                      "wall_s": round(report["timings_s"]["wall"], 2)}))
    return 0
