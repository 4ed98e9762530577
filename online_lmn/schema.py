"""The drive schema: a table sampled at 10 Hz, and its validation.

Columns (SI units, ISO 8855 axes: x forward, y left, z up):

========== ======= ==========================================================
``t``      s       time stamp, strictly increasing, uniform period
``slip_fl`` ratio  longitudinal slip of the front-left wheel
``slip_fr`` ratio  longitudinal slip of the front-right wheel
``steer``  rad     road-wheel steering angle, positive to the left
``vx``     m/s     longitudinal velocity
``ay``     m/s^2   lateral acceleration, positive to the left
``yaw_rate`` rad/s yaw rate, positive counter-clockwise seen from above
========== ======= ==========================================================

Optional: ``slip_rl``, ``slip_rr``. Other columns are kept and ignored.
"""

from __future__ import annotations

import math
import warnings

import numpy as np
import pandas as pd

from .exceptions import ConfigurationError, ConstantSignalWarning, DataValidationError, DriveAxleWarning

__all__ = ["INPUTS", "OUTPUTS", "REQUIRED", "OPTIONAL", "UNITS", "SAMPLE_PERIOD", "validate_drive", "PLAUSIBLE",
           "read_drive_csv", "write_drive_csv", "warn_if_constant", "warn_if_other_axle", "driven_axle",
           "kinematic_mixup", "KinematicCheck", "KINEMATIC_SLOPE", "KINEMATIC_ROWS", "KINEMATIC_WHEELBASE",
           "KINEMATIC_SLIP_ROWS", "KINEMATIC_SLIP_STIFFNESS", "PairSums"]

INPUTS = ("slip_fl", "slip_fr", "steer")
OUTPUTS = ("vx", "ay", "yaw_rate")
REQUIRED = ("t",) + INPUTS + OUTPUTS
OPTIONAL = ("slip_rl", "slip_rr")
PLAUSIBLE = {
    "steer": (-1.2, 1.2, "the road-wheel angle in rad is expected: is it degrees, or the steering-wheel angle "
                         "(divide by the steering ratio)?"),
    **{c: (-1.0, 1.0, "slip is a ratio: is it in percent?") for c in ("slip_fl", "slip_fr", "slip_rl", "slip_rr")},
    "vx": (-5.0, 120.0, "m/s is expected: is it km/h (divide by 3.6) or mph?"),
    "ay": (-30.0, 30.0, "m/s^2 is expected: is it ft/s^2, or raw sensor counts?"),
    "yaw_rate": (-5.0, 5.0, "rad/s is expected: is it deg/s (multiply by pi/180)?"),
}
"""Physical limits per column (low, high, the likely mix-up when a value leaves them). A drive beyond them is
refused by :func:`validate_drive`: a unit mix-up (degrees, km/h, a steering-wheel angle) would otherwise pass
silently. ``df.attrs["allow_implausible"] = True`` (the commands' ``--allow-implausible``) accepts it."""
KINEMATIC_SLOPE = (0.6, 1.6)
"""The plausible least-squares slope of ``ay`` on ``vx * yaw_rate`` over a drive's turns (rows with
``|vx * yaw_rate| >= 1 m/s^2``, at least :data:`KINEMATIC_ROWS`): ISO 8855's ``ay = dvy/dt + vx r`` gives about 1
(0.84-1.00 over the 242 drives of ``bench/virtual_sensor.py``, both simulated cars in every scenario and the race
car's log). A unit mix-up gives another (the yaw rate in deg/s 0.017, ay in g 0.10, vx in km/h 0.28 or mph 0.45, ay in
ft/s^2 3.3), a sign convention a negative one; each within :data:`PLAUSIBLE`'s ranges on gentle drives."""
KINEMATIC_ROWS = 30
KINEMATIC_WHEELBASE = (0.5, 12.0)
"""The plausible least-squares slope, in m, of ``steer * vx`` on the yaw rate where the yaw rate turns (rows with
``|yaw_rate| >= 0.02 rad/s``, at least :data:`KINEMATIC_ROWS`): the steady-state single-track relation
``steer = (wheelbase + understeer vx^2) yaw_rate / vx`` makes it the wheelbase lengthened by the understeer, 1.9-3.6 m
over the 242 drives of ``bench/virtual_sensor.py`` (2.1 on the race car's log) and a few metres more for a heavily
understeering van on a motorway. A steering-wheel angle in place of the road-wheel angle makes it the steering ratio
(12-20) times that, 24 m and more; degrees in place of radians 57 times, both within :data:`PLAUSIBLE`'s steering
range on gentle drives."""

_MIXUPS = (("the yaw rate in deg/s (multiply by pi/180)", 1 / 57.29578), ("ay in g (multiply by 9.81)", 1 / 9.80665),
           ("vx in km/h (divide by 3.6)", 1 / 3.6), ("vx in mph (multiply by 0.44704)", 0.44704),
           ("ay in ft/s^2 (multiply by 0.3048)", 1 / 0.3048))
KINEMATIC_SLIP_ROWS = 100
KINEMATIC_SLIP_STIFFNESS = 10.0
"""The smallest plausible least-squares slope, in m/s^2 per unit of slip, of the acceleration ``dvx/dt`` on the
mean of a drive's slips, where the car speeds up and slows down (the acceleration's standard deviation at least
0.2 m/s^2, the correlation at least 0.3, over :data:`KINEMATIC_SLIP_ROWS` rows or more): a tyre's longitudinal
stiffness makes it 73-244 as the check computes it over the 240 drives ``bench/virtual_sensor.py`` caches, 30 fresh
ones, both real logs and the default data (the mean of the slips a table has: the bench's front-wheel-drive tables
carry rear slips of 0, which halve it; with its front slips alone a ``limit`` drive goes down to 37); slips in percent
make it a hundredth of that, within :data:`PLAUSIBLE`'s slip range on gentle drives. The slips' sign is checked
there too: the correlation is 0.26-0.99 (ours, ``(v_wheel - v_ref) / v_ref``, is positive under traction and
negative under braking), refused below -0.3."""
_STEER_MIXUPS = (("the steering-wheel angle, not the road-wheel angle (divide by the steering ratio)", 16.0),
                 ("in degrees (multiply by pi/180)", 57.29578),
                 ("the steering-wheel angle in degrees (multiply by pi/180, divide by the steering ratio)", 16 * 57.3),
                 ("divided by the steering ratio twice (it was the road-wheel angle already)", 1 / 16.0))
_TYPICAL_WHEELBASE = 2.8  # m, what the mix-ups above are measured from


class PairSums:
    """Running sums over pairs ``(x, y)`` (:meth:`add`): their count, sums, sums of squares and of products, from
    which least squares and the correlation follow without keeping the rows."""

    __slots__ = ("n", "x", "y", "xx", "yy", "xy")

    def __init__(self):
        self.n = self.x = self.y = self.xx = self.yy = self.xy = 0.0

    def add(self, x: np.ndarray, y: np.ndarray) -> None:
        self.n += x.size
        self.x += float(x.sum())
        self.y += float(y.sum())
        self.xx += float(x @ x)
        self.yy += float(y @ y)
        self.xy += float(x @ y)

    def _spread(self) -> tuple[float, float, float]:  # n^2 times the variances of x and y and their covariance
        n = self.n
        return n * self.xx - self.x ** 2, n * self.yy - self.y ** 2, n * self.xy - self.x * self.y

    def std_y(self) -> float:
        return math.sqrt(max(self._spread()[1], 0.0)) / self.n if self.n else math.nan

    def correlation(self) -> float:
        """NaN where x or y does not vary."""
        vx, vy, c = self._spread()
        return c / math.sqrt(vx * vy) if vx > 0 and vy > 0 else math.nan

    def slope(self) -> float:
        """The least-squares slope of y on x (with an intercept); NaN where x does not vary."""
        vx, _, c = self._spread()
        return c / vx if vx > 0 else math.nan

    def slope_through_zero(self) -> float:
        """The least-squares slope of y on x through the origin; NaN where x is 0 throughout."""
        return self.xy / self.xx if self.xx > 0 else math.nan


class KinematicCheck:
    """What a drive's kinematics say is mixed up (:meth:`verdict`), from running sums over its rows (:meth:`add`),
    so that a table and a live stream of ticks are judged alike: ``ay`` against ``vx * yaw_rate`` in its turns
    (rows with ``|vx * yaw_rate| >= 1 m/s^2``; the slope within :data:`KINEMATIC_SLOPE`), and the yaw rate against the
    steering's ``steer * vx`` where the yaw rate turns (``|yaw_rate| >= 0.02 rad/s``; ISO 8855 has both positive to the
    left, so their correlation is positive: 0.68-1.00 over the bench's drives, refused below -0.3), and its size: the
    slope of ``steer * vx`` on the yaw rate there, a length (:data:`KINEMATIC_WHEELBASE`). Each needs
    :data:`KINEMATIC_ROWS` such rows; with fewer it says nothing. And the slips against the acceleration: their sign
    and their unit (:data:`KINEMATIC_SLIP_STIFFNESS`), where the car speeds up and slows down; the acceleration is
    ``dvx/dt`` from the rows before and after, so the rows of one :meth:`add` must be consecutive ticks."""

    def __init__(self):
        self.turns = PairSums()  # (vx * yaw_rate, ay) in the turns
        self.yawing = PairSums()  # (yaw_rate, steer * vx) where the yaw rate turns
        self.slipping = PairSums()  # (mean slip, dvx/dt)

    def add(self, vx, ay, yaw_rate, steer=math.nan, slip=math.nan) -> "KinematicCheck":
        """Consecutive rows (arrays; ``slip``: the mean of the row's slips); a non-finite value leaves its row out of
        what it takes part in."""
        vx, ay, r, d, sl = (np.atleast_1d(np.asarray(v, dtype=float)) for v in (vx, ay, yaw_rate, steer, slip))
        if vx.size >= 3 and sl.size == vx.size:
            a, sm = acceleration(vx), sl[1:-1]
            k = np.isfinite(a) & np.isfinite(sm)
            self.slipping.add(sm[k], a[k])
        u = vx * r
        t = np.isfinite(ay) & np.isfinite(u) & (np.abs(u) >= 1.0)
        self.turns.add(u[t], ay[t])
        w = d * vx
        y = np.isfinite(r) & np.isfinite(w) & (np.abs(r) >= 0.02)
        self.yawing.add(r[y], w[y])
        return self

    def verdict(self) -> str | None:
        """The mix-up the rows so far show, or None."""
        k = self.turns.slope_through_zero()
        if self.turns.n >= KINEMATIC_ROWS and k == k:
            lo, hi = KINEMATIC_SLOPE
            if k < 0:
                return (f"in its turns ay = {k:.2f} x vx*yaw_rate, where ISO 8855 (x forward, y left, z up) gives "
                        "about +1 (ay = dvy/dt + vx*yaw_rate, both positive in a left turn): ay or the yaw rate has "
                        "the other sign (an axis the other way, as SAE J670's y right, z down; Toyota's ACCEL_Y is "
                        "positive to the right)")
            if not lo <= k <= hi:
                hint = min(_MIXUPS, key=lambda m: abs(math.log(k / m[1])))
                return (f"in its turns ay = {k:.3g} x vx*yaw_rate, where the kinematics (ay = dvy/dt + vx*yaw_rate) "
                        f"give about 1 in SI units: a unit is off (the nearest mix-up: {hint[0]}, which gives "
                        f"{hint[1]:.3g})")
        if self.yawing.n >= KINEMATIC_ROWS:
            c = self.yawing.correlation()
            if c < -0.3:
                return (f"its yaw rate follows -steer*vx (correlation {c:.2f} where the yaw rate turns): the "
                        "steering angle or the yaw rate has the other sign, where ISO 8855 has both positive to "
                        "the left (SAE J670's axes, y right and z down, flip the yaw rate and ay together)")
            length = self.yawing.slope_through_zero()
            lo, hi = KINEMATIC_WHEELBASE
            if length > 0 and not lo <= length <= hi:
                hint = min(_STEER_MIXUPS, key=lambda m: abs(math.log(length / (m[1] * _TYPICAL_WHEELBASE))))
                return (f"where the yaw rate turns, steer*vx = {length:.3g} m x yaw_rate, where a car's steady "
                        f"turns (steer = (wheelbase + understeer*vx^2) * yaw_rate / vx) give {lo:g}-{hi:g} m: the "
                        f"steering angle is off (the nearest mix-up: {hint[0]})")
        return self._slip_verdict()

    def _slip_verdict(self) -> str | None:
        pairs = self.slipping
        if pairs.n < KINEMATIC_SLIP_ROWS or not pairs.std_y() >= 0.2:  # (a steadier speed: nothing to tell)
            return None
        c, k = pairs.correlation(), pairs.slope()  # (k: dvx/dt per unit of slip)
        if c < -0.3:
            return (f"its slips fall as the car speeds up (correlation {c:.2f} with dvx/dt): a slip has the other "
                    "sign; ours is (v_wheel - v_ref) / v_ref, positive when a wheel turns faster than the car goes "
                    "(traction), negative under braking")
        if c >= 0.3 and k < KINEMATIC_SLIP_STIFFNESS:
            return (f"the car speeds up by {k:.3g} m/s^2 per unit of slip, where a tyre's longitudinal stiffness "
                    f"gives {KINEMATIC_SLIP_STIFFNESS:g} and more (35-250 on the drives looked at): the slips look "
                    "like percent (divide by 100)")
        return None


def kinematic_mixup(df) -> str | None:
    """What a drive table's kinematics say is mixed up, or None (:class:`KinematicCheck` over its rows)."""
    if not {"vx", "ay", "yaw_rate"} <= set(df.columns):
        return None
    cols = [df[c].to_numpy(dtype=float) for c in ("vx", "ay", "yaw_rate")]
    steer = df["steer"].to_numpy(dtype=float) if "steer" in df.columns else np.full(len(df), np.nan)
    return KinematicCheck().add(*cols, steer, mean_slip(df)).verdict()


def acceleration(vx: np.ndarray) -> np.ndarray:
    """``dvx/dt`` of consecutive rows from the rows before and after (central differences): rows 1 .. n-2."""
    return (vx[2:] - vx[:-2]) / (2.0 * SAMPLE_PERIOD)


def mean_slip(table) -> np.ndarray:
    """Per row, the mean of the slips a table (or a mapping of arrays) has; NaN where one is missing."""
    cols = [np.asarray(table[c], dtype=float) for c in INPUTS[:2] + OPTIONAL if c in table]
    return np.mean(cols, axis=0) if cols else np.full(len(table[next(iter(table))]), np.nan)


UNITS = {"t": "s", "slip_fl": "1", "slip_fr": "1", "slip_rl": "1", "slip_rr": "1", "steer": "rad",
         "vx": "m/s", "ay": "m/s^2", "yaw_rate": "rad/s"}
SAMPLE_PERIOD = 0.1


def _rows(n: int) -> str:
    return f"{n} row" if n == 1 else f"{n} rows"


AXLES = {"front": ("slip_fl", "slip_fr"), "rear": ("slip_rl", "slip_rr")}
TRACTION = 0.3  # m/s^2: rows where the car speeds up at least this much (dvx/dt) are under traction
OTHER_AXLE_RATIO = 1.5
"""How many times as much the other axle's slips must follow the acceleration under traction as the driven ones'
for :func:`warn_if_other_axle` (the race car's log, rear-wheel drive: its rear slips 1.9 times its front ones; the
simulated cars' undriven slips do not move under traction)."""


def axle_traction(drives) -> dict[str, float]:
    """Per axle whose slips the drives (tables, or mappings of arrays) have: how much its mean slip rises per m/s^2
    of acceleration under traction (the least-squares slope over the rows with ``dvx/dt >= TRACTION``, from the
    rows before and after, pooled over the drives; NaN with fewer than 50 such rows)."""
    sums = {}
    for d in drives:
        vx = np.asarray(d["vx"], dtype=float)
        if vx.size < 3:
            continue
        a = acceleration(vx)
        for axle, cols in AXLES.items():
            if not all(c in d for c in cols):
                continue
            s = np.mean([np.asarray(d[c], dtype=float)[1:-1] for c in cols], axis=0)
            t = (a >= TRACTION) & np.isfinite(s)
            sums.setdefault(axle, PairSums()).add(a[t], s[t])
    return {axle: pairs.slope() if pairs.n >= 50 else math.nan for axle, pairs in sums.items()}


def driven_axle(drives, traction: dict | None = None) -> str | None:
    """Which axle the drives' slips say drives the car: ``"front"`` or ``"rear"`` where under traction one axle's
    slips follow the acceleration at least :data:`OTHER_AXLE_RATIO` times as much as the other's (and by 0.001 per
    m/s^2 or more: the driven axles of the drives looked at moved 0.004-0.03), ``"both"`` where both move and
    neither so much more, None where the drives cannot tell (an axle's slips missing, too few rows under traction,
    neither moving) (:func:`axle_traction`, or ``traction`` where it is known already)."""
    k = axle_traction(drives) if traction is None else traction
    front, rear = k.get("front", math.nan), k.get("rear", math.nan)
    if not (math.isfinite(front) and math.isfinite(rear)):
        return None
    if rear >= 0.001 and not rear < OTHER_AXLE_RATIO * front:
        return "rear"
    if front >= 0.001 and not front < OTHER_AXLE_RATIO * rear:
        return "front"
    return "both" if min(front, rear) >= 0.001 else None


DRIVES_OF_AXLE = {"front": "fwd", "rear": "rwd", "both": "awd"}


def warn_if_other_axle(drives, drive: str, source: str = "training data") -> None:
    """A :class:`~online_lmn.exceptions.DriveAxleWarning` where the drives' slips say that the axle which ``drive``
    ("fwd" or "rwd"; "awd" reads both) does not read as driven is the one that drives the car (:func:`driven_axle`)."""
    driven = {"fwd": "front", "rwd": "rear"}.get(drive)
    other = {"front": "rear", "rear": "front"}.get(driven)
    if other is None:
        return
    k = axle_traction(drives)
    if driven_axle(drives, k) != other:
        return
    mine, theirs = k[driven], k[other]
    ratio = f"{theirs / mine:.1f} times as much as" if mine > 0 else "more than"
    warnings.warn(f"{source}: under traction the {other} slips follow the acceleration {ratio} the {driven} "
                  f"ones, which the networks read as the driven wheels (drive={drive!r}): is it a "
                  f"{other}-wheel-drive car (--drive {DRIVES_OF_AXLE[other]}; --drive awd reads both axles)?",
                  DriveAxleWarning, stacklevel=3)


def warn_if_constant(drives: list, signals, held=(), source: str = "training data", model: str = "model") -> None:
    """A :class:`~online_lmn.exceptions.ConstantSignalWarning` naming each of ``signals`` that has one value on every
    row of ``drives`` (mappings signal -> ndarray; a straight line's steering, ay and yaw rate, a rig's zero slips):
    nothing can be learned about how the outputs depend on it. Those among ``held`` (outputs an envelope keeps
    inside the training range) are said to be held near that value. Issued for the caller of the caller."""
    flat = {c: float(drives[0][c][0]) for c in signals
            if min(float(np.min(d[c])) for d in drives) == max(float(np.max(d[c])) for d in drives)}
    if not flat:
        return
    values = ", ".join(f"{c} = {v:g}" for c, v in flat.items())
    one = len(flat) == 1
    held = [c for c in flat if c in held]
    warnings.warn(f"{source}: {values} on every row: the {model} cannot learn how the outputs depend on "
                  f"{'it' if one else 'them'}"
                  + (f"; {', '.join(held)} {'is' if len(held) == 1 else 'are'} held near that value (the envelope, "
                     "the training range widened: beyond it saturated and flagged implausible)" if held else "")
                  + f"; fit on drives where {'it moves' if one else 'they move'}", ConstantSignalWarning, stacklevel=3)


def validate_drive(df: pd.DataFrame, *, min_rows: int = 1, period: float = SAMPLE_PERIOD,
                   tolerance: float = 0.01, source: str = "data", columns=REQUIRED,
                   allow_missing_outputs: bool = False,
                   needed_for: str = "the regressors' lags and the fit") -> pd.DataFrame:
    """Check a drive table against the schema and return it (columns cast to float).

    Raises
    ------
    DataValidationError
        A missing column; a non-numeric, NaN or infinite value (names column and row); non-monotonic or non-uniform
        ``t`` (names the row and gives the measured period); fewer than ``min_rows`` rows.
        With ``allow_missing_outputs`` a NaN in an output column is allowed (the online identifier treats it as a
        missing measurement).
    """
    if not isinstance(df, pd.DataFrame):
        raise DataValidationError(f"{source}: expected a pandas DataFrame, got {type(df).__name__}")
    if isinstance(tolerance, bool) or not isinstance(tolerance, (int, float)) or not 0.0 <= tolerance < 1.0:
        raise ConfigurationError(f"the time tolerance (--time-tolerance) is a share of the sample period in [0, 1), "
                                 f"got {tolerance!r}")
    source = df.attrs.get("source") or source  # a table read from a file names the file
    tolerance = max(tolerance, float(df.attrs.get("time_tolerance", 0.0)))  # as accepted when it was read
    in_file = "source" in df.attrs

    def at(row: int) -> str:  # rows count from 0; in a CSV file that is line row + 2 (after the header)
        return f"row {row} (line {row + 2} of the file)" if in_file else f"row {row}"
    missing = [c for c in columns if c not in df.columns]
    if missing:
        raise DataValidationError(f"{source}: missing column(s) {missing}; the schema needs {list(columns)}, the "
                                  f"table has {[str(c) for c in df.columns]}")
    if len(df) == 0 and min_rows <= 1:  # no need stated: what reads the table checks its own after this
        raise DataValidationError(f"{source}: no rows (only the header)" if in_file else f"{source}: no rows")
    if len(df) < min_rows:
        raise DataValidationError(f"{source}: {_rows(len(df))}, but at least {min_rows} are needed ({needed_for})")
    out = df.copy()
    for c in list(columns) + [c for c in OPTIONAL if c in df.columns]:
        try:
            vals = pd.to_numeric(out[c], errors="raise").to_numpy(dtype=float)
        except (ValueError, TypeError) as err:
            bad = pd.to_numeric(out[c], errors="coerce").isna() & out[c].notna()
            row = int(np.flatnonzero(bad.to_numpy())[0]) if bad.any() else 0
            raise DataValidationError(f"{source}: column {c!r}, {at(row)}: not a number "
                                      f"({out[c].iloc[row]!r})") from err
        bad = ~np.isfinite(vals)
        if allow_missing_outputs and c in OUTPUTS:
            bad = np.isinf(vals)
        if bad.any():
            row = int(np.flatnonzero(bad)[0])
            raise DataValidationError(f"{source}: column {c!r}, {at(row)}: {float(vals[row])} is not finite "
                                      f"({int(bad.sum())} such value(s) in the column)")
        out[c] = vals
    if not df.attrs.get("allow_implausible"):
        for c, (lo, hi, hint) in PLAUSIBLE.items():
            if c not in out.columns or c not in set(columns) | set(OPTIONAL):
                continue
            vals = out[c].to_numpy(dtype=float)
            bad = (vals < lo) | (vals > hi)
            if bad.any():
                row = int(np.flatnonzero(bad)[0])
                raise DataValidationError(
                    f"{source}: column {c!r}, {at(row)}: {float(vals[row]):g} is outside the plausible "
                    f"[{lo:g}, {hi:g}] {UNITS[c]} ({int(bad.sum())} such value(s), largest |value| "
                    f"{float(np.nanmax(np.abs(vals))):g}); {hint} To use the values as they are: "
                    f"--allow-implausible (df.attrs['allow_implausible'] = True)")
        if set(OUTPUTS) <= set(columns):
            mixup = kinematic_mixup(out)
            if mixup is not None:
                raise DataValidationError(f"{source}: {mixup}. To use the values as they are: --allow-implausible "
                                          "(df.attrs['allow_implausible'] = True)")
    t = out["t"].to_numpy()
    if len(t) >= 2:
        dt = np.diff(t)
        if np.any(dt <= 0):
            row = int(np.flatnonzero(dt <= 0)[0]) + 1
            raise DataValidationError(f"{source}: column 't', {at(row)}: time is not strictly increasing "
                                      f"({float(t[row - 1])} then {float(t[row])})")
        measured = float(np.median(dt))
        off = np.abs(dt - period) > tolerance * period
        if off.any():
            row = int(np.flatnonzero(off)[0]) + 1
            step = float(dt[row - 1])
            if abs(measured - period) <= tolerance * period and step > 1.5 * period:  # a 10 Hz drive with a gap
                gaps = int(np.count_nonzero(dt > 1.5 * period))
                raise DataValidationError(
                    f"{source}: column 't', {at(row)}: a gap of {step:.6g} s in a {1 / period:g} Hz drive (time "
                    f"{float(t[row - 1]):g} -> {float(t[row]):g}; {gaps} gap(s) in all): a drive is one "
                    f"uninterrupted stretch, since a lag would reach across. Cut it at each gap into drives of their "
                    f"own, which fit takes together (a CAN log: convert --split)")
            scale = next(((u, f) for u, f in (("milliseconds", 1e3), ("microseconds", 1e6), ("nanoseconds", 1e9))
                          if abs(measured / (period * f) - 1) <= 0.05), None)
            if scale:
                raise DataValidationError(
                    f"{source}: column 't': its median step is {measured:.6g}, so t looks like {scale[0]}: the "
                    f"schema's t is in seconds ({period} s apart at {1 / period:g} Hz); divide it by {scale[1]:g}")
            raise DataValidationError(
                f"{source}: column 't', {at(row)}: the sample period must be uniform {period} s "
                f"({1 / period:g} Hz); measured median period {measured:.6g} s, step at row {row} is "
                f"{step:.6g} s. Resample the drive to {1 / period:g} Hz first, or accept the jitter: "
                f"--time-tolerance (a share of the period; now {tolerance:g})")
    return out


def read_drive_csv(path, allow_implausible: bool = False, **kwargs) -> pd.DataFrame:
    """Read and validate a drive CSV; errors name the file. ``allow_implausible`` accepts values beyond
    :data:`PLAUSIBLE` (and marks the table, so later checks accept it too)."""
    try:
        df = pd.read_csv(path)
    except (OSError, ValueError, pd.errors.ParserError) as err:
        raise DataValidationError(f"{path}: cannot read CSV: {err}") from err
    if len(df.columns) == 1:  # a spreadsheet's export with another separator reads as one column
        sep = next((c for c in (";", "\t", "|") if c in str(df.columns[0])), None)
        if sep is not None:
            raise DataValidationError(f"{path}: its columns are separated by {sep!r}, not by commas: a drive CSV is "
                                      "comma-separated, with '.' as the decimal point (from a spreadsheet, export "
                                      "CSV with ',' as the separator)")
    df.attrs["source"] = str(path)
    if "tolerance" in kwargs:
        df.attrs["time_tolerance"] = float(kwargs["tolerance"])
    if allow_implausible:
        df.attrs["allow_implausible"] = True
    return validate_drive(df, **kwargs)


def write_drive_csv(df: pd.DataFrame, path) -> None:
    """Write a drive table as CSV with exact floats: each the shortest text that reads back as the same number
    (``0.1``, not ``%.17g``'s ``0.10000000000000001``)."""
    df.to_csv(path, index=False)
