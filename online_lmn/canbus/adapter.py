"""The python-can listener that turns decoded frames into 10 Hz ticks of our signals.

Two timings, chosen by the signal map:

``cycle`` (our own DBC)
    Every input message carries an alive counter; a tick is one 100 ms cycle: it is complete when the slip,
    steering and motion frames with the same counter value have arrived, and it is emitted then. An incomplete cycle
    is emitted (with what it has) when a newer cycle completes, when a frame two or more cycles newer arrives, or,
    on a silent bus, when its wall-clock deadline passes (:meth:`TickAdapter.flush`). Staleness counts cycles, not
    seconds, so a replay at any speed gives the same ticks, hence the same estimates, as one in real time (this
    matters on ``udp_multicast``, which stamps frames on receipt).
``resample`` (a car's DBC, frames at their own rates)
    Ticks follow the frames' timestamps on a 100 ms grid from the first relevant frame: tick k holds the frames in
    (t_k - 0.1 s, t_k], each signal reduced to one value by the map's ``reduce``: ``mean`` (default: averages the
    ~8 frames of an 83 Hz signal, which lowers their noise and is what a 10 Hz sampler with an anti-alias filter
    would see) or ``last`` (the latest frame, a plain sample-and-hold). A tick is emitted when the first frame
    after its end arrives.

A signal with no fresh value in a tick keeps its last value until its timeout (the DBC's ``GenSigTimeoutTime``,
else 2.5 cycle times of its message, else 250 ms); after that it is *stale*: NaN in the tick's sample, which the
online identifier treats as a missing input (estimates held, no update) or a missing measurement (virtual sensor).

Bad frames never raise: unknown ids are counted and dropped after one dictionary lookup; wrong length, undecodable
payloads, out-of-range values, a wrong counter step or CRC are counted by reason and logged at most once per second
per reason. ``frames == decoded + unknown + own + not_data + sum(rejected)`` holds at all times.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from dataclasses import dataclass

import can

from ..exceptions import ConfigurationError
from ..schema import SAMPLE_PERIOD
from .database import message_cycle_time, signal_timeout
from .e2e import COUNTER_MODULO, counter_check, e2e_crc
from .signal_map import SignalMap

__all__ = ["Tick", "TickAdapter", "REJECT_REASONS", "frame_report"]

logger = logging.getLogger(__name__)

REJECT_REASONS = ("length", "decode", "range", "counter", "duplicate", "crc")
TICK_PERIOD = SAMPLE_PERIOD


@dataclass(frozen=True)
class Tick:
    """One 10 Hz tick: our signals' values (NaN: stale, missing or marked invalid)."""

    index: int
    t: float  #: frame time of the tick: the cycle's first frame (cycle) or the grid point (resample)
    sample: dict
    stale: tuple
    complete: bool = True  #: cycle timing: all input frames of the cycle arrived
    counter: int | None = None  #: cycle timing: the alive counter of the cycle


def frame_report(stats: dict) -> dict:
    """An adapter's flat ``stats`` in the one layout ``serve`` and ``convert`` report: ``frames`` (counts,
    ``rejected`` by reason, ``rejected_total``, ``lost``, errors) and ``ticks``."""
    st = dict(stats)
    rejected = {r: st.pop(f"rejected_{r}") for r in REJECT_REASONS}
    frames = {k: st.pop(k) for k in ("frames", "decoded", "unknown", "own", "not_data")}
    frames.update(rejected=rejected, rejected_total=sum(rejected.values()), lost=st.pop("frames_lost"),
                  recv_errors=st.pop("recv_errors"), sink_errors=st.pop("sink_errors"),
                  internal_errors=st.pop("internal_errors"))
    return {"frames": frames, "ticks": st}


class _Handler:
    """Everything about one configured frame id, precompiled."""

    __slots__ = ("name", "message", "length", "sources", "slip", "checks", "e2e", "data_id", "decode")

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


class _Cycle:
    __slots__ = ("counter", "t", "wall", "frames")

    def __init__(self, counter, t, wall):
        self.counter, self.t, self.wall, self.frames = counter, t, wall, {}


class TickAdapter(can.Listener):
    """Decode configured frames with cantools and emit :class:`Tick` objects through ``on_tick``.

    Parameters
    ----------
    signal_map : SignalMap
    db : cantools Database
        The DBC the map reads.
    on_tick : callable(Tick)
        Called from the thread that delivers the frames (the notifier's), under the adapter's lock.
    codec : LMNCodec, optional
        Our own messages' codec: needed for ``cycle`` timing (alive counters and CRCs of our input messages) and
        to recognise our own output frames (``udp_multicast`` echoes a sender's frames back to it).
    log_interval : float
        Least seconds between two log lines about the same kind of rejected frame.
    """

    def __init__(self, signal_map: SignalMap, db, on_tick, codec=None, log_interval: float = 1.0,
                 wall_deadline: float = 0.25):
        signal_map.check_against(db)
        self.map = signal_map
        self.on_tick = on_tick
        self.codec = codec
        self.log_interval = log_interval
        self.wall_deadline = wall_deadline
        self._lock = threading.RLock()
        self.stats = {"frames": 0, "decoded": 0, "unknown": 0, "own": 0, "not_data": 0,
                      **{f"rejected_{r}": 0 for r in REJECT_REASONS},
                      "frames_lost": 0, "recv_errors": 0, "sink_errors": 0, "internal_errors": 0, "ticks": 0,
                      "incomplete_cycles": 0, "stale_signals": 0}
        self._last_log: dict[str, float] = {}
        self._since_log: dict[str, int] = {}
        self._stopped = False
        self.cycle_timing = signal_map.timing == "cycle"
        if self.cycle_timing and codec is None:
            raise ConfigurationError("cycle timing needs online_lmn's own DBC codec (alive counters and CRCs)")

        remap = dict(signal_map.frame_ids)
        self._handlers: dict[int, _Handler] = {}
        self._signals: list[str] = sorted(signal_map.provides)
        self._timeout: dict[str, float] = {}
        self._cycle_time: dict[str, float] = {}
        for msg_name in sorted(signal_map.messages):
            msg = db.get_message_by_name(msg_name)
            ours = codec is not None and msg_name in codec.messages
            fid = codec.frame_id[msg_name] if ours else int(remap.get(msg_name, msg.frame_id))
            sources = [s for s in signal_map.sources.values() if s.message == msg_name]
            slip = signal_map.slip if signal_map.slip is not None and signal_map.slip.message == msg_name else None
            e2e = ours and any(s.name == "CRC" for s in msg.signals)
            self._handlers[fid] = _Handler(msg_name, msg, sources, slip, e2e,
                                           codec.data_id[msg_name] if ours else None, signal_map.check_ranges)
            for s in sources:
                self._timeout[s.name] = signal_timeout(msg, s.signals[0], TICK_PERIOD)
                self._cycle_time[s.name] = message_cycle_time(msg) or TICK_PERIOD
            if slip is not None:
                for name in ("slip_fl", "slip_fr"):
                    self._timeout[name] = signal_timeout(msg, slip.fl, TICK_PERIOD)
                    self._cycle_time[name] = message_cycle_time(msg) or TICK_PERIOD
        if self.cycle_timing:  # a cycle is the frames sharing an alive counter: without counters there are none
            bare = sorted(h.name for h in self._handlers.values() if not h.e2e)
            if bare:
                raise ConfigurationError(
                    f"{signal_map.path or signal_map.name}: [bus] timing = \"cycle\" needs alive counters, but "
                    f"message(s) {bare} have none (a car's DBC): use timing = \"resample\"")
        self._own_ids = frozenset(codec.frame_id[n] for n in ("LMN_ESTIMATE", "LMN_STATUS")) if codec else frozenset()
        self._own_ids -= set(self._handlers)
        self._required = frozenset(h.name for h in self._handlers.values())

        self.reset_timing()

    def reset_timing(self) -> None:
        """Forget pending cycles, the resampling grid and the last values (e.g. before a new drive)."""
        with self._lock:
            self._last_counter: dict[str, int | None] = {h.name: None for h in self._handlers.values()}
            self._pending: dict[int, _Cycle] = {}
            self._value = {s: math.nan for s in self._signals}
            self._value_tick = {s: -(10 ** 9) for s in self._signals}
            self._value_time = {s: -math.inf for s in self._signals}
            self._acc = {s: [0.0, 0, math.nan] for s in self._signals}
            self._t_next = None
            self._tick_index = 0

    # ------------------------------------------------------------------ python-can Listener
    def on_message_received(self, msg: can.Message) -> None:
        if self._stopped:  # python-can's Listener contract: no new messages after stop()
            return
        try:
            with self._lock:
                self._receive(msg)
        except Exception as exc:  # never let a frame take the notifier thread down
            self.stats["internal_errors"] += 1
            self._report("internal", f"{type(exc).__name__}: {exc}")

    def on_error(self, exc: Exception) -> None:
        """Errors of ``bus.recv`` itself (e.g. a malformed ``udp_multicast`` datagram): counted, logged, survived."""
        self.stats["recv_errors"] += 1
        self._report("recv_error", f"{type(exc).__name__}: {exc}")

    def stop(self) -> None:
        """Stop handling frames (idempotent)."""
        self._stopped = True

    def exclusive(self):
        """``with adapter.exclusive(): ...``: no frame is handled and no tick delivered meanwhile (e.g. while the
        tick sink's state is saved from another thread)."""
        return self._lock

    # ------------------------------------------------------------------ the frame path
    def _receive(self, msg: can.Message) -> None:
        st = self.stats
        st["frames"] += 1
        fid = msg.arbitration_id
        h = self._handlers.get(fid)
        if h is None or msg.is_extended_id:
            if fid in self._own_ids:
                st["own"] += 1
            else:
                st["unknown"] += 1
            return
        if msg.is_error_frame or msg.is_remote_frame:
            st["not_data"] += 1
            return
        data = msg.data
        if len(data) != h.length:
            return self._reject("length", f"{h.name} (0x{fid:X}): {len(data)} bytes, the DBC says {h.length}")
        # integrity first (a corrupt frame's counter and values mean nothing), then sequence, then content
        if h.e2e and data[7] != e2e_crc(h.data_id, data):
            return self._reject("crc", f"{h.name} (0x{fid:X}): CRC 0x{data[7]:02X} wrong")
        try:
            decoded = h.decode(data, decode_choices=False)
        except Exception as exc:  # cantools raises several types on bad payloads
            return self._reject("decode", f"{h.name} (0x{fid:X}): {exc}")
        counter = None
        if h.e2e:
            counter = int(decoded["COUNTER"])
            previous = self._last_counter[h.name]
            status, lost = counter_check(previous, counter, self.map.max_delta_counter)
            if status == "repeated":  # a duplicate: not new data (the sequence stays where it was)
                return self._reject("duplicate", f"{h.name} (0x{fid:X}): counter {counter} repeated")
            self._last_counter[h.name] = counter
            st["frames_lost"] += lost
            if status == "wrong_sequence":
                return self._reject("counter", f"{h.name} (0x{fid:X}): counter {previous} -> {counter}, beyond "
                                               f"the tolerated step {self.map.max_delta_counter}")
        for name, lo, hi in h.checks:
            v = decoded[name]
            if not lo <= v <= hi:
                return self._reject("range", f"{h.name}.{name} = {v} outside [{lo:g}, {hi:g}]")
        values = {}
        for src in h.sources:
            v = src.value(decoded)
            if not src.lo <= v <= src.hi and not math.isnan(v):  # NaN: marked invalid by its validity bit
                return self._reject("range", f"{h.name}: {src.name} = {v:g} outside [{src.lo:g}, {src.hi:g}]")
            values[src.name] = v
        if h.slip is not None:
            fl, fr = h.slip.values(decoded)
            for name, v in (("slip_fl", fl), ("slip_fr", fr)):
                if not h.slip.lo <= v <= h.slip.hi:
                    return self._reject("range", f"{h.name}: {name} = {v:g} outside [{h.slip.lo:g}, {h.slip.hi:g}]")
                values[name] = v
        st["decoded"] += 1
        if self.cycle_timing:
            self._on_cycle_frame(h, values, counter, msg.timestamp)
        else:
            self._on_resampled_frame(values, msg.timestamp)

    def _reject(self, reason: str, detail: str) -> None:
        self.stats[f"rejected_{reason}"] += 1
        self._report(reason, detail)

    def _report(self, reason: str, detail: str) -> None:
        """Rate-limited log line: at most one per ``log_interval`` per reason, with the count since the last."""
        now = time.monotonic()
        self._since_log[reason] = self._since_log.get(reason, 0) + 1
        if now - self._last_log.get(reason, -math.inf) >= self.log_interval:
            n = self._since_log[reason]
            logger.warning("rejected frame (%s): %s%s", reason, detail, f" (+{n - 1} more)" if n > 1 else "")
            self._last_log[reason] = now
            self._since_log[reason] = 0

    # ------------------------------------------------------------------ cycle timing
    def _on_cycle_frame(self, h: _Handler, values: dict, counter: int, t: float) -> None:
        cyc = self._pending.get(counter)
        if cyc is not None and h.name in cyc.frames:  # that counter value's cycle is 16 cycles old: close it
            self._emit_pending_up_to(cyc)
            cyc = None
        if cyc is None:
            # frames two or more cycles newer close the cycles they overtake
            for c in list(self._pending):
                if (counter - c) % COUNTER_MODULO >= 2:
                    self._emit_cycle(self._pending.pop(c), complete=False)
            cyc = self._pending[counter] = _Cycle(counter, t, time.monotonic())
        cyc.frames[h.name] = values
        if len(cyc.frames) == len(self._required):
            self._emit_pending_up_to(cyc)

    def _emit_pending_up_to(self, cyc: _Cycle) -> None:
        """Emit every pending cycle older than ``cyc`` (incomplete), then ``cyc`` itself."""
        for c in list(self._pending):
            other = self._pending.pop(c)
            self._emit_cycle(other, complete=len(other.frames) == len(self._required))
            if other is cyc:
                break

    def _emit_cycle(self, cyc: _Cycle, complete: bool) -> None:
        k = self._tick_index
        fresh = {}
        for values in cyc.frames.values():
            fresh.update(values)
        sample, stale = {}, []
        for s in self._signals:
            if s in fresh:
                self._value[s] = fresh[s]
                self._value_tick[s] = k
                sample[s] = fresh[s]
            elif (k - self._value_tick[s]) * self._cycle_time[s] <= self._timeout[s] + 1e-9:
                sample[s] = self._value[s]  # held within the timeout
            else:
                sample[s] = math.nan
                stale.append(s)
        if not complete:
            self.stats["incomplete_cycles"] += 1
        self._deliver(Tick(k, cyc.t, sample, tuple(stale), complete, cyc.counter))

    def flush(self, now: float | None = None) -> int:
        """Emit pending cycles whose wall-clock deadline has passed (call periodically on a live bus); returns
        how many ticks were emitted."""
        if not self.cycle_timing:
            return 0
        now = time.monotonic() if now is None else now
        n = 0
        with self._lock:
            for c in list(self._pending):
                cyc = self._pending[c]
                if now - cyc.wall >= self.wall_deadline:
                    self._emit_pending_up_to(cyc)
                    n += 1
        return n

    # ------------------------------------------------------------------ resample timing
    def _on_resampled_frame(self, values: dict, t: float) -> None:
        if self._t_next is None:
            self._t_next = t + TICK_PERIOD
        elif t > self._t_next + 60.0:  # a long pause in the log: start a new grid rather than 600 stale ticks
            self._emit_grid_tick(self._t_next)
            self._t_next = t + TICK_PERIOD
        while t > self._t_next:
            self._emit_grid_tick(self._t_next)
            self._t_next += TICK_PERIOD
        for name, v in values.items():
            self._accumulate(name, v, t)

    def _accumulate(self, name: str, v: float, t: float) -> None:
        if not math.isfinite(v):
            return
        acc = self._acc[name]
        acc[0] += v
        acc[1] += 1
        acc[2] = v
        self._value_time[name] = t

    def _emit_grid_tick(self, t: float) -> None:
        k = self._tick_index
        sample, stale = {}, []
        mean = self.map.reduce == "mean"
        for s in self._signals:
            acc = self._acc[s]
            if acc[1]:
                v = acc[0] / acc[1] if mean else acc[2]
                self._value[s] = v
                acc[0], acc[1] = 0.0, 0
                sample[s] = v
            elif t - self._value_time[s] <= self._timeout[s] + 1e-9:
                sample[s] = self._value[s]
            else:
                sample[s] = math.nan
                stale.append(s)
        self._deliver(Tick(k, t, sample, tuple(stale)))

    def finish(self) -> None:
        """End of a recording: emit what is still pending (the last cycle, or the last partial grid interval)."""
        with self._lock:
            if self.cycle_timing:
                if self._pending:
                    self._emit_pending_up_to(list(self._pending.values())[-1])
            elif self._t_next is not None and any(a[1] for a in self._acc.values()):
                self._emit_grid_tick(self._t_next)
                self._t_next += TICK_PERIOD

    def _deliver(self, tick: Tick) -> None:
        self._tick_index += 1
        self.stats["ticks"] += 1
        self.stats["stale_signals"] += len(tick.stale)
        try:
            self.on_tick(tick)
        except Exception as exc:  # the sink's failure (estimate, publish, record): not a frame's; counted apart
            self.stats["sink_errors"] += 1
            now = time.monotonic()
            if now - self._last_log.get("sink", -math.inf) >= self.log_interval:
                logger.error("tick %d: the tick sink failed: %s: %s", tick.index, type(exc).__name__, exc,
                             exc_info=logger.isEnabledFor(logging.DEBUG))
                self._last_log["sink"] = now

    @property
    def frame_ids(self) -> set[int]:
        return set(self._handlers)

    def handler_names(self) -> dict[int, str]:
        return {fid: h.name for fid, h in self._handlers.items()}
