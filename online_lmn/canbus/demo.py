"""The whole stack in one process: frames of a drive, paced as ``lmn-replay`` paces them -> virtual CAN bus ->
service -> estimate frames, against the Python API's online run on the same data (used by ``online-lmn demo`` and
the tests). online_lmn never imports ``replay``: the pacing both use is :mod:`online_lmn.canbus.pacing`."""

from __future__ import annotations

import threading
import uuid

import can
import numpy as np

from ..online import OnlineIdentifier
from .database import LMNCodec
from .encode import drive_frames, quantised_drive
from .pacing import paced
from .publish import EST_SIGNALS
from .service import IdentifierService
from .signal_map import load_signal_map

__all__ = ["bus_round_trip"]


def bus_round_trip(ident, df, rate: float = 0.0, **online_kw) -> dict:
    """Replay ``df`` (encoded with our DBC) on a private virtual bus, serve it, read the published frames back.

    Returns the number of cycles and frames sent, the decoded ``estimates`` and ``status`` frames (in order),
    estimate or status frames with a bad CRC, ticks lost, the service's statistics and, per output, the largest
    difference between the published estimate and ``OnlineIdentifier`` run on the same (quantised) data, beside
    half the DBC resolution of the estimate.
    """
    codec = LMNCodec()
    frames = list(drive_frames(df, codec))
    est_id, status_id = codec.frame_id["LMN_ESTIMATE"], codec.frame_id["LMN_STATUS"]
    kw = {"interface": "virtual", "channel": f"lmn-{uuid.uuid4().hex}", "preserve_timestamps": True}
    est, status, bad_crc = [], [], 0
    with can.Bus(**kw) as tx, can.Bus(**kw) as rx, can.Bus(**kw) as mon:
        service = IdentifierService(OnlineIdentifier(ident, **online_kw), load_signal_map("identity"), codec.db,
                                    LMNCodec(), bus=rx)
        th = threading.Thread(target=service.serve, args=(rx,), kwargs={"max_ticks": len(df)}, daemon=True)
        th.start()
        t0 = frames[0].timestamp if frames else 0.0
        sent = 0
        for _, frame in paced(((f.timestamp - t0, f) for f in frames), rate):  # as lmn-replay would
            tx.send(frame)
            sent += 1
        th.join(timeout=120)
        while (m := mon.recv(0.05)) is not None:
            name = "LMN_ESTIMATE" if m.arbitration_id == est_id else "LMN_STATUS" if m.arbitration_id == status_id \
                else None
            if name is None:
                continue
            if not codec.crc_ok(name, m.data):
                bad_crc += 1
            (est if name == "LMN_ESTIMATE" else status).append(codec.decode(name, m.data))
    ref = OnlineIdentifier(ident, **online_kw).run(quantised_drive(df, codec))
    diff = {}
    for o, sig in EST_SIGNALS.items():
        got = np.array([e[sig] if e[f"{sig}_VALID"] else np.nan for e in est])
        want = ref[o].to_numpy()[:len(got)]
        diff[o] = {"max_abs_diff": float(np.nanmax(np.abs(got - want))) if len(got) else float("nan"),
                   "half_resolution": codec.resolution("LMN_ESTIMATE", sig) / 2,
                   "same_validity": bool(np.array_equal(np.isnan(got), np.isnan(want)))}
    return {"cycles_sent": len(df), "frames_sent": sent, "estimates_received": len(est),
            "ticks_lost": len(df) - len(est), "bad_crc": bad_crc, "diff": diff, "stats": service.stats(),
            "estimates": est, "status": status, "reference": ref}
