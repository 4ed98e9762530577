"""What an online estimate is: its mode, its flags, and the estimate record itself.

Modes (:data:`ESTIMATE_MODES`, one table for the Python API and the bus): the name the API returns, the code
``LMN_STATUS.MODE_*`` carries on the bus, and what it means.

============== ==== ========================================================================================
API name       code meaning
============== ==== ========================================================================================
one-step       0    every regressor is measured: the network's one-step estimate
virtual-sensor 1    this output's measurement is missing: the network runs on its own past estimates
held           2    an input regressor is missing or invalid: the last estimate is held ("frozen" on the bus)
warmup         3    the lag history is not full yet: no estimate ("unavailable" on the bus)
============== ==== ========================================================================================
"""

from __future__ import annotations

import enum
from typing import NamedTuple

__all__ = ["Flags", "OutputEstimate", "ESTIMATE_MODES", "MODE_CODES", "VALID_MODES", "mode_and_flags", "WARMUP_FLAGS"]

ESTIMATE_MODES = ("one-step", "virtual-sensor", "held", "warmup")
MODE_CODES = {m: i for i, m in enumerate(ESTIMATE_MODES)}
VALID_MODES = ("one-step", "virtual-sensor")


class Flags(enum.IntFlag):
    """Why an estimate is what it is (bit mask)."""

    NONE = 0
    WARMUP = 1  #: the lag history is not full yet: no estimate
    INPUT_INVALID = 2  #: an input regressor was NaN, inf or missing: the last estimate is held
    OUTPUT_MISSING = 4  #: this tick's measured output is missing or not finite: no update
    VIRTUAL = 8  #: an output regressor is the model's own estimate (virtual sensor)
    EXTRAPOLATION = 16  #: a regressor lies outside the training range by more than the margin
    NOT_UPDATED = 32  #: the network was not updated this tick
    REJECTED = 64  #: an update gave a non-finite result and was discarded (never expected)
    NOT_EXCITED = 128  #: the network's inputs have not varied enough recently to learn from (no update)
    IMPLAUSIBLE = 256  #: the estimate left its plausibility envelope: saturated to it and not valid
    PROJECTED = 512  #: an update would have made a leaf's autoregressive part unstable: projected back
    RESET = 1024  #: a change of the car or road was detected: the network's covariances were reset before learning


class OutputEstimate(NamedTuple):
    """One output's estimate for one tick."""

    value: float  #: NaN only while warming up (or held before any estimate existed); else inside the envelope
    mode: str  #: one of :data:`ESTIMATE_MODES`
    flags: int  #: bit mask of :class:`Flags`
    innovation: float  #: measured - estimate (NaN without a measurement)

    @property
    def valid(self) -> bool:
        """True when the estimate comes from a full, real-valued history (one-step or virtual sensor) and lies in
        the plausibility envelope: what may be published as valid."""
        return self.mode in VALID_MODES and not self.flags & Flags.IMPLAUSIBLE

    @property
    def flag_set(self) -> Flags:
        return Flags(self.flags)


_BIT = {f.name: int(f) for f in Flags}  # plain ints: IntFlag arithmetic is slow enough to show in a tick


def mode_and_flags(held: bool, missing: bool, virtual: bool, extrapolating: bool, updated: bool, rejected: bool,
                   excited: bool, implausible: bool, projected: bool, reset: bool = False, /) -> tuple[str, int]:
    """The mode and the flags of one output's estimate after warm-up, from what its tick found (positional: it
    runs three times a tick). Held beats virtual sensor beats one-step."""
    b = _BIT
    return ("held" if held else "virtual-sensor" if virtual or missing else "one-step",
            (b["INPUT_INVALID"] if held else 0) | (b["OUTPUT_MISSING"] if missing else 0)
            | (b["VIRTUAL"] if virtual else 0) | (b["EXTRAPOLATION"] if extrapolating else 0)
            | (0 if updated else b["NOT_UPDATED"]) | (b["REJECTED"] if rejected else 0)
            | (0 if excited else b["NOT_EXCITED"]) | (b["IMPLAUSIBLE"] if implausible else 0)
            | (b["PROJECTED"] if projected else 0) | (b["RESET"] if reset else 0))


WARMUP_FLAGS = _BIT["WARMUP"] | _BIT["NOT_UPDATED"]
"""The flags of a warm-up estimate (with ``Flags.OUTPUT_MISSING`` when its measurement is missing too)."""
