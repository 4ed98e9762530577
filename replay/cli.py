"""``lmn-replay SOURCE [-i IFACE] [-c CHANNEL] [--rate R] [--loop] [--dbc DBC] [--map MAP]``."""

from __future__ import annotations

import argparse
import json
import math
import signal
import sys
from pathlib import Path

from online_lmn.cli.canopts import add_bus_arguments, add_log_channel_argument, open_bus, parse_frame_ids
from online_lmn.exceptions import ConfigurationError, LMNError

from .daemon import LOOP_PAUSE, ReplayDaemon, is_drive_csv, load_source, missing_rear_slips

ENCODING_OPTIONS = ("--dbc", "--map", "--frame-id", "--allow-implausible")  # what encodes a drive CSV


def _rate(text: str) -> float:
    try:
        rate = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"a number, got {text!r}") from None
    if not (math.isfinite(rate) and rate >= 0):
        raise argparse.ArgumentTypeError(f"a finite number >= 0 (0: no pacing), got {text!r}")
    return rate


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="lmn-replay", description="Replay a CAN log or a drive CSV onto a CAN bus.")
    p.add_argument("source", help="CAN log (asc, blf, log, csv, trc, .gz) or a drive CSV in online_lmn's schema")
    add_bus_arguments(p)
    p.add_argument("--rate", type=_rate, default=1.0,
                   help="speed factor (default 1: real time; 2 = twice real time; 0 = no pacing, which loses frames "
                        "on udp_multicast: up to 100 loses none here, see bench/udp_rate.py)")
    p.add_argument("--loop", action="store_true",
                   help=f"repeat the source until stopped, {LOOP_PAUSE:g} s apart (a receiver reads each lap as a "
                        "drive of its own)")
    p.add_argument("--dbc", help="DBC to encode a drive CSV (default: online_lmn's vehicle_dynamics.dbc)")
    p.add_argument("--map", help="signal map whose [frame_ids] place our messages (drive CSV only)")
    p.add_argument("--frame-id", nargs="+", default=[], metavar="MESSAGE=ID", help="move one of our messages")
    p.add_argument("--allow-implausible", action="store_true",
                   help="encode a drive CSV whose values are beyond the plausible physical limits (refused by "
                        "default as a likely unit mix-up; values beyond the DBC's ranges are clamped and counted)")
    add_log_channel_argument(p, "send")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress line")
    p.add_argument("--debug", action="store_true", help="show tracebacks on errors")
    from online_lmn import __version__
    p.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    return p


def _one_channel(args, frames: list, channels: list) -> list:
    """The frames of ``--log-channel`` alone (of a CAN log: a drive CSV, refused before, has one bus)."""
    from online_lmn.canbus.signal_map import check_channel
    want = check_channel("--log-channel", args.log_channel)
    mine = [f for f in frames if f.channel is not None and str(f.channel) == want]
    if not mine:
        raise ConfigurationError(f"--log-channel {want}: {args.source} has no frame of that channel (its channels: "
                                 f"{', '.join(channels) or 'none named'})")
    return mine


def _check_encoding_options(args) -> None:
    """The options that encode a drive CSV, refused for a CAN log, which is replayed as recorded: given with one they
    would change nothing."""
    given = [o for o in ENCODING_OPTIONS if getattr(args, o[2:].replace("-", "_"))]
    source = Path(args.source)
    if given and source.is_file() and not is_drive_csv(source):
        raise ConfigurationError(f"{', '.join(given)}: {source} is a CAN log, replayed as recorded; "
                                 f"{'they apply' if len(given) > 1 else 'it applies'} to a drive CSV, which is encoded")


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    # the handlers come first: a SIGTERM while the source loads or the bus opens ends the run cleanly (exit 0,
    # nothing sent), never with a traceback
    stop = {"requested": False, "daemon": None}

    def on_signal(signum, frame):
        stop["requested"] = True
        if stop["daemon"] is not None:
            stop["daemon"].stop()
    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    bus = None
    try:
        try:
            from online_lmn.canbus.database import LMNCodec, load_dbc
            _check_encoding_options(args)
            frame_ids = {}
            if args.map:  # where our messages sit on that bus (its ids of the car's own messages: not ours to send)
                from online_lmn.canbus.signal_map import load_signal_map
                frame_ids.update({k: v for k, v in load_signal_map(args.map).frame_ids.items() if k.startswith("LMN_")})
            frame_ids.update(parse_frame_ids(args.frame_id))  # (a message that is not ours: the codec refuses it)
            codec = LMNCodec(load_dbc(args.dbc) if args.dbc else None, frame_ids=frame_ids)
            drive = is_drive_csv(args.source)
            if drive and args.log_channel is not None:
                raise ConfigurationError(f"--log-channel: {args.source} is a drive CSV, encoded for one bus; it "
                                         "applies to a CAN log of several")
            frames = load_source(args.source, codec, allow_implausible=args.allow_implausible)
            channels = sorted({str(f.channel) for f in frames if f.channel is not None})
            if args.log_channel is not None:
                frames = _one_channel(args, frames, channels)
                channels = [args.log_channel]
            rear = missing_rear_slips(args.source) if drive else []
            bus = open_bus(args)
        except (LMNError, OSError, ValueError) as err:
            if args.debug:
                raise
            print(f"error: {err}", file=sys.stderr)
            return 2

        def progress(sent, total, elapsed):
            print(f"\rreplay: {sent}/{total} frames, {elapsed:6.1f} s", end="", file=sys.stderr, flush=True)
        daemon = ReplayDaemon(frames, bus, rate=args.rate, loop=args.loop,
                              progress=None if args.quiet else progress)
        stop["daemon"] = daemon
        if stop["requested"]:
            daemon.stop()
        print(f"replaying {len(frames)} frames of {args.source} on {args.interface} channel {args.channel} "
              f"(from {args.bus_source}; rate {args.rate:g}{', looped' if args.loop else ''})", file=sys.stderr,
              flush=True)
        if 0 < args.rate < 1 / 16:  # (our DBC's cycle timing: online_lmn.canbus.ticks)
            print(f"replay: at --rate {args.rate:g} two 100 ms cycles are more than a counter period (1.6 s) apart, "
                  "which a receiver of our DBC's cycles reads as a gap after every cycle (it starts its lag history "
                  "afresh): use --rate 0.0625 (1/16) or more", file=sys.stderr, flush=True)
        if len(channels) > 1:  # a log of several buses, all sent on one: a receiver cannot tell them apart
            print(f"replay: {args.source} holds frames of {len(channels)} channels ({', '.join(channels[:5])}), "
                  "all sent on this one bus: where they share ids, a receiver reads them as one (--log-channel sends "
                  "one)", file=sys.stderr, flush=True)
        if rear:  # (after the first line, which says which bus it opened)
            print(f"replay: {args.source} has no {' or '.join(rear)}: LMN_WHEEL_SLIP sends them as not available "
                  "(SNA); a model of a rear- or all-wheel-drive car on the bus holds its estimates without them",
                  file=sys.stderr, flush=True)
        summary = daemon.run()
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        if bus is not None:
            bus.shutdown()
    if not args.quiet:
        print(file=sys.stderr)
    summary["values_clamped"] = codec.clamped  # drive CSV values the encoder clamped to the DBC's ranges
    if codec.clamped:
        print(f"replay: {codec.clamped} value(s) were beyond the DBC's ranges and sent clamped", file=sys.stderr)
    print(json.dumps({"source": args.source, **summary}))
    return 0
