"""NARX regressors: which lagged signals feed each output's network.

A term is a signal and a lag: ``("vx", 1)`` is vx(k-1). Inputs (slips, steering) may have lag 0, since at tick k
they are measured before the outputs are estimated; an output's own value needs lag >= 1 (its value at k is what
we estimate), another output's may have lag 0: its measurement of the same tick or, when that sensor is out, its
estimate. The outputs are estimated in :func:`evaluation_order`: an output comes after those whose same-tick value
it reads. Two outputs may read each other's (ay reads the yaw rate of the tick, the yaw rate reads ay: each is the
other's best virtual sensor); then the one listed first is estimated first, and when *both* sensors are out it
reads the other's value of the previous tick, the newest one there is (:func:`deferred_reads`).

Presets
-------
``paper``
    Exactly the seed paper's Table 1: for y in (vx, ay, r):
    y(k-1), SFRT(k-1), SFRT(k-2), SFLT(k-1), SFLT(k-2), delta(k-1). All regressors span the partition.
``extended``
    Ours, designed to come as close as we can to the sensor-noise floor, one step ahead and as a virtual sensor:

    - inputs of the current sample (lag 0): at tick k the slips and steering of tick k are on the bus before the
      outputs are estimated, and ay is an *algebraic* function of the current steering (tyre forces act at once);
    - two lags of the own output, and the other outputs' first lags as states (ay depends on vy and r, which the
      past ay and r carry; yaw dynamics couple to ay), so the network sees the vehicle's state rather than having
      to infer it;
    - the kinematic terms ``vx(k-1)*yaw_rate(k-1)`` (for ay) and ``ay(k-1)/vx(k-1)`` (for the yaw rate): in a
      quasi-steady turn ``ay = vx r``, a relation no local linear model in vx and r can carry across speeds. They
      let the model generalise to speeds and steering its training drive never combined, and make either output a
      good virtual sensor of the other;
    - the same relations at the same tick: ``yaw_rate(k)`` and ``vx(k)*yaw_rate(k)`` for ay, ``ay(k)`` and
      ``ay(k)/vx(k)`` for the yaw rate. A virtual sensor of either then reads the other's measurement of the same
      tick (``ay = dvy/dt + vx r``, ``r = (ay - dvy/dt) / vx``) rather than the one 0.1 s old, which on transients
      is a sizeable error. (On the development drives the same-tick yaw rate took 14 % off ay's virtual-sensor error
      and 13 % off its one-step error.) ay is estimated first: with both sensors out, it reads the yaw rate of the
      previous tick;
    - the steering's kinematic yaw rate ``steer(k)*vx(k)`` for the yaw rate (Ackermann: ``r = vx delta / L`` for a car
      that rolls without side slip, the low-speed limit of the bicycle model). At town speeds ``ay(k)/vx(k)`` carries
      the ay sensor's noise divided by vx (at 5 m/s, with the simulator's :data:`~online_lmn.simulator.NOISE_STD`, five
      times the yaw-rate sensor's own), while the steering is noise-free; a local linear model per speed band in
      ``steer(k)`` alone can follow the ``vx`` factor only piecewise. (On the development drives, seeds 1000-1009 of
      both cars: the yaw-rate virtual sensor 31 % lower on ``city`` drives in the geometric mean, 3 % on ``default``,
      the same on ``drift``, 1 % higher on ``highway``, 9 % on ``limit``, where the steering runs past the grip and the
      term extrapolates; 6 % lower over all. On the check drives, see ``bench/virtual_sensor_history.md``.)
    - two partition (scheduling) inputs for ay and yaw_rate: vx(k-1), since the bicycle model's coefficients
      scale with 1 / vx, which a local linear model per speed band captures; and how hard the tyres work, in
      either direction of turn: ``|ay(k)|`` for the yaw rate, ``|vx(k)*yaw_rate(k)|`` (the steady-state ay) for
      ay. The tyres' side force saturates at ``mu m g``; a linear model per band of utilisation carries the
      saturated regime apart from the linear one. (On a development ``limit`` drive, 87 % of the virtual sensors'
      squared error came from the 12 % of rows where the tyres used 80 % of the grip or more. Scheduled so, over
      the development drives, the virtual sensors of ay and the yaw rate were 4.6 % and 3.8 % better in the
      geometric mean, 14-37 % on ``limit`` drives. Both changes together, on the check drives nobody tuned on,
      seeds 0-19 and the real logs of ``bench/virtual_sensor.py``: ay's virtual sensor 14 % lower, the yaw rate's
      3 %; see ``bench/virtual_sensor_history.md``.) The other regressors act linearly in each band.
    - vx's own network is partitioned on vx(k-1) (drag grows with vx^2), the slips (the tyre curve) and the turn,
      ``yaw_rate(k-1)`` and ``ay(k-1)``: ``dvx/dt = Fx / m + r vy`` gains the term ``r vy`` in a turn, and a tyre
      that carries side force has less grip left for traction (the friction ellipse), so the same slips drive the
      car forward less. (On the development drives, seeds 1198-1201 of both cars, 40 drives: vx's virtual sensor
      0.61x, one step ahead 0.89x, in the geometric mean; 0.28-0.39x on ``limit`` drives, 0.96-1.0x on ``drift``.)

Both presets take the driven wheels' slips (:data:`DRIVES`: front for ``fwd``, the paper's car; rear for ``rwd``;
all four for ``awd``).
"""

from __future__ import annotations

import re
from dataclasses import dataclass


from .exceptions import ConfigurationError
from .schema import INPUTS, OPTIONAL, OUTPUTS

__all__ = ["Term", "V_MIN", "RegressorSpec", "PRESETS", "PRESET_NAMES", "DEFAULT_PRESET", "DRIVES", "preset",
           "resolve_regressors", "max_lag", "signals_used", "evaluation_order", "same_tick_outputs", "deferred_reads",
           "with_deferred_at_previous_tick"]

SIGNALS = INPUTS + OPTIONAL + OUTPUTS


V_MIN = 1.0
"""m/s: a divisor ``vx`` is floored here (the kinematic terms' 1 / vx is meaningless when the car stands)."""


def _lagged(signal: str, lag: int) -> str:
    return f"{signal}(k)" if lag == 0 else f"{signal}(k-{lag})"


@dataclass(frozen=True)
class Term:
    """A regressor: ``signal(k - lag)``, optionally times or divided by further lagged signals, optionally its
    absolute value.

    ``factors`` holds ``(signal, lag, power)`` with power +1 (times) or -1 (divided by; only ``vx``, floored at
    :data:`V_MIN`), e.g. ``vx(k-1)*yaw_rate(k-1)`` or ``ay(k-1)/vx(k-1)``: the kinematic relations
    ``ay = dvy/dt + vx r`` and ``r = (ay - dvy/dt) / vx`` as regressors of a local linear model. ``absolute``
    makes it ``|...|``, e.g. ``|ay(k)|``: how hard the tyres work in either direction of turn, a scheduling
    (partition) input.
    """

    signal: str
    lag: int
    factors: tuple = ()
    absolute: bool = False

    @property
    def parts(self) -> tuple:
        """Every factor as ``(signal, lag, power)``, this term's own first."""
        return ((self.signal, self.lag, 1),) + tuple(self.factors)

    @property
    def plain(self) -> bool:
        """A bare lagged signal (no factor, no absolute value)."""
        return not self.factors and not self.absolute

    @property
    def max_lag(self) -> int:
        return max(lag for _, lag, _ in self.parts)

    def __str__(self) -> str:
        text = _lagged(self.signal, self.lag) + "".join(("*" if p > 0 else "/") + _lagged(s, lag)
                                                        for s, lag, p in self.factors)
        return f"|{text}|" if self.absolute else text


@dataclass(frozen=True)
class RegressorSpec:
    """The regressors of one output's network; ``split_terms`` indexes the terms that span the partition."""

    output: str
    terms: tuple[Term, ...]
    split_terms: tuple[int, ...] | None = None

    @property
    def names(self) -> list[str]:
        return [str(t) for t in self.terms]

    @property
    def max_lag(self) -> int:
        return max(t.max_lag for t in self.terms)

    def to_dict(self) -> dict:
        return {"output": self.output,
                "terms": [[t.signal, t.lag] + ([[list(f) for f in t.factors]] if t.factors or t.absolute else [])
                          + (["abs"] if t.absolute else []) for t in self.terms],
                "split_terms": list(self.split_terms) if self.split_terms is not None else None}

    @classmethod
    def from_dict(cls, d: dict) -> "RegressorSpec":
        terms = tuple(Term(str(t[0]), int(t[1]), tuple((str(f[0]), int(f[1]), int(f[2])) for f in t[2])
                           if len(t) > 2 else (), _absolute(t)) for t in d["terms"])
        return _validated(cls(d["output"], terms, tuple(int(i) for i in d["split_terms"])
                              if d.get("split_terms") is not None else None))


def _absolute(t: list) -> bool:
    if len(t) > 3 and t[3] != "abs":
        raise ConfigurationError(f"regressor {t!r}: the fourth entry may only be 'abs'")
    return len(t) > 3


def _t(*pairs) -> tuple[Term, ...]:
    return tuple(Term(s, lag) for s, lag in pairs)


DRIVES = {"fwd": ("slip_fl", "slip_fr"), "rwd": ("slip_rl", "slip_rr"),
          "awd": ("slip_fl", "slip_fr", "slip_rl", "slip_rr")}
"""The driven wheels' slips by drive layout: the presets' slip regressors (the undriven wheels roll freely, so
their slips carry little; in the paper's data set they were zero by construction)."""


def _paper(y: str, slips) -> RegressorSpec:
    # Table 1: y(k-1), SFRT(k-1), SFRT(k-2), SFLT(k-1), SFLT(k-2), delta(k-1); right before left on each axle
    right_first = [s for pair in zip(slips[1::2], slips[0::2]) for s in pair]
    slip_terms = [(s, lag) for s in right_first for lag in (1, 2)]
    return RegressorSpec(y, _t((y, 1), *slip_terms, ("steer", 1)))


def _extended(slips) -> dict[str, RegressorSpec]:
    ns = len(slips)
    vx_slips = [(s, lag) for s in slips for lag in (0, 1)]
    return {
        "vx": RegressorSpec("vx", _t(("vx", 1), ("vx", 2), *vx_slips, ("yaw_rate", 1), ("ay", 1)),
                            split_terms=(0,) + tuple(2 + 2 * i for i in range(ns)) + (2 + 2 * ns, 3 + 2 * ns)),
        "ay": RegressorSpec("ay", _t(("vx", 1), ("ay", 1), ("ay", 2), ("yaw_rate", 1), ("yaw_rate", 2),
                                     ("steer", 0), ("steer", 1), ("steer", 2))
                            + (Term("vx", 1, (("yaw_rate", 1, 1),)), Term("yaw_rate", 0),
                               Term("vx", 0, (("yaw_rate", 0, 1),)), Term("vx", 0, (("yaw_rate", 0, 1),), True)),
                            split_terms=(0, 11)),
        "yaw_rate": RegressorSpec("yaw_rate", _t(("vx", 1), ("yaw_rate", 1), ("yaw_rate", 2), ("ay", 1),
                                                 ("steer", 0), ("steer", 1), ("steer", 2),
                                                 *((s, 0) for s in slips))
                                  + (Term("ay", 1, (("vx", 1, -1),)), Term("ay", 0), Term("ay", 0, (("vx", 0, -1),)),
                                     Term("ay", 0, (), True), Term("steer", 0, (("vx", 0, 1),))),
                                  split_terms=(0, 10 + ns)),
    }


def preset(name: str, drive: str = "fwd") -> dict[str, RegressorSpec]:
    """The regressors of preset ``name`` for a car with ``drive`` (``fwd``, ``rwd``, ``awd``): the driven wheels'
    slips take the place of the front slips of the paper's front-wheel-drive car."""
    if drive not in DRIVES:
        raise ConfigurationError(f"unknown drive {drive!r}; drives are {sorted(DRIVES)} (front, rear, all wheels)")
    if name not in PRESET_NAMES:
        raise ConfigurationError(f"unknown regressor preset {name!r}; presets are {list(PRESET_NAMES)}")
    slips = DRIVES[drive]
    if name == "paper":
        return {y: _paper(y, slips) for y in OUTPUTS}
    return _extended(slips)


PRESET_NAMES = ("paper", "extended")
DEFAULT_PRESET = "extended"
"""The preset a fit uses unless told otherwise: ``extended``, whose virtual sensors beat the single-track model; the
paper's Table 1 (``paper``) loses to it on most drives nobody tuned on (``bench/virtual_sensor_history.md``)."""
PRESETS: dict[str, dict[str, RegressorSpec]] = {name: preset(name, "fwd") for name in PRESET_NAMES}
"""The front-wheel-drive presets (the paper's car): ``paper`` is Table 1, ``extended`` ours."""

_TERM_RE = re.compile(r"^\s*([A-Za-z_][A-Za-z0-9_]*)\s*\(\s*k\s*(?:-\s*(\d+))?\s*\)\s*$")


def parse_term(term) -> Term:
    """``"vx(k-1)"``, ``"steer(k)"``, ``"vx(k-1)*yaw_rate(k-1)"``, ``"ay(k-1)/vx(k-1)"``, ``"|ay(k)|"``,
    ``("vx", 1)`` or a :class:`Term`."""
    if isinstance(term, Term):
        return term
    if isinstance(term, str):
        inner = term.strip()
        absolute = len(inner) > 2 and inner[0] == inner[-1] == "|"
        pieces = re.split(r"([*/])", inner[1:-1] if absolute else inner)
        parts = []
        for i in range(0, len(pieces), 2):
            m = _TERM_RE.match(pieces[i])
            if not m:
                raise ConfigurationError(f"cannot read regressor {term!r}: write it as 'signal(k-LAG)' or "
                                         "'signal(k)', optionally times ('*') or divided by ('/') more of them, "
                                         "optionally in '|...|' (its absolute value)")
            parts.append((m.group(1), int(m.group(2) or 0), -1 if i and pieces[i - 1] == "/" else 1))
        return Term(parts[0][0], parts[0][1], tuple(parts[1:]), absolute)
    try:
        s, lag = term
        return Term(str(s), int(lag))
    except (TypeError, ValueError) as err:
        raise ConfigurationError(f"cannot read regressor {term!r}") from err


def _validated(spec: RegressorSpec) -> RegressorSpec:
    if spec.output not in OUTPUTS:
        raise ConfigurationError(f"unknown output {spec.output!r}; outputs are {list(OUTPUTS)}")
    if not spec.terms:
        raise ConfigurationError(f"{spec.output}: no regressors")
    for t in spec.terms:
        for sig, lag, power in t.parts:
            if sig not in SIGNALS:
                raise ConfigurationError(f"{spec.output}: unknown signal {sig!r} in regressor {t}; "
                                         f"signals are {list(SIGNALS)}")
            if lag < 0 or (sig == spec.output and lag < 1):
                raise ConfigurationError(f"{spec.output}: regressor {t} is not known at estimation time "
                                         f"(the output itself needs lag >= 1; inputs and other outputs lag >= 0)")
            if power not in (1, -1) or (power < 0 and sig != "vx"):
                raise ConfigurationError(f"{spec.output}: regressor {t}: only vx may divide (and powers are "
                                         "+1 or -1)")
        if not t.plain and spec.output in {sig for sig, _, _ in t.parts}:
            raise ConfigurationError(f"{spec.output}: regressor {t}: a product or absolute term may not contain "
                                     "the output itself (its own lags stay plain, so that its dynamics stay "
                                     "checkable)")
    if len(set(spec.terms)) != len(spec.terms):
        raise ConfigurationError(f"{spec.output}: a regressor is listed twice")
    if spec.split_terms is not None and any(not 0 <= i < len(spec.terms) for i in spec.split_terms):
        raise ConfigurationError(f"{spec.output}: split_terms {spec.split_terms} out of range")
    return spec


def same_tick_outputs(spec: RegressorSpec) -> set[str]:
    """The other outputs whose value of the same tick (lag 0) the spec reads."""
    return {sig for t in spec.terms for sig, lag, _ in t.parts if lag == 0 and sig in OUTPUTS}


def evaluation_order(specs: dict[str, RegressorSpec]) -> list[str]:
    """The order in which the outputs are estimated within a tick: each comes after the outputs whose same-tick
    value it reads (``ay(k)`` in the yaw rate's regressors: the yaw rate comes after ay), except where two or more
    read each other's; among those the one listed first in ``specs`` comes first (:func:`deferred_reads`).

    An output's same-tick value may not be read both by an output estimated before it and by one after it: one
    value of it would have to be two (a :class:`ConfigurationError` says which).
    """
    deps = {o: same_tick_outputs(s) & set(specs) for o, s in specs.items()}
    order, left = [], list(specs)
    while left:  # Kahn's algorithm; where a cycle blocks it, the first listed output goes next
        ready = [o for o in left if deps[o] <= set(order)]
        nxt = ready[0] if ready else left[0]
        order.append(nxt)
        left.remove(nxt)
    for o in order:
        earlier = [e for e in order[:order.index(o)] if o in deps[e]]
        later = [e for e in order[order.index(o) + 1:] if o in deps[e]]
        if earlier and later:
            raise ConfigurationError(f"{o}'s value of the same tick is read by {earlier[0]}, estimated before it, "
                                     f"and by {later[0]}, estimated after it; one of them must use a lag of at "
                                     "least 1")
    return order


def deferred_reads(specs: dict[str, RegressorSpec]) -> dict[str, set[str]]:
    """Per output, the outputs whose same-tick value it reads although they are estimated after it (in a cycle of
    same-tick reads; see :func:`evaluation_order`). While such an output's sensor is out its value of the tick is
    not known yet, and its newest value stands in: the previous tick's, measured or estimated."""
    order = evaluation_order(specs)
    return {o: {d for d in same_tick_outputs(specs[o]) & set(specs) if order.index(d) > order.index(o)}
            for o in order}


def with_deferred_at_previous_tick(spec: RegressorSpec, deferred) -> RegressorSpec:
    """``spec`` with every same-tick factor of a ``deferred`` output read one tick earlier (the stand-in of
    :func:`deferred_reads`); the terms keep their positions."""
    if not deferred:
        return spec

    def earlier(sig: str, lag: int) -> tuple[str, int]:
        return sig, 1 if lag == 0 and sig in deferred else lag
    terms = tuple(Term(*earlier(t.signal, t.lag), tuple((*earlier(s, lag), pw) for s, lag, pw in t.factors),
                       t.absolute) for t in spec.terms)
    return RegressorSpec(spec.output, terms, spec.split_terms)


def resolve_regressors(regressors=DEFAULT_PRESET, drive: str = "fwd") -> dict[str, RegressorSpec]:
    """A preset name (its slips those of the ``drive``), or a mapping ``output -> list of terms`` (or
    ``{"terms": [...], "split": [...]}``), which names its slips itself."""
    out = _resolve(regressors, drive)
    evaluation_order(out)  # no same-tick value read both before and after it is estimated
    return out


def _resolve(regressors, drive):
    if isinstance(regressors, str):
        return preset(regressors, drive)
    if not isinstance(regressors, dict) or not regressors:
        raise ConfigurationError("regressors must be a preset name or a mapping output -> terms")
    out = {}
    for y, spec in regressors.items():
        if isinstance(spec, RegressorSpec):
            out[y] = _validated(spec)
            continue
        split = None
        if isinstance(spec, dict):
            terms = [parse_term(t) for t in _term_list(spec.get("terms", []), f"{y}: terms")]
            if spec.get("split") is not None:
                split_terms = [parse_term(t) for t in _term_list(spec["split"], f"{y}: split")]
                missing = [str(t) for t in split_terms if t not in terms]
                if missing:
                    raise ConfigurationError(f"{y}: split regressors {missing} are not among the terms")
                split = tuple(terms.index(t) for t in split_terms)
        else:
            terms = [parse_term(t) for t in _term_list(spec, str(y))]
        out[y] = _validated(RegressorSpec(str(y), tuple(terms), split))
    return out


def _term_list(terms, what: str) -> list:
    """``terms`` as a list of terms: a list or tuple; a string alone (one term, not in a list) is an error."""
    if isinstance(terms, (list, tuple)):
        return list(terms)
    raise ConfigurationError(f"{what}: the terms must be a list, e.g. [\"vx(k-1)\", \"steer(k)\"], got {terms!r}")


def max_lag(specs: dict[str, RegressorSpec]) -> int:
    return max(s.max_lag for s in specs.values())


def signals_used(specs: dict[str, RegressorSpec]) -> tuple[str, ...]:
    """Every signal the specs read or estimate, in schema order: the columns a drive must have."""
    used = {sig for s in specs.values() for t in s.terms for sig, _, _ in t.parts} | set(specs)
    return tuple(c for c in SIGNALS if c in used)
