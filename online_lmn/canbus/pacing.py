"""Replay timing: a stream of ``(time, frame)`` paced to ``rate`` times real time by python-can's ``MessageSync``.

``MessageSync`` sleeps towards absolute targets measured from the start, so lateness does not accumulate over long
replays; ``rate=0`` yields as fast as the consumer takes the frames. The frames themselves are passed through
unchanged (a receiver that keeps the sender's timestamps sees the recorded times whatever the rate). Used by the
replay daemon (``replay/``) and the in-process bus round trip of the demo and the tests.
"""

from __future__ import annotations

import collections

import can

__all__ = ["paced"]


def paced(timeline, rate: float):
    """Yield ``(target_time, frame)`` for ``timeline``, an iterable of ``(time from the start, frame)``, sleeping
    so that frame k is yielded at ``time_k / rate`` after the first (no sleeping with ``rate=0``)."""
    if rate == 0:
        yield from timeline
        return
    originals = collections.deque()

    def scaled():
        for ts, f in timeline:
            originals.append(f)
            yield can.Message(timestamp=ts / rate, arbitration_id=f.arbitration_id)
    for m in can.MessageSync(scaled(), timestamps=True, skip=3600.0):
        yield m.timestamp, originals.popleft()
