"""``online-lmn fit DATA.csv -o MODEL.json``: grow the three networks by HBT on a recorded drive."""

from __future__ import annotations

import json


def add_subparser(subparsers) -> None:
    p = subparsers.add_parser("fit", help="fit a model on a drive CSV",
                              description="Fit one LMN per output (HBT) on a 10 Hz drive CSV; the whole file trains.")
    p.add_argument("data", help="drive CSV in the data schema")
    p.add_argument("-o", "--output", required=True, help="model JSON to write")
    p.add_argument("--regressors", default="paper",
                   help="preset 'paper' (Table 1) or 'extended', or a JSON file mapping output -> terms")
    p.add_argument("--max-leaves", type=int, default=15)
    p.add_argument("--criterion", choices=["validation", "aicc", "max_leaves"], default="validation")
    p.add_argument("--smoothness", type=float, default=0.25)
    p.add_argument("--validation-fraction", type=float, default=0.2)
    p.set_defaults(func=run)


def load_regressors(value: str):
    from pathlib import Path

    from ..exceptions import ConfigurationError
    if value in ("paper", "extended"):
        return value
    path = Path(value)
    if not path.exists():
        raise ConfigurationError(f"--regressors {value!r}: neither a preset (paper, extended) nor a file")
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise ConfigurationError(f"{path}: not valid JSON: {err}") from err


def run(args) -> int:
    from ..identifier import VehicleIdentifier
    from ..schema import read_drive_csv
    from .progress import Progress
    df = read_drive_csv(args.data)
    bar = Progress(label="fit")
    ident = VehicleIdentifier(load_regressors(args.regressors), max_leaves=args.max_leaves,
                              criterion=args.criterion, smoothness=args.smoothness,
                              validation_fraction=args.validation_fraction)
    ident.fit(df, progress=lambda name: bar.step(f"fitted {name}"))
    ident.save(args.output)
    summary = {name: {"leaves": s["leaves"], "fit_time_s": round(s["fit_time_s"], 4)}
               for name, s in ident.summary().items()}
    print(json.dumps({"model": args.output, "rows": len(df), "outputs": summary}))
    return 0
