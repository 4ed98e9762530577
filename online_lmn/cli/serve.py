"""``online-lmn serve``: the in-vehicle service on a CAN bus."""

from __future__ import annotations

import json
import logging
import signal
import sys
import time
from pathlib import Path

from .canopts import add_bus_arguments, add_map_arguments, load_map_and_dbc, open_bus
from .learning import add_learning_argument


def add_subparser(subparsers) -> None:
    p = subparsers.add_parser(
        "serve", help="identify on a CAN bus: decode slips and steering, adapt, publish estimates",
        description="Decode the configured frames, tick at 10 Hz, run the online identifier and publish "
                    "LMN_ESTIMATE and LMN_STATUS every tick. SIGINT / SIGTERM save the state, write the stats "
                    "and exit 0.")
    p.add_argument("--model", required=True, help="model JSON written by 'online-lmn fit'")
    add_map_arguments(p)
    add_bus_arguments(p)
    p.add_argument("--state", metavar="STATE.json",
                   help="resume from this online state if it exists; save it periodically and on exit. A state "
                        "that cannot be resumed (corrupt, of another model, of an unknown version) is renamed "
                        "aside, kept, and the service starts from the model, with a warning")
    p.add_argument("--state-interval", type=float, default=30.0, help="seconds between state saves (default 30)")
    p.add_argument("--record", metavar="EST.csv", help="write every published estimate (t, vx, ay, yaw_rate, flags)")
    p.add_argument("--stats-json", metavar="STATS.json", help="write frame and tick statistics on exit")
    p.add_argument("--forgetting", type=float, default=None,
                   help="forgetting factor lambda (default 0.995; given with a resumed --state, it replaces the "
                        "state's from the first tick)")
    p.add_argument("--reset-factor", type=float, default=None, metavar="FACTOR",
                   help="covariance resetting on a detected change of the car or road, the factor (default 10; 1 "
                        "turns it off; given with a resumed --state, it replaces the state's)")
    add_learning_argument(p, "; given with a resumed --state, it replaces the state's from the first tick")
    p.add_argument("--max-ticks", type=int, default=None, help="exit after this many ticks")
    p.add_argument("--warn-after", type=float, default=5.0, metavar="SECONDS",
                   help="warn when no frame has arrived after this long, or none of the frames decodes (default 5)")
    p.add_argument("-q", "--quiet", action="store_true",
                   help="do not log rejected frames (they are logged at most once a second per reason, and counted)")
    p.set_defaults(func=run)


def run(args) -> int:
    from ..canbus.service import IdentifierService, check_inputs
    from ..identifier import VehicleIdentifier
    from ..online import OnlineIdentifier
    from ..persistence import dump_json_atomic
    from ..regressors import signals_used

    from ..exceptions import ConfigurationError
    from .paths import check_outputs
    if args.max_ticks is not None and args.max_ticks < 1:
        raise ConfigurationError(f"--max-ticks must be at least 1, got {args.max_ticks} (leave it out to run until "
                                 f"stopped)")
    if not args.warn_after > 0:
        raise ConfigurationError(f"--warn-after must be positive (seconds), got {args.warn_after}")
    if not args.state_interval > 0:
        raise ConfigurationError(f"--state-interval must be positive (seconds), got {args.state_interval}")
    # --state is read (if it exists) and written: it is an output that must not be the model or another output
    check_outputs({"--model": args.model, "--dbc": args.dbc, "--map": args.map},
                  {"--state": args.state, "--record": args.record, "--stats-json": args.stats_json})
    logging.basicConfig(level=logging.ERROR if args.quiet else logging.WARNING,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    smap, db, codec = load_map_and_dbc(args)
    model = VehicleIdentifier.load(args.model)  # always: a state is resumed only on the model it was learned on
    check_inputs([s for s in signals_used(model.specs_) if s not in model.networks_], smap)  # before anything moves
    given = {k: v for k, v in {"forgetting": args.forgetting, "training": args.learning,
                               "reset_factor": args.reset_factor}.items() if v is not None}
    online, aside = _resumed(args.state, model, args.model)
    if online is not None:
        start = f"resumed from {args.state}"
        if given:  # the options given replace the state's, from the first tick
            online.set_params(**given)
    else:
        online = OnlineIdentifier(model, **given)
        start = f"fresh state: {args.state} could not be resumed, kept as {aside}" if aside else "fresh state"
    bus = open_bus(args)
    service = IdentifierService(online, smap, db, codec, bus=bus, record=args.record, state_path=args.state)

    def on_signal(signum, frame):
        service.stop()
    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}

    def ready():
        learning = ", ".join(f"{o} {m}" for o, m in zip(online.outputs, online.modes_))
        print(f"serving on {args.interface} channel {args.channel} (from {args.bus_source}; {smap.name} map, "
              f"{start}; learning {learning})", file=sys.stderr, flush=True)
    def status(st):  # candump-style: one rewritten line on a terminal
        modes = "  ".join(f"{o} {m}" for o, m in service.last_modes.items())
        sys.stderr.write(f"\rticks {st['ticks_processed']}  estimates {st['estimates_published']}  frames "
                         f"{st['frames']['frames']}  rejected {st['frames']['rejected_total']}  lost "
                         f"{st['frames']['lost']}  {modes}   ")
        sys.stderr.flush()
    try:
        service.serve(bus, state_interval=args.state_interval, max_ticks=args.max_ticks, ready=ready,
                      warn_after=args.warn_after, where=f"{args.interface} channel {args.channel}",
                      status=status if sys.stderr.isatty() and not args.quiet else None)
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        service.close()
        bus.shutdown()
    stats = service.stats()
    if args.stats_json:
        dump_json_atomic(stats, args.stats_json)
    fr = stats["frames"]
    gaps = stats["ticks"]["gaps"]
    if fr["lost"] or stats["ticks"]["incomplete_cycles"] or gaps:  # the receiver sees what the sender cannot: say it
        print(f"serve: {fr['lost']} input frame(s) lost (alive-counter gaps), "
              f"{stats['ticks']['incomplete_cycles']} incomplete cycle(s), {gaps} gap(s) that no tick stands for "
              "(the lag history started afresh after each): the sender ran faster than the bus or this process "
              "carried, or frames were dropped", file=sys.stderr)
    if stats["kinematics"]:  # the map's sign or unit of a signal looks off
        print(f"serve: the decoded signals' kinematics: {stats['kinematics']}; check the signal map",
              file=sys.stderr)
    if fr["own_id_collisions"]:  # another node sends on our output ids: what we publish collides with it
        print(f"serve: {fr['own_id_collisions']} frame(s) of another node on our output ids "
              f"({', '.join(f'0x{i:X}' for i in sorted(service.adapter.decoder.own_ids))}): the estimates published "
              "there collide with them; move ours to ids free on this bus with --frame-id (e.g. "
              "LMN_ESTIMATE=0x7B0 LMN_STATUS=0x7B1, if those are)", file=sys.stderr)
    print(json.dumps({"ticks": stats["ticks_processed"], "estimates_published": stats["estimates_published"],
                      "frames": fr["frames"], "rejected": fr["rejected_total"], "lost": fr["lost"],
                      "incomplete_cycles": stats["ticks"]["incomplete_cycles"], "gaps": gaps}), file=sys.stderr)
    return 0


def _resumed(state, model, model_path):
    """(the online state of file ``state`` resumed on ``model`` at the start of a new drive, None) or, where there is
    none to resume, (None, None). The learned state is kept, the lag history is not: a new process is a new session
    on the bus (the car started again, maybe hours later), and a lag of the last one read as measured would be
    learned from. One that cannot be resumed (corrupt, learned on another model, of a version this package does not
    read) must neither stop the service in the car nor be overwritten by its first save: it is renamed aside
    (``STATE.unusable-<UTC time>.json``, the second item), a warning says why, and the service starts from the model.
    Where it cannot even be renamed, its error stands (the service would overwrite it)."""
    from ..exceptions import ModelFileError
    from ..online import OnlineIdentifier
    if not (state and Path(state).exists()):
        return None, None
    try:
        online = OnlineIdentifier.load(state, model)
    except ModelFileError as err:
        path = Path(state)
        stamp, k = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime()), 1
        aside = path.with_name(f"{path.stem}.unusable-{stamp}{path.suffix}")
        while aside.exists():  # (restarted within the second)
            k += 1
            aside = path.with_name(f"{path.stem}.unusable-{stamp}-{k}{path.suffix}")
        try:
            path.rename(aside)
        except OSError as move:
            raise ModelFileError(f"{err} (--model {model_path}); and it cannot be moved aside to start afresh "
                                 f"({move})") from err
        logging.getLogger(__name__).warning("cannot resume --state: %s (--model %s); kept as %s, serving from the "
                                            "model's fresh state", err, model_path, aside)
        return None, str(aside)
    online.new_drive()
    return online, None
