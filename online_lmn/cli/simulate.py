"""``online-lmn simulate``: make a drive with the two-track simulator."""

from __future__ import annotations

import json


def add_subparser(subparsers) -> None:
    from ..simulator import SCENARIOS, VEHICLES
    p = subparsers.add_parser("simulate", help="simulate a drive (10 Hz CSV in the data schema)",
                              description="Simulate a drive with the two-track vehicle model (eq. 14).")
    p.add_argument("-n", "--samples", type=int, default=2500, help="number of 10 Hz samples (default 2500)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--scenario", choices=sorted(SCENARIOS), default="default",
                   help="; ".join(f"{k}: {v.description}" for k, v in SCENARIOS.items()).replace("%", "%%")
                   + " (default: default)")  # (argparse formats help with %: the descriptions' "80 %" escaped)
    p.add_argument("--vehicle", choices=sorted(VEHICLES), default="v70",
                   help="v70: front-wheel-drive estate (the default data's car); rwd: a different, rear-wheel-drive "
                        "saloon (default v70)")
    p.add_argument("--no-noise", action="store_true", help="leave out the sensor noise")
    p.add_argument("-o", "--output", required=True, help="CSV file to write")
    p.set_defaults(func=run)


def run(args) -> int:
    from ..schema import write_drive_csv
    from ..simulator import SCENARIOS, simulate
    from .paths import check_outputs
    check_outputs({}, {"-o": args.output})
    from .progress import Progress
    with Progress(args.samples, "simulate") as bar:
        df = simulate(args.samples, seed=args.seed, scenario=args.scenario, params=args.vehicle,
                      noise=not args.no_noise, progress=bar.update)
        bar.update(args.samples)
    write_drive_csv(df, args.output)
    meta = {"rows": len(df), "vehicle_name": args.vehicle, "scenario": args.scenario,
            "description": SCENARIOS[args.scenario].description, **df.attrs}
    print(json.dumps(meta))
    return 0
