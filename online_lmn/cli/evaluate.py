"""``online-lmn evaluate MODEL.json DATA.csv``: score a model on a drive; optionally write its estimates."""

from __future__ import annotations

import json
import sys


def add_subparser(subparsers) -> None:
    p = subparsers.add_parser("evaluate", help="score a model on a drive CSV",
                              description="RMSE and NMSE (eqs. 15-17) of each output on a drive.")
    p.add_argument("model", help="model JSON written by 'online-lmn fit'")
    p.add_argument("data", help="drive CSV in the data schema")
    p.add_argument("--mode", choices=["one-step", "simulation"], default="one-step",
                   help="one-step (measured past outputs) or simulation (free run)")
    p.add_argument("--online", action="store_true",
                   help="run the online identifier prequentially (estimate, then learn, tick by tick)")
    p.add_argument("--forgetting", type=float, default=0.995, help="with --online: forgetting factor lambda")
    p.add_argument("--state", metavar="STATE.json", help="with --online: save the final online state here")
    p.add_argument("--json", action="store_true", help="print the scores as JSON on stdout")
    p.add_argument("--predictions", metavar="PRED.csv",
                   help="write t, vx, ay, yaw_rate estimates, one row per input row (empty: no estimate)")
    p.set_defaults(func=run)


def write_predictions(pred, path) -> None:
    pred.to_csv(path, index=False, float_format="%.10g", na_rep="")


def run(args) -> int:
    from ..identifier import VehicleIdentifier
    from ..metrics import score_outputs
    from ..schema import read_drive_csv
    model = VehicleIdentifier.load(args.model)
    extra = {}
    if args.online:
        from ..online import OnlineIdentifier
        df = read_drive_csv(args.data, allow_missing_outputs=True)
        from .progress import Progress
        online = OnlineIdentifier(model, forgetting=args.forgetting)
        with Progress(len(df), "online") as bar:
            pred = online.run(df, progress=bar.update)
            bar.update(len(df))
        mode = "online"
        extra = {"counters": online.counters_,
                 "modes": {c: pred[f"{c}_mode"].value_counts().to_dict() for c in model.outputs}}
        if args.state:
            online.save(args.state)
    else:
        df = read_drive_csv(args.data)
        pred = model.predict(df, args.mode)
        mode = args.mode
    scores = score_outputs({c: df[c].to_numpy() for c in model.outputs}, {c: pred[c].to_numpy() for c in model.outputs})
    if args.predictions:
        write_predictions(pred[["t"] + model.outputs], args.predictions)
    report = {"model": str(args.model), "data": str(args.data), "mode": mode, "rows": len(df),
              "outputs": scores, **extra}
    if args.json:
        json.dump(report, sys.stdout)
        sys.stdout.write("\n")
    else:
        print(f"{'output':<9} {'RMSE':>10} {'NMSE':>9} {'n':>6}   ({mode}, {len(df)} rows)")
        for c, s in scores.items():
            print(f"{c:<9} {s['rmse']:>10.5f} {s['nmse']:>9.5f} {s['n']:>6}")
    return 0
