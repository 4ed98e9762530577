"""NARX regressors: which lagged signals feed each output's network.

A term is a signal and a lag: ``("vx", 1)`` is vx(k-1). Inputs (slips, steering) may have lag 0, since at tick k
they are measured before the outputs are estimated; an output needs lag >= 1 (its value at k is what we estimate).

Presets
-------
``paper``
    Exactly the seed paper's Table 1: for y in (vx, ay, r):
    y(k-1), SFRT(k-1), SFRT(k-2), SFLT(k-1), SFLT(k-2), delta(k-1). All regressors span the partition.
``extended``
    Ours, designed to come as close as we can to the sensor-noise floor:

    - inputs of the current sample (lag 0): at tick k the slips and steering of tick k are on the bus before the
      outputs are estimated, and ay is an *algebraic* function of the current steering (tyre forces act at once);
    - two lags of the own output, and the other outputs' first lags as states (ay depends on vy and r, which the
      past ay and r carry; yaw dynamics couple to ay), so the network sees the vehicle's state rather than having
      to infer it;
    - vx(k-1) as the only partition (scheduling) input of ay and yaw_rate: the bicycle model's coefficients scale
      with 1 / vx, which a local linear model per speed band captures; the other regressors act linearly in each
      band. vx's own network is partitioned on vx(k-1) (drag grows with vx^2) and the slips (tyre curve).
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np

from .exceptions import ConfigurationError
from .schema import INPUTS, OUTPUTS

__all__ = ["Term", "RegressorSpec", "PRESETS", "resolve_regressors", "max_lag", "regressor_matrix"]


@dataclass(frozen=True)
class Term:
    signal: str
    lag: int

    def __str__(self) -> str:
        return f"{self.signal}(k)" if self.lag == 0 else f"{self.signal}(k-{self.lag})"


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
        return max(t.lag for t in self.terms)

    def to_dict(self) -> dict:
        return {"output": self.output, "terms": [[t.signal, t.lag] for t in self.terms],
                "split_terms": list(self.split_terms) if self.split_terms is not None else None}

    @classmethod
    def from_dict(cls, d: dict) -> "RegressorSpec":
        return _validated(cls(d["output"], tuple(Term(str(s), int(lag)) for s, lag in d["terms"]),
                              tuple(int(i) for i in d["split_terms"]) if d.get("split_terms") is not None
                              else None))


def _t(*pairs) -> tuple[Term, ...]:
    return tuple(Term(s, lag) for s, lag in pairs)


def _paper(y: str) -> RegressorSpec:
    # Table 1: y(k-1), SFRT(k-1), SFRT(k-2), SFLT(k-1), SFLT(k-2), delta(k-1)
    return RegressorSpec(y, _t((y, 1), ("slip_fr", 1), ("slip_fr", 2), ("slip_fl", 1), ("slip_fl", 2),
                               ("steer", 1)))


PRESETS: dict[str, dict[str, RegressorSpec]] = {
    "paper": {y: _paper(y) for y in OUTPUTS},
    "extended": {
        "vx": RegressorSpec("vx", _t(("vx", 1), ("vx", 2), ("slip_fl", 0), ("slip_fl", 1), ("slip_fr", 0),
                                     ("slip_fr", 1), ("yaw_rate", 1), ("ay", 1)), split_terms=(0, 2, 4)),
        "ay": RegressorSpec("ay", _t(("vx", 1), ("ay", 1), ("ay", 2), ("yaw_rate", 1), ("yaw_rate", 2),
                                     ("steer", 0), ("steer", 1), ("steer", 2)), split_terms=(0,)),
        "yaw_rate": RegressorSpec("yaw_rate", _t(("vx", 1), ("yaw_rate", 1), ("yaw_rate", 2), ("ay", 1),
                                                 ("steer", 0), ("steer", 1), ("steer", 2), ("slip_fl", 0),
                                                 ("slip_fr", 0)), split_terms=(0,)),
    },
}

_TERM_RE = re.compile(r"^\s*([A-Za-z_][A-Za-z0-9_]*)\s*\(\s*k\s*(?:-\s*(\d+))?\s*\)\s*$")


def parse_term(term) -> Term:
    """``"vx(k-1)"``, ``"steer(k)"``, ``("vx", 1)`` or a :class:`Term`."""
    if isinstance(term, Term):
        return term
    if isinstance(term, str):
        m = _TERM_RE.match(term)
        if not m:
            raise ConfigurationError(f"cannot read regressor {term!r}: write it as 'signal(k-LAG)' or 'signal(k)'")
        return Term(m.group(1), int(m.group(2) or 0))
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
        if t.signal not in INPUTS + OUTPUTS:
            raise ConfigurationError(f"{spec.output}: unknown signal {t.signal!r} in regressor {t}; "
                                     f"signals are {list(INPUTS + OUTPUTS)}")
        if t.lag < 0 or (t.signal in OUTPUTS and t.lag < 1):
            raise ConfigurationError(f"{spec.output}: regressor {t} is not known at estimation time "
                                     f"(outputs need lag >= 1, inputs lag >= 0)")
    if len(set(spec.terms)) != len(spec.terms):
        raise ConfigurationError(f"{spec.output}: a regressor is listed twice")
    if spec.split_terms is not None and any(not 0 <= i < len(spec.terms) for i in spec.split_terms):
        raise ConfigurationError(f"{spec.output}: split_terms {spec.split_terms} out of range")
    return spec


def resolve_regressors(regressors="paper") -> dict[str, RegressorSpec]:
    """A preset name, or a mapping ``output -> list of terms`` (or ``{"terms": [...], "split": [...]}``)."""
    if isinstance(regressors, str):
        if regressors not in PRESETS:
            raise ConfigurationError(f"unknown regressor preset {regressors!r}; presets are {sorted(PRESETS)}")
        return dict(PRESETS[regressors])
    if not isinstance(regressors, dict) or not regressors:
        raise ConfigurationError("regressors must be a preset name or a mapping output -> terms")
    out = {}
    for y, spec in regressors.items():
        if isinstance(spec, RegressorSpec):
            out[y] = _validated(spec)
            continue
        split = None
        if isinstance(spec, dict):
            terms = [parse_term(t) for t in spec.get("terms", [])]
            if spec.get("split") is not None:
                split_terms = [parse_term(t) for t in spec["split"]]
                missing = [str(t) for t in split_terms if t not in terms]
                if missing:
                    raise ConfigurationError(f"{y}: split regressors {missing} are not among the terms")
                split = tuple(terms.index(t) for t in split_terms)
        else:
            terms = [parse_term(t) for t in spec]
        out[y] = _validated(RegressorSpec(str(y), tuple(terms), split))
    return out


def max_lag(specs: dict[str, RegressorSpec]) -> int:
    return max(s.max_lag for s in specs.values())


def regressor_matrix(signals: dict[str, np.ndarray], spec: RegressorSpec, start: int) -> np.ndarray:
    """Rows k = start..n-1 of the regressors: column j is ``signals[term_j.signal][k - term_j.lag]``."""
    n = len(signals[spec.terms[0].signal])
    cols = [np.asarray(signals[t.signal], dtype=float)[start - t.lag:n - t.lag] for t in spec.terms]
    return np.column_stack(cols) if cols else np.empty((max(n - start, 0), 0))
