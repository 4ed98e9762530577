"""The payloads of our output frames, from a tick's estimates and the service's health: pure functions, no bus.

``LMN_ESTIMATE``: each output's estimate and a validity bit, set only when the estimate is valid (plausible, from a
full history; :attr:`~online_lmn.flags.OutputEstimate.valid`) *and* the frame can carry it unclamped (the DBC's
range). ``LMN_STATUS``: each output's mode (:data:`~online_lmn.flags.MODE_CODES`), how many leaves were updated
since the last tick, the largest normalised innovation, rejected frames by reason and the stale signals, each
saturated to its signal's width, and whether a change alarm holds (:mod:`online_lmn.change`).
"""

from __future__ import annotations

import math

from ..flags import MODE_CODES
from ..schema import INPUTS, OUTPUTS

__all__ = ["EST_SIGNALS", "MODE_SIGNALS", "estimate_signals", "status_signals"]

EST_SIGNALS = {"vx": "VX_EST", "ay": "AY_EST", "yaw_rate": "YAW_RATE_EST"}  #: our output -> LMN_ESTIMATE signal
MODE_SIGNALS = {"vx": "MODE_VX", "ay": "MODE_AY", "yaw_rate": "MODE_YAW_RATE"}  #: our output -> LMN_STATUS signal


def estimate_signals(est: dict, codec) -> dict:
    """``LMN_ESTIMATE``'s signals from ``output -> OutputEstimate``."""
    values = {}
    for o, sig in EST_SIGNALS.items():
        v = est[o].value if o in est else math.nan
        ok = math.isfinite(v)
        values[sig] = v if ok else 0.0
        values[f"{sig}_VALID"] = 1 if ok and est[o].valid and codec.in_range("LMN_ESTIMATE", sig, v) else 0
    return values


def status_signals(est: dict, stale, frame_stats: dict, active_leaves: int, sigma: dict,
                   change_alarm: bool = False) -> dict:
    """``LMN_STATUS``'s signals: ``stale`` the tick's stale signals, ``frame_stats`` the adapter's counts,
    ``active_leaves`` the leaves updated at this tick, ``sigma`` each output's noise std (innovation scale),
    ``change_alarm`` whether any network's change alarm holds after the tick."""
    st = frame_stats
    innov = [abs(e.innovation) / sigma[o] for o, e in est.items() if math.isfinite(e.innovation) and sigma[o] > 0]
    return {**{MODE_SIGNALS[o]: MODE_CODES[e.mode] for o, e in est.items()},
            "ACTIVE_LEAVES": min(active_leaves, 63),
            "INNOVATION_MAX": min(max(innov, default=0.0), 25.5),
            "REJ_CRC_COUNTER": min(st["rejected_crc"] + st["rejected_counter"] + st["rejected_duplicate"], 255),
            "REJ_LENGTH": min(st["rejected_length"] + st["rejected_decode"], 255),
            "REJ_RANGE": min(st["rejected_range"], 255),
            "STALE_INPUTS": min(sum(1 for s in stale if s in INPUTS), 7),
            "STALE_OUTPUTS": min(sum(1 for s in stale if s in OUTPUTS), 7),
            "CHANGE_ALARM": 1 if change_alarm else 0}
