"""The whole stack in one process: replay -> virtual CAN bus -> service -> estimate frames, against the Python
API's online run on the same data (used by ``online-lmn demo`` and the tests)."""

from __future__ import annotations

import threading
import uuid

import can
import numpy as np

from ..online import OnlineIdentifier
from .database import LMNCodec
from .encode import drive_frames, quantised_drive
from .service import IdentifierService
from .signal_map import load_signal_map

__all__ = ["bus_round_trip"]

_EST = {"vx": "VX_EST", "ay": "AY_EST", "yaw_rate": "YAW_RATE_EST"}


def bus_round_trip(ident, df, rate: float = 0.0, **online_kw) -> dict:
    """Replay ``df`` (encoded with our DBC) on a private virtual bus, serve it, read the published estimates back.

    Returns the number of cycles sent, estimate frames received, the adapter's statistics and, per output, the
    largest difference between the published estimate and ``OnlineIdentifier`` run on the same (quantised) data,
    beside half the DBC resolution of the estimate.
    """
    from replay import ReplayDaemon

    codec = LMNCodec()
    frames = list(drive_frames(df, codec))
    kw = {"interface": "virtual", "channel": f"lmn-{uuid.uuid4().hex}", "preserve_timestamps": True}
    with can.Bus(**kw) as tx, can.Bus(**kw) as rx, can.Bus(**kw) as mon:
        service = IdentifierService(OnlineIdentifier(ident, **online_kw), load_signal_map("identity"), codec.db,
                                    LMNCodec(), bus=rx)
        th = threading.Thread(target=service.serve, args=(rx,), kwargs={"max_ticks": len(df)}, daemon=True)
        th.start()
        replay = ReplayDaemon(frames, tx, rate=rate).run()
        th.join(timeout=120)
        est = []
        while (m := mon.recv(0.05)) is not None:
            if m.arbitration_id == codec.frame_id["LMN_ESTIMATE"]:
                est.append(codec.decode("LMN_ESTIMATE", m.data))
    ref = OnlineIdentifier(ident, **online_kw).run(quantised_drive(df, codec))
    diff = {}
    for o, sig in _EST.items():
        got = np.array([e[sig] if e[f"{sig}_VALID"] else np.nan for e in est])
        want = ref[o].to_numpy()[:len(got)]
        diff[o] = {"max_abs_diff": float(np.nanmax(np.abs(got - want))) if len(got) else float("nan"),
                   "half_resolution": codec.resolution("LMN_ESTIMATE", sig) / 2}
    return {"cycles_sent": len(df), "frames_sent": replay["frames_sent"], "estimates_received": len(est),
            "ticks_lost": len(df) - len(est), "diff": diff, "stats": service.stats()}
