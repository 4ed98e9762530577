"""Frames to our signals' values: every configured frame id precompiled once, each frame checked and decoded.

:meth:`FrameDecoder.decode` returns one of

- ``"unknown"``, ``"own"`` (our own estimate / status frames, which ``udp_multicast`` echoes back), ``"not_data"``
  (error and remote frames): ignored, counted by the caller;
- :class:`Rejected`: the reason (:data:`REJECT_REASONS`) and a line for the log;
- a tuple ``(message, values, counter, lost)``: the message's values in our units (:data:`DECODED` names the
  fields; a plain tuple because one is made per frame on the notifier's thread, where an object costs 10 % of the
  adapter's rate).

Checks, in this order (a corrupt frame's counter and values mean nothing): length; CRC (our E2E messages); decoding;
the alive counter (AUTOSAR E2E profile 1, :func:`~online_lmn.canbus.e2e.counter_check`); the DBC's ranges; the
map's plausible ranges. A signal sent as its DBC's not-available value (``SNA``:
:func:`~online_lmn.canbus.database.unavailable_values`) is NaN, no measurement, in a frame that is otherwise good
(the other signals in it are). The only state is each E2E message's last counter, and for slips taken against the
measured speed (a map's ``reference = "vx"``, an all-wheel-drive car's) the newest vx and its frame's time. No I/O,
no logging, no locks.
"""

from __future__ import annotations

import math

from .database import message_cycle_time, signal_timeout, unavailable_values
from .e2e import counter_check, e2e_crc

__all__ = ["FrameDecoder", "Rejected", "REJECT_REASONS", "IGNORED", "DECODED"]

REJECT_REASONS = ("length", "decode", "range", "counter", "duplicate", "crc")
IGNORED = ("unknown", "own", "not_data")


class Rejected:
    """A frame refused: ``reason`` (one of :data:`REJECT_REASONS`), a ``detail`` line for the log, and ``lost``,
    the frames missing before it (a counter jump beyond the tolerated step)."""

    __slots__ = ("reason", "detail", "lost")

    def __init__(self, reason: str, detail: str, lost: int = 0):
        self.reason, self.detail, self.lost = reason, detail, lost


DECODED = ("message", "values", "counter", "lost")
"""The fields of a decoded frame's tuple: the message's name; our signal -> value in our units (NaN: marked invalid
by its validity bit, or sent as not available); the alive counter (E2E messages, else None); the frames missing
before it within the tolerated counter step."""


class _Handler:
    """Everything about one configured frame id, precompiled."""

    __slots__ = ("name", "message", "length", "sources", "slip", "checks", "unavailable", "e2e", "data_id", "decode")

    def __init__(self, name, message, sources, slip, e2e, data_id, check_ranges=True):
        self.name = name
        self.message = message
        self.length = message.length
        self.sources = sources
        self.slip = slip
        self.e2e = e2e
        self.data_id = data_id
        used = set()
        for s in sources:
            used |= set(s.signals)
        if slip is not None:
            used |= {slip.fl, slip.fr, slip.rl, slip.rr}
        # the signals read that the DBC gives a not-available value, and those values (decoded: NaN)
        self.unavailable = [(sig.name, values) for sig in message.signals if sig.name in used
                            for values in (unavailable_values(sig),) if values]
        self.checks = []
        for sig in message.signals if check_ranges else ():
            if sig.name not in used:
                continue
            lo, hi = sig.minimum, sig.maximum
            if lo is None or hi is None or (lo == 0 and hi == 0) or lo >= hi:
                continue  # no usable range in the DBC
            tol = abs(sig.scale) / 2
            self.checks.append((sig.name, lo - tol, hi + tol))
        self.decode = message.decode


class FrameDecoder:
    """The frames a signal map reads from a DBC (see the module docstring).

    Parameters
    ----------
    signal_map : SignalMap
    db : cantools Database
        The DBC the map reads (checked against the map: every message and signal must exist).
    codec : LMNCodec, optional
        Our own messages' codec: their frame ids, data IDs and E2E protection, and our output frames' ids.
    tick_period : float
        The fallback of a signal's timeout and cycle time when the DBC gives none.
    """

    def __init__(self, signal_map, db, codec=None, tick_period: float = 0.1):
        signal_map.check_against(db)
        self.max_delta_counter = signal_map.max_delta_counter
        self._slips_on_vx = signal_map.slip is not None and signal_map.slip.reference == "vx"
        remap = dict(signal_map.frame_ids)
        self.handlers: dict[int, _Handler] = {}
        self.timeout: dict[str, float] = {}  #: our signal -> seconds without a fresh value before it is stale
        self.cycle_time: dict[str, float] = {}  #: our signal -> its message's cycle time
        for msg_name in sorted(signal_map.messages):
            msg = db.get_message_by_name(msg_name)
            ours = codec is not None and msg_name in codec.messages
            fid = codec.frame_id[msg_name] if ours else int(remap.get(msg_name, msg.frame_id))
            sources = [s for s in signal_map.sources.values() if s.message == msg_name]
            slip = signal_map.slip if signal_map.slip is not None and signal_map.slip.message == msg_name else None
            e2e = ours and any(s.name == "CRC" for s in msg.signals)
            self.handlers[fid] = _Handler(msg_name, msg, sources, slip, e2e,
                                          codec.data_id[msg_name] if ours else None, signal_map.check_ranges)
            cycle = message_cycle_time(msg) or tick_period
            for s in sources:
                self.timeout[s.name] = signal_timeout(msg, s.signals[0], tick_period)
                self.cycle_time[s.name] = cycle
            if slip is not None:
                for name in slip.provides:
                    self.timeout[name] = signal_timeout(msg, slip.fl, tick_period)
                    self.cycle_time[name] = cycle
        own = {codec.frame_id[n]: (n, codec.data_id[n]) for n in ("LMN_ESTIMATE", "LMN_STATUS")} if codec else {}
        self._own = {fid: name_and_id for fid, name_and_id in own.items() if fid not in self.handlers}
        self.own_ids = frozenset(self._own)
        self.messages = frozenset(h.name for h in self.handlers.values())
        self.without_counters = sorted(h.name for h in self.handlers.values() if not h.e2e)
        self.reset()

    def ours(self, msg) -> bool:
        """Whether a standard frame on one of our output ids (:attr:`own_ids`) is one of ours, as ``udp_multicast``
        echoes them back: 8 bytes whose E2E CRC checks. Another node sending on the id fails that (but
        for one frame in 256 of random payloads): the ids collide on this bus."""
        data = msg.data
        return len(data) == 8 and data[7] == e2e_crc(self._own[msg.arbitration_id][1], data)

    def own_message(self, frame_id: int) -> str:
        """The name of our output message on ``frame_id`` (one of :attr:`own_ids`)."""
        return self._own[frame_id][0]

    def reset(self) -> None:
        """Forget the last alive counters and the slips' reference speed (a new drive)."""
        self._last_counter: dict[str, int | None] = {h.name: None for h in self.handlers.values()}
        self._vx = (math.nan, -math.inf)  # the newest measured vx and its frame's time (reference = "vx")

    def decode(self, msg):
        """``"unknown"`` / ``"own"`` / ``"not_data"``, a :class:`Rejected` or ``(message, values, counter, lost)``."""
        fid = msg.arbitration_id
        h = self.handlers.get(fid)
        if h is None or msg.is_extended_id:
            return "own" if fid in self.own_ids else "unknown"
        if msg.is_error_frame or msg.is_remote_frame:
            return "not_data"
        data = msg.data
        if len(data) != h.length:
            return Rejected("length", f"{h.name} (0x{fid:X}): {len(data)} bytes, the DBC says {h.length}")
        if h.e2e and data[7] != e2e_crc(h.data_id, data):
            return Rejected("crc", f"{h.name} (0x{fid:X}): CRC 0x{data[7]:02X} wrong")
        try:
            decoded = h.decode(data, decode_choices=False)
        except Exception as exc:  # cantools raises several types on bad payloads
            return Rejected("decode", f"{h.name} (0x{fid:X}): {exc}")
        counter, lost = None, 0
        if h.e2e:
            counter = int(decoded["COUNTER"])
            previous = self._last_counter[h.name]
            status, lost = counter_check(previous, counter, self.max_delta_counter)
            if status == "repeated":  # a duplicate: not new data (the sequence stays where it was)
                return Rejected("duplicate", f"{h.name} (0x{fid:X}): counter {counter} repeated")
            self._last_counter[h.name] = counter
            if status == "wrong_sequence":
                return Rejected("counter", f"{h.name} (0x{fid:X}): counter {previous} -> {counter}, beyond the "
                                           f"tolerated step {self.max_delta_counter}", lost)
        for name, values in h.unavailable:
            if decoded[name] in values:
                decoded[name] = math.nan
        for name, lo, hi in h.checks:
            v = decoded[name]
            if not lo <= v <= hi and v == v:  # (NaN: not available)
                return Rejected("range", f"{h.name}.{name} = {v} outside [{lo:g}, {hi:g}]", lost)
        values = {}
        for src in h.sources:
            v = src.value(decoded)
            if not src.lo <= v <= src.hi and not math.isnan(v):  # NaN: marked invalid by its validity bit
                return Rejected("range", f"{h.name}: {src.name} = {v:g} outside [{src.lo:g}, {src.hi:g}]", lost)
            values[src.name] = v
        if self._slips_on_vx and "vx" in values:  # (only a map that takes the slips against vx keeps it)
            self._vx = (values["vx"], float(msg.timestamp))
        if h.slip is not None:
            vx = math.nan
            if h.slip.reference == "vx":  # the newest vx, if its frame is no older than the signal's timeout
                v, t = self._vx
                vx = v if abs(float(msg.timestamp) - t) <= self.timeout["vx"] else math.nan
            for name, v in h.slip.values(decoded, vx).items():
                if not h.slip.lo <= v <= h.slip.hi and v == v:  # (NaN: a wheel speed not available)
                    return Rejected("range", f"{h.name}: {name} = {v:g} outside [{h.slip.lo:g}, {h.slip.hi:g}]",
                                    lost)
                values[name] = v
        return h.name, values, counter, lost
