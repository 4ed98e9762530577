"""Bus and DBC options shared by ``serve``, ``convert`` and ``lmn-replay``, spelled as python-can's own tools."""

from __future__ import annotations

import argparse

from ..exceptions import ConfigurationError


def add_bus_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("-i", "--interface", default=None,
                   help="python-can interface (socketcan, pcan, vector, kvaser, udp_multicast, virtual, ...); "
                        "default: python-can's configuration (CAN_INTERFACE, ~/.canrc, can.ini)")
    p.add_argument("-c", "--channel", default=None,
                   help="channel of the interface; default: python-can's configuration (CAN_CHANNEL, ...), for "
                        "udp_multicast its default group 239.74.163.2")
    p.add_argument("-b", "--bitrate", type=_bitrate, default=None, help="bitrate in bit/s")
    p.add_argument("--bus-kwargs", nargs="+", default=[], metavar="KEY=VALUE",
                   help="further keyword arguments of can.Bus, e.g. receive_own_messages=False")


def _bitrate(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"a whole number of bit/s, got {text!r}") from None
    if value <= 0:
        raise argparse.ArgumentTypeError(f"a positive number of bit/s, got {text!r}")
    return value


def add_map_arguments(p: argparse.ArgumentParser, dbc_required: bool = False) -> None:
    p.add_argument("--dbc", required=dbc_required,
                   help="the DBC the signal map reads (default: online_lmn's vehicle_dynamics.dbc)")
    p.add_argument("--map", default="identity",
                   help="signal map TOML, or a shipped one by name: identity (default), toyota_rav4")
    p.add_argument("--frame-id", nargs="+", default=[], metavar="MESSAGE=ID",
                   help="move one of our messages to another frame id, e.g. LMN_ESTIMATE=0x7B0")


def add_log_channel_argument(p: argparse.ArgumentParser, what: str, default: str = "") -> None:
    """``--log-channel CH``: of a CAN log of several buses, the one channel whose frames the command ``what``s
    (checked where it is used: :func:`online_lmn.canbus.signal_map.check_channel`)."""
    p.add_argument("--log-channel", metavar="CH",
                   help=f"of a CAN log of several buses, {what} only this channel's frames, as python-can's reader "
                        f"names it (can0 in a candump log, a number in an ASC or BLF one{default})")


def _value(text: str):
    low = text.lower()
    if low in ("true", "false"):
        return low == "true"
    if low in ("none", "null"):
        return None
    for conv in (int, lambda s: int(s, 0), float):
        try:
            return conv(text)
        except ValueError:
            pass
    return text


def _pairs(items, option: str, form: str):
    """``KEY=VALUE`` words of a repeatable option, split once at the first ``=``."""
    for item in items:
        if "=" not in item:
            raise ConfigurationError(f"{option}: {item!r} is not {form}")
        k, v = item.split("=", 1)
        yield k.strip(), v.strip()


def parse_kwargs(items) -> dict:
    """``--bus-kwargs`` values: int, float, true/false, none or a string."""
    return {k: _value(v) for k, v in _pairs(items, "--bus-kwargs", "KEY=VALUE")}


def parse_frame_ids(items) -> dict:
    from ..canbus.signal_map import frame_id
    return {k: frame_id("--frame-id", k, v) for k, v in _pairs(items, "--frame-id", "MESSAGE=ID")}


def bus_config(args) -> tuple[str, object, str]:
    """(interface, channel, where they came from) as python-can's own tools resolve them: the options first, then
    python-can's configuration (``CAN_INTERFACE`` / ``CAN_CHANNEL``, ``~/.canrc``, ``can.ini``)."""
    import can

    from ..exceptions import BusError
    given = {k: v for k, v in (("interface", args.interface), ("channel", args.channel)) if v is not None}
    try:
        cfg = can.util.load_config(config=dict(given))
    except Exception as err:  # CanInterfaceNotImplementedError when nothing names an interface, or an unknown one
        if "interface" in given:
            raise BusError(f"unknown CAN interface {given['interface']!r} (-i/--interface); python-can's are "
                           f"{', '.join(sorted(can.VALID_INTERFACES))}") from err
        raise BusError("no CAN interface: give -i/--interface (e.g. -i socketcan -c can0, -i virtual) or set "
                       f"python-can's configuration (CAN_INTERFACE, ~/.canrc) ({err})") from err
    interface, channel = cfg["interface"], cfg.get("channel")
    if channel is None and interface == "udp_multicast":
        from can.interfaces.udp_multicast import UdpMulticastBus
        channel = UdpMulticastBus.DEFAULT_GROUP_IPv4
    source = "options" if len(given) == 2 else ("python-can's configuration" if not given else
                                                 "options and python-can's configuration")
    return interface, channel, source


def open_bus(args):
    """``can.Bus`` from the options (or python-can's configuration); errors become BusError naming the interface
    and channel. Sets ``args.interface`` / ``args.channel`` / ``args.bus_source`` to what was used."""
    import can

    from ..exceptions import BusError
    args.interface, args.channel, args.bus_source = bus_config(args)
    kwargs = parse_kwargs(args.bus_kwargs)
    if args.bitrate is not None:
        kwargs["bitrate"] = args.bitrate
    if args.interface == "virtual":
        kwargs.setdefault("preserve_timestamps", True)  # keep the sender's frame times on the in-process bus
    try:
        return can.Bus(interface=args.interface, channel=args.channel, **kwargs)
    except Exception as err:  # python-can raises CanError, ImportError, OSError, ValueError... per interface
        raise BusError(f"cannot open {args.interface} bus on channel {args.channel!r} (from {args.bus_source}): "
                       f"{type(err).__name__}: {err}") from err


def load_map_and_dbc(args):
    """(signal map, its DBC, our codec) from ``--map``, ``--dbc`` and ``--frame-id``."""
    from ..canbus.convert import load_map_and_dbc
    return load_map_and_dbc(args.map, args.dbc, parse_frame_ids(args.frame_id))
