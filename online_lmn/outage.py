"""Virtual sensors over sensor outages of a given length.

A virtual-sensor run (``predict(df, mode="virtual-sensor")``) blanks an output's sensor once, after the first rows,
and lets the model stand in for it over the rest of the drive: its error is that of an outage as long as the drive.
A sensor that drops out in the car comes back, and how far the estimate has wandered by then is what the outage's
length decides, most for vx, whose free run integrates the slips. With ``outage=seconds`` the drive is cut instead
into consecutive outages of that length: each starts from the measured rows before it (the model's initial
conditions, or a single-track model's warm-up), runs the output's virtual sensor for ``seconds`` with the other
outputs measured, and its sensor returns at the next outage's start. The rows after the first outage's start are
all estimated, each by the outage it falls in; a last outage shorter than the others ends with the drive.

An adapting model meets each outage as it stands at its start: the single-track filter and the online learner
(:func:`online_lmn.studies.online_outages`) run with every sensor, and a copy of each runs each outage and is
dropped.

Scored so, the error is the mean over many starts of what an outage of that length costs, the figure to compare
with how long a sensor may be out in the car (the fit's hold-out is scored the same way, over
:data:`online_lmn.identifier.HOLDOUT_WINDOW` rows). Nothing here does I/O.
"""

from __future__ import annotations

import math

from .exceptions import ConfigurationError
from .schema import SAMPLE_PERIOD

__all__ = ["outage_rows", "outage_windows"]


def outage_rows(seconds, mode: str = "virtual-sensor") -> int:
    """The rows of an outage of ``seconds`` at 10 Hz (at least one sample), asked for a run in ``mode``, which must be
    a virtual sensor's (a ConfigurationError otherwise)."""
    if mode != "virtual-sensor":
        raise ConfigurationError(f"outage is a virtual sensor's: it applies with mode 'virtual-sensor', not {mode!r}")
    if isinstance(seconds, bool) or not isinstance(seconds, (int, float)) or not math.isfinite(seconds):
        raise ConfigurationError(f"outage must be a duration in seconds, got {seconds!r}")
    rows = int(round(seconds / SAMPLE_PERIOD))
    if rows < 1:
        raise ConfigurationError(f"outage must be at least one sample ({SAMPLE_PERIOD:g} s), got {seconds!r} s")
    return rows


def outage_windows(n: int, first: int, rows: int) -> list[tuple[int, int]]:
    """Rows ``[first, n)`` as consecutive outages ``(start, stop)`` of ``rows`` rows, the last one possibly shorter."""
    return [(start, min(start + rows, n)) for start in range(first, n, rows)]
