"""DBC loading (cantools) and the codec of online_lmn's own messages (``dbc/vehicle_dynamics.dbc``).

cantools errors are wrapped in :class:`online_lmn.BusError` naming the file. :class:`LMNCodec` precompiles our
messages once (cantools message objects, frame-id remapping, data IDs for the CRC) so that encoding a frame in the
10 Hz tick does no lookups it need not do.
"""

from __future__ import annotations

import math
from importlib import resources
from pathlib import Path

import can
import cantools

from ..exceptions import BusError, ConfigurationError
from ..schema import SAMPLE_PERIOD
from .e2e import COUNTER_MODULO, e2e_crc

__all__ = ["load_dbc", "default_dbc_path", "LMNCodec", "INPUT_MESSAGES", "OUTPUT_MESSAGES",
           "signal_timeout", "message_cycle_time", "unavailable_values", "UNAVAILABLE_NAMES"]

INPUT_MESSAGES = ("LMN_WHEEL_SLIP", "LMN_STEERING", "LMN_MOTION")
OUTPUT_MESSAGES = ("LMN_ESTIMATE", "LMN_STATUS")
MAX_STANDARD_ID = 0x7FF  # 11-bit identifiers: our messages are standard frames (sent so, and read only so)


def default_dbc_path() -> Path:
    """``vehicle_dynamics.dbc`` as installed with the package."""
    return Path(str(resources.files("online_lmn.dbc") / "vehicle_dynamics.dbc"))


def load_dbc(path=None, strict: bool = True):
    """Load a DBC file. ``strict`` (the default) refuses overlapping signals and other inconsistencies, with
    cantools' message naming them; ``strict=False`` (a map's ``[bus] strict = false``) for production DBCs with
    overlapping or odd signals (opendbc's)."""
    path = Path(path) if path is not None else default_dbc_path()
    try:
        return cantools.database.load_file(str(path), database_format="dbc", strict=strict)
    except FileNotFoundError as err:
        raise BusError(f"{path}: DBC file not found") from err
    except Exception as err:  # cantools raises several unrelated types (ParseError, UnsupportedDatabaseFormat, ...)
        hint = ""
        if strict:
            try:
                cantools.database.load_file(str(path), database_format="dbc", strict=False)
                hint = " (it loads with strict = false in the map's [bus] section, if that is intended)"
            except Exception:
                pass
        raise BusError(f"{path}: cannot load DBC strictly: {err}{hint}" if hint else
                       f"{path}: cannot load DBC: {type(err).__name__}: {err}") from err


UNAVAILABLE_NAMES = ("sna", "signal not available", "not available", "invalid", "error", "fault")
"""Names of a signal's value-table entry (``VAL_``, case and spaces aside) that mark a raw value as no measurement:
the automotive convention of a reserved value, ``SNA`` ("signal not available"), for a sender that cannot give the
signal (a wheel-speed sensor failed, a value not yet initialised)."""


def unavailable_values(signal) -> tuple[float, ...]:
    """The physical values (as cantools decodes them with ``decode_choices=False``) of the signal's raw values that
    its DBC names not available (:data:`UNAVAILABLE_NAMES`): a frame with such a value carries no measurement of
    the signal."""
    choices = signal.choices or {}
    return tuple(raw * signal.scale + signal.offset for raw, name in choices.items()
                 if " ".join(str(name).lower().split()) in UNAVAILABLE_NAMES)


def _attr(obj, name):
    dbc = getattr(obj, "dbc", None)
    if dbc is None or name not in dbc.attributes:
        return None
    value = dbc.attributes[name].value
    return float(value) if value else None


def message_cycle_time(message) -> float | None:
    """The message's cycle time in seconds (cantools' ``cycle_time``, from ``GenMsgCycleTime``), or None."""
    ct = message.cycle_time or _attr(message, "GenMsgCycleTime")
    return float(ct) / 1000.0 if ct else None


def signal_timeout(message, signal_name: str, default_cycle: float = SAMPLE_PERIOD) -> float:
    """Staleness timeout of a signal, s: the DBC's ``GenSigTimeoutTime``, else 2.5 cycle times."""
    try:
        sig = message.get_signal_by_name(signal_name)
    except KeyError:
        sig = None
    t = _attr(sig, "GenSigTimeoutTime") if sig is not None else None
    if t:
        return t / 1000.0
    return 2.5 * (message_cycle_time(message) or default_cycle)


class LMNCodec:
    """Encode and check online_lmn's own messages.

    Parameters
    ----------
    db : cantools Database, optional
        Our DBC (default: the installed ``vehicle_dynamics.dbc``).
    frame_ids : mapping of message name to frame id, optional
        Remap frame ids (e.g. to avoid collisions on a car's bus); the CRC's data ID stays the DBC's id.
    """

    def __init__(self, db=None, frame_ids: dict | None = None):
        self.db = db if db is not None else load_dbc()
        self.messages = {}
        self.frame_id = {}
        self.data_id = {}
        frame_ids = dict(frame_ids or {})
        for name in INPUT_MESSAGES + OUTPUT_MESSAGES:
            try:
                msg = self.db.get_message_by_name(name)
            except KeyError as err:
                raise ConfigurationError(f"the DBC has no message {name!r} (is it online_lmn's own DBC?)") from err
            self.messages[name] = msg
            self.data_id[name] = msg.frame_id
            self.frame_id[name] = int(frame_ids.pop(name, msg.frame_id))
        if frame_ids:
            raise ConfigurationError(f"frame ids given for {sorted(frame_ids)}, which are not online_lmn's messages "
                                     f"({', '.join(INPUT_MESSAGES + OUTPUT_MESSAGES)})")
        wide = {name: f"0x{fid:X}" for name, fid in self.frame_id.items() if fid > MAX_STANDARD_ID}
        if wide:  # our messages are sent and read as standard frames, whose ids have 11 bits
            raise ConfigurationError(f"frame ids {wide}: online_lmn's messages are standard CAN frames, whose ids "
                                     f"are 11-bit (0 .. 0x7FF)")
        if len(set(self.frame_id.values())) != len(self.frame_id):
            raise ConfigurationError(f"frame ids collide: {self.frame_id}")
        self.by_frame_id = {fid: name for name, fid in self.frame_id.items()}
        self._counter = {name: 0 for name in self.messages}
        # the physical range of every signal, to clamp on encode (and report how often), and the value that says
        # a signal is not available (NaN goes out as it), where the DBC names one
        self._ranges = {name: {s.name: (s.minimum, s.maximum) for s in msg.signals}
                        for name, msg in self.messages.items()}
        self._unavailable = {name: {s.name: values[0] for s in msg.signals for values in (unavailable_values(s),)
                                    if values} for name, msg in self.messages.items()}
        self.clamped = 0

    def next_counter(self, name: str) -> int:
        c = self._counter[name]
        self._counter[name] = (c + 1) % COUNTER_MODULO
        return c

    def encode(self, name: str, values: dict, counter: int | None = None, timestamp: float = 0.0) -> can.Message:
        """A frame of message ``name`` with alive counter (next in sequence unless given) and CRC.

        Values outside the DBC range are clamped to it (counted in ``clamped``). NaN goes out as the signal's
        not-available value (``SNA``: :func:`unavailable_values`, the slips'); a signal that has none cannot be sent
        so (use the message's validity bits).
        """
        msg = self.messages[name]
        vals = {}
        ranges, unavailable = self._ranges[name], self._unavailable[name]
        for sig in msg.signals:
            if sig.name in ("COUNTER", "CRC"):
                continue
            v = float(values.get(sig.name, 0.0))
            if not math.isfinite(v):
                if not (v != v and sig.name in unavailable):
                    raise ValueError(f"{name}.{sig.name}: cannot encode {v}")
                vals[sig.name] = unavailable[sig.name]  # (outside the range: strict=False below lets it through)
                continue
            lo, hi = ranges[sig.name]
            if lo is not None and v < lo:
                v, self.clamped = lo, self.clamped + 1
            elif hi is not None and v > hi:
                v, self.clamped = hi, self.clamped + 1
            vals[sig.name] = v
        vals["COUNTER"] = self.next_counter(name) if counter is None else int(counter) % COUNTER_MODULO
        vals["CRC"] = 0
        data = bytearray(msg.encode(vals, scaling=True, strict=False))
        data[7] = e2e_crc(self.data_id[name], bytes(data))
        return can.Message(arbitration_id=self.frame_id[name], data=bytes(data), is_extended_id=False,
                           timestamp=timestamp)

    def decode(self, name: str, data: bytes) -> dict:
        return self.messages[name].decode(bytes(data), decode_choices=False)

    def crc_ok(self, name: str, data: bytes) -> bool:
        return len(data) == 8 and data[7] == e2e_crc(self.data_id[name], bytes(data))

    def in_range(self, name: str, signal: str, value: float) -> bool:
        """True when ``value`` fits the signal's DBC range (it would be sent as it is, not clamped)."""
        lo, hi = self._ranges[name][signal]
        return (lo is None or value >= lo) and (hi is None or value <= hi)

    def quantise(self, name: str, signal: str, value: float) -> float:
        """The value as it arrives after encoding and decoding (for comparisons within the DBC's resolution)."""
        sig = self.messages[name].get_signal_by_name(signal)
        lo, hi = sig.minimum, sig.maximum
        v = min(max(value, lo), hi) if lo is not None and hi is not None else value
        return round((v - sig.offset) / sig.scale) * sig.scale + sig.offset

    def resolution(self, name: str, signal: str) -> float:
        return float(self.messages[name].get_signal_by_name(signal).scale)
