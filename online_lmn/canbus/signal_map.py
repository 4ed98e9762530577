"""Signal maps: how our signals (slips, steering, measured motion) come out of some DBC's signals.

A map is a TOML file (read with ``tomllib``)::

    [bus]
    timing = "cycle"          # "cycle": our DBC, one tick per alive-counter cycle; "resample": foreign frames
                              # at their own rates, ticks every 100 ms of frame time
    reduce = "mean"           # resample: how the frames inside a tick's 100 ms become one value ("mean", "last")
    strict = true             # load the DBC strictly (opendbc files need false)
    check_ranges = true       # reject frames whose signals leave the DBC's [min|max] (false where the DBC's
                              # ranges are not physical, as in opendbc's)
    max_delta_counter = 2     # cycle timing: largest accepted alive-counter step (AUTOSAR E2E MaxDeltaCounter;
                              # 2 tolerates one lost frame, counted in frames_lost); a repeat is a duplicate

    [signals.steer]           # one table per signal of ours
    message = "STEER_ANGLE_SENSOR"
    signal = ["STEER_ANGLE", "STEER_FRACTION"]   # one name, or several that are summed
    unit = "deg"              # the DBC signal's unit, converted to ours (rad)
    steering_ratio = 16.88    # steering-wheel angle / road-wheel angle
    sign = 1                  # -1 where the car's convention is not ISO 8855
    scale = 1.0               # extra factor, and offset (in our units, added last)
    offset = 0.0
    valid = "STEER_VALID"     # optional: a bit that is 1 when the value is valid
    range = [-1.0, 1.0]       # optional: plausible range in our units; a frame outside it is rejected

    [slip]                    # optional: slips from wheel speeds, as the paper's data set was made:
    message = "WHEEL_SPEEDS"  # s = (v_wheel - v_ref) / max(v_ref, v_min), v_ref = mean of the reference axle
    fl = "WHEEL_SPEED_FL"
    fr = "WHEEL_SPEED_FR"
    rl = "WHEEL_SPEED_RL"
    rr = "WHEEL_SPEED_RR"
    unit = "km/h"
    v_min = 1.0               # m/s
    reference = "rear"        # the undriven axle: "rear" (default) for a front-wheel-drive car, giving the front
                              # slips; "front" for a rear-wheel-drive one, giving the rear slips (and the front ones,
                              # against their own mean: a turn's left/right difference, near 0); "vx" for an
                              # all-wheel-drive car, which has no undriven axle: the four slips against the map's
                              # measured vx ([signals.vx], its newest frame within the signal's timeout)

    [frame_ids]               # optional: where our own messages sit on this bus (DBC ids otherwise)
    LMN_ESTIMATE = 0x6B0

Shipped: ``identity.toml`` (our DBC) and ``toyota_rav4.toml`` (the comma2k19 RAV4 log with opendbc's
``toyota_2017.dbc``).
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

from ..exceptions import ConfigurationError
from ..schema import INPUTS, OUTPUTS, UNITS

__all__ = ["SignalSource", "SlipSource", "SignalMap", "load_signal_map", "shipped_map_path", "UNIT_FACTORS",
           "frame_id"]

# factor from a DBC unit to our SI unit, by our unit
UNIT_FACTORS = {
    "rad": {"rad": 1.0, "deg": math.pi / 180.0, "mrad": 1e-3},
    "m/s": {"m/s": 1.0, "km/h": 1 / 3.6, "kph": 1 / 3.6, "mph": 0.44704},
    "m/s^2": {"m/s^2": 1.0, "m/s2": 1.0, "g": 9.80665},
    "rad/s": {"rad/s": 1.0, "deg/s": math.pi / 180.0},
    "1": {"1": 1.0, "": 1.0, "%": 0.01},
}
SIGNALS = INPUTS + OUTPUTS + ("slip_rl", "slip_rr")


@dataclass(frozen=True)
class SignalSource:
    """One of our signals as ``factor * sum(DBC signals) + offset``."""

    name: str
    message: str
    signals: tuple[str, ...]
    factor: float = 1.0
    offset: float = 0.0
    valid: str | None = None
    lo: float = -math.inf  # plausible range in our units: a frame outside it is rejected ("range")
    hi: float = math.inf

    def value(self, decoded: dict) -> float:
        if self.valid is not None and not decoded.get(self.valid):
            return math.nan
        total = 0.0
        for s in self.signals:
            total += decoded[s]
        return self.factor * total + self.offset


SLIPS = ("slip_fl", "slip_fr", "slip_rl", "slip_rr")
REFERENCES = ("rear", "front", "vx")


@dataclass(frozen=True)
class SlipSource:
    """Slips from the four wheel speeds of one message, each against the mean speed of the reference axle (the
    undriven one): ``s = (v_wheel - v_ref) / max(v_ref, v_min)``. With the rear axle as reference (a front-wheel-drive
    car, the paper's data) the front slips; with the front axle (a rear-wheel-drive car) the rear slips and the front
    ones too, which a drive table must have: the front wheels against their own mean, only a turn's left/right
    difference, near 0. An all-wheel-drive car has no undriven axle: with ``reference = "vx"`` the four slips are
    taken against the measured vx of the map (the decoder's newest, :class:`~online_lmn.canbus.decode.FrameDecoder`),
    as an ESC's slip control takes them against its vehicle-speed estimate."""

    message: str
    fl: str
    fr: str
    rl: str
    rr: str
    factor: float = 1.0  # to m/s
    v_min: float = 1.0
    lo: float = -1.0  # plausible slip range
    hi: float = 1.0
    reference: str = "rear"  # one of REFERENCES

    @property
    def provides(self) -> tuple[str, ...]:
        return SLIPS[:2] if self.reference == "rear" else SLIPS

    def values(self, decoded: dict, vx: float = math.nan) -> dict[str, float]:
        """The slips of one decoded frame (:attr:`provides`); ``vx``: the reference of ``reference = "vx"`` (m/s,
        NaN where there is none: every slip NaN)."""
        f = self.factor
        if self.reference == "vx":
            v_ref = vx
        else:
            a, b = (self.rl, self.rr) if self.reference == "rear" else (self.fl, self.fr)
            v_ref = 0.5 * (decoded[a] + decoded[b]) * f
        den = max(v_ref, self.v_min) if v_ref == v_ref else math.nan
        wheels = (self.fl, self.fr, self.rl, self.rr)
        return {name: (decoded[w] * f - v_ref) / den for name, w in zip(self.provides, wheels)}


@dataclass
class SignalMap:
    name: str
    timing: str = "cycle"
    reduce: str = "mean"
    strict: bool = True
    check_ranges: bool = True
    max_delta_counter: int = 2  # largest accepted alive-counter step (AUTOSAR MaxDeltaCounter): one lost frame
    sources: dict[str, SignalSource] = field(default_factory=dict)
    slip: SlipSource | None = None
    frame_ids: dict[str, int] = field(default_factory=dict)
    path: Path | None = None
    # the channel whose frames are read, as python-can's reader gives it (``can0`` in a candump log, a number in an
    # ASC or BLF one); None: the first that carries the map's messages (a log of several buses is then an error of
    # convert, and a warning of serve)
    channel: str | None = None

    @property
    def messages(self) -> set[str]:
        """DBC messages this map reads."""
        out = {s.message for s in self.sources.values()}
        if self.slip is not None:
            out.add(self.slip.message)
        return out

    @property
    def provides(self) -> set[str]:
        out = set(self.sources)
        if self.slip is not None:
            out |= set(self.slip.provides)
        return out

    def check_against(self, db) -> None:
        """Every message and signal named must exist in the DBC (errors name them)."""
        where = f"{self.path or self.name}"
        known = {m.name for m in db.messages}
        if self.messages and not self.messages & known:  # most likely another car's DBC (or none given: ours)
            raise ConfigurationError(f"{where}: none of the messages it reads ({sorted(self.messages)}) is in the "
                                     f"DBC: is it the DBC this map is written for (--dbc on the command line)?")
        for msg_name in self.messages:
            try:
                msg = db.get_message_by_name(msg_name)
            except KeyError as err:
                raise ConfigurationError(f"{where}: message {msg_name!r} is not in the DBC") from err
            names = {s.name for s in msg.signals}
            wanted = []
            for src in self.sources.values():
                if src.message == msg_name:
                    wanted += list(src.signals) + ([src.valid] if src.valid else [])
            if self.slip is not None and self.slip.message == msg_name:
                wanted += [self.slip.fl, self.slip.fr, self.slip.rl, self.slip.rr]
            missing = [w for w in wanted if w not in names]
            if missing:
                raise ConfigurationError(f"{where}: message {msg_name!r} has no signal(s) {missing}")


MAX_FRAME_ID = 0x1FFFFFFF  # 29-bit extended identifiers


def _number(where: str, table: dict, key: str, default: float) -> float:
    v = table.get(key, default)
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise ConfigurationError(f"{where}: {key} must be a finite number, got {v!r}")
    return float(v)


def _text(where: str, table: dict, key: str) -> str:
    v = table.get(key)
    if not isinstance(v, str) or not v.strip():
        raise ConfigurationError(f"{where}: {key} must be a non-empty string (a DBC name), got {v!r}")
    return v


def _texts(where: str, table: dict, key: str) -> tuple[str, ...]:
    v = table.get(key)
    if isinstance(v, str) and v.strip():
        return (v,)
    if isinstance(v, list) and v and all(isinstance(x, str) and x.strip() for x in v):
        return tuple(v)
    raise ConfigurationError(f"{where}: {key} must be a signal name or a non-empty list of them, got {v!r}")


def _flag(where: str, table: dict, key: str, default: bool) -> bool:
    v = table.get(key, default)
    if not isinstance(v, bool):
        raise ConfigurationError(f"{where}: {key} must be true or false, got {v!r}")
    return v


def check_channel(where: str, value) -> str:
    """A channel name from a map or an option: a non-empty string or a whole number >= 0, as text."""
    if isinstance(value, bool) or not (isinstance(value, str) and value.strip()
                                       or isinstance(value, int) and value >= 0):
        raise ConfigurationError(f"{where} must be a channel as the log names it (can0, or a number), got {value!r}")
    return str(value).strip()


def frame_id(where: str, name: str, value) -> int:
    """A frame id from a map or an option: an integer (or a string such as ``"0x7B0"``) in 0 .. 0x1FFFFFFF."""
    if isinstance(value, str):
        try:
            value = int(value, 0)
        except ValueError as err:
            raise ConfigurationError(f"{where}: {name} = {value!r} is not a frame id (e.g. 0x7B0)") from err
    if isinstance(value, bool) or not isinstance(value, int) or not 0 <= value <= MAX_FRAME_ID:
        raise ConfigurationError(f"{where}: {name} = {value!r} is not a frame id in 0 .. 0x1FFFFFFF")
    return value


def shipped_map_path(name: str) -> Path:
    return Path(str(resources.files("online_lmn.dbc.maps") / f"{name}.toml"))


def _factor(where: str, ours: str, table: dict) -> float:
    unit = table.get("unit", "")
    if not isinstance(unit, str):
        raise ConfigurationError(f"{where}: unit must be a string, got {unit!r}")
    unit = unit.strip()
    target = UNITS[ours]
    options = UNIT_FACTORS[target]
    if unit == "" and target != "1":
        unit = target
    if unit not in options:
        raise ConfigurationError(f"{where}: unit {unit!r} cannot be converted to {target} (known: {sorted(options)})")
    f = options[unit] * _number(where, table, "scale", 1.0)
    sign = table.get("sign", 1)
    if isinstance(sign, bool) or sign not in (1, -1):
        raise ConfigurationError(f"{where}: sign must be 1 or -1, got {sign!r}")
    f *= sign
    if "steering_ratio" in table:
        if ours != "steer":
            raise ConfigurationError(f"{where}: steering_ratio only applies to steer")
        ratio = _number(where, table, "steering_ratio", 1.0)
        if not ratio > 0:
            raise ConfigurationError(f"{where}: steering_ratio must be positive, got {ratio}")
        f /= ratio
    return f


def _range(where: str, table: dict) -> tuple[float, float]:
    r = table.get("range")
    if r is None:
        return -math.inf, math.inf
    if not (isinstance(r, list) and len(r) == 2 and all(isinstance(x, (int, float)) and not isinstance(x, bool)
                                                         for x in r)):
        raise ConfigurationError(f"{where}: range must be [low, high] (two numbers), got {r!r}")
    lo, hi = float(r[0]), float(r[1])
    if not lo < hi:
        raise ConfigurationError(f"{where}: range {r!r} is empty")
    return lo, hi


def load_signal_map(path) -> SignalMap:
    """Read a TOML signal map; a name without a suffix or folder is a shipped map (``identity``,
    ``toyota_rav4``). Errors name the file and the key."""
    p = Path(path)
    if not p.suffix and len(p.parts) == 1:
        p = shipped_map_path(str(path))
    try:
        raw = tomllib.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError as err:
        raise ConfigurationError(f"{p}: signal map not found") from err
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as err:
        raise ConfigurationError(f"{p}: not a valid TOML signal map: {err}") from err
    known = {"bus", "signals", "slip", "frame_ids", "name"}
    extra = set(raw) - known
    if extra:
        raise ConfigurationError(f"{p}: unknown section(s) {sorted(extra)}; known: {sorted(known)}")
    for section in ("bus", "signals", "slip", "frame_ids"):
        if section in raw and not isinstance(raw[section], dict):
            raise ConfigurationError(f"{p}: [{section}] must be a table, got {raw[section]!r}")
    bus = raw.get("bus", {})
    unknown_bus = set(bus) - {"timing", "reduce", "strict", "check_ranges", "max_delta_counter", "channel"}
    if unknown_bus:
        raise ConfigurationError(f"{p}: [bus] unknown key(s) {sorted(unknown_bus)}")
    timing = bus.get("timing", "cycle")
    if timing not in ("cycle", "resample"):
        raise ConfigurationError(f"{p}: [bus] timing must be 'cycle' or 'resample', got {timing!r}")
    reduce = bus.get("reduce", "mean")
    if reduce not in ("mean", "last"):
        raise ConfigurationError(f"{p}: [bus] reduce must be 'mean' or 'last', got {reduce!r}")
    sources = {}
    for ours, table in raw.get("signals", {}).items():
        where = f"{p}: [signals.{ours}]"
        if not isinstance(table, dict):
            raise ConfigurationError(f"{where}: must be a table, got {table!r}")
        if ours not in SIGNALS:
            raise ConfigurationError(f"{where}: unknown signal; ours are {list(SIGNALS)}")
        unknown = set(table) - {"message", "signal", "unit", "scale", "sign", "offset", "steering_ratio", "valid",
                                "range"}
        if unknown:
            raise ConfigurationError(f"{where}: unknown key(s) {sorted(unknown)}")
        if "message" not in table or "signal" not in table:
            raise ConfigurationError(f"{where}: needs 'message' and 'signal'")
        sigs = _texts(where, table, "signal")
        lo, hi = _range(where, table)
        valid = _text(where, table, "valid") if "valid" in table else None
        sources[ours] = SignalSource(ours, _text(where, table, "message"), sigs, _factor(where, ours, table),
                                     _number(where, table, "offset", 0.0), valid, lo, hi)
    slip = None
    if "slip" in raw:
        t = raw["slip"]
        where = f"{p}: [slip]"
        missing = [k for k in ("message", "fl", "fr", "rl", "rr") if k not in t]
        if missing:
            raise ConfigurationError(f"{where}: missing key(s) {missing}")
        unknown = set(t) - {"message", "fl", "fr", "rl", "rr", "unit", "v_min", "range", "reference"}
        if unknown:
            raise ConfigurationError(f"{where}: unknown key(s) {sorted(unknown)}")
        unit = t.get("unit", "m/s")
        if not isinstance(unit, str) or unit not in UNIT_FACTORS["m/s"]:
            raise ConfigurationError(f"{where}: wheel-speed unit {unit!r} unknown "
                                     f"(known: {sorted(UNIT_FACTORS['m/s'])})")
        lo, hi = _range(where, t) if "range" in t else (-1.0, 1.0)
        v_min = _number(where, t, "v_min", 1.0)
        if not v_min > 0:
            raise ConfigurationError(f"{where}: v_min must be positive (m/s), got {v_min}")
        reference = t.get("reference", "rear")
        if reference not in REFERENCES:
            raise ConfigurationError(f"{where}: reference must be 'rear' (the undriven axle of a front-wheel-drive "
                                     f"car), 'front' (of a rear-wheel-drive one) or 'vx' (the measured speed, for "
                                     f"an all-wheel-drive car), got {reference!r}")
        if reference == "vx" and "vx" not in sources:
            raise ConfigurationError(f"{where}: reference = 'vx' takes the slips against the map's vx: it needs "
                                     f"[signals.vx]")
        slip = SlipSource(*(_text(where, t, k) for k in ("message", "fl", "fr", "rl", "rr")),
                          UNIT_FACTORS["m/s"][unit], v_min, lo, hi, reference)
        both = sorted(set(slip.provides) & set(sources))
        if both:
            raise ConfigurationError(f"{p}: {', '.join(both)} come either from [signals] or from [slip], not both")
    ids = {str(k): frame_id(f"{p}: [frame_ids]", k, v) for k, v in raw.get("frame_ids", {}).items()}
    delta = bus.get("max_delta_counter", 2)
    if isinstance(delta, bool) or not isinstance(delta, int) or not 1 <= delta <= 15:
        raise ConfigurationError(f"{p}: [bus] max_delta_counter must be an integer in 1 .. 15, got {delta!r}")
    m = SignalMap(name=str(raw.get("name", p.stem)), timing=timing, reduce=reduce,
                  strict=_flag(f"{p}: [bus]", bus, "strict", True),
                  check_ranges=_flag(f"{p}: [bus]", bus, "check_ranges", True), max_delta_counter=delta,
                  sources=sources, slip=slip, frame_ids=ids, path=p,
                  channel=check_channel(f"{p}: [bus] channel", bus["channel"]) if "channel" in bus else None)
    missing = [s for s in INPUTS if s not in m.provides]
    if missing:
        raise ConfigurationError(f"{p}: the map does not provide the input(s) {missing}")
    return m
