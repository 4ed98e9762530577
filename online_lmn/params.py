"""Hyperparameters are ``__init__``'s keyword arguments, stored as given (scikit-learn's and river's convention):
``get_params`` / ``set_params`` / ``clone`` read them off the signature, so no class lists them twice.

A class states what each may be in ``_parameter_constraints`` (scikit-learn's name for the same table), with
:class:`Interval` and :class:`Options`; :meth:`Hyperparameters._validate_params` checks them all, with one message
shape, where the class asks for it (``fit``, ``reset``, ``set_params``).
"""

from __future__ import annotations

import inspect
import math
import numbers
from dataclasses import dataclass

from .exceptions import ConfigurationError

__all__ = ["Hyperparameters", "Interval", "Options"]


@dataclass(frozen=True)
class Interval:
    """A real number between ``low`` and ``high`` (None: unbounded); ``closed`` is "both", "left", "right" or
    "neither"."""

    low: float | None = None
    high: float | None = None
    closed: str = "both"
    integer: bool = False  #: whole numbers only (an int or a numpy integer, not a float); never a bool or a string

    def __contains__(self, v) -> bool:
        if isinstance(v, bool) or not isinstance(v, numbers.Integral if self.integer else numbers.Real):
            return False  # (a string of digits is no number, and a bool no count)
        try:
            v = float(v)
        except (TypeError, ValueError):
            return False
        if math.isnan(v):
            return False
        left, right = self.closed in ("both", "left"), self.closed in ("both", "right")
        return ((self.low is None or (v >= self.low if left else v > self.low))
                and (self.high is None or (v <= self.high if right else v < self.high)))

    def __str__(self) -> str:
        lo = "-inf" if self.low is None else f"{self.low:g}"
        hi = "inf" if self.high is None else f"{self.high:g}"
        return (("an integer in " if self.integer else "")
                + ("[" if self.closed in ("both", "left") and self.low is not None else "(") + f"{lo}, {hi}"
                + ("]" if self.closed in ("both", "right") and self.high is not None else ")"))


@dataclass(frozen=True)
class Options:
    """One of a fixed set of values."""

    values: tuple

    def __contains__(self, v) -> bool:
        return any(v == o for o in self.values)

    def __str__(self) -> str:
        return f"one of {list(self.values)}"


def _out_of_range(name: str, value, allowed) -> ConfigurationError:
    plain = isinstance(allowed, Interval) and not allowed.integer
    err = ConfigurationError(f"{name} must be {'in ' if plain else ''}{allowed}, got {value!r}")
    err.parameter = name  # (the command line names its option for it: online_lmn.cli)
    return err


class Hyperparameters:
    _parameter_constraints: dict = {}

    @classmethod
    def _get_param_names(cls) -> list[str]:
        sig = inspect.signature(cls.__init__)
        return sorted(p.name for p in sig.parameters.values()
                      if p.name != "self" and p.kind not in (p.VAR_POSITIONAL, p.VAR_KEYWORD))

    def _validate_params(self) -> None:
        """Every hyperparameter named in ``_parameter_constraints`` lies in its set, or a ConfigurationError says
        which one, what it is and what it may be."""
        for name, allowed in self._parameter_constraints.items():
            value = getattr(self, name)
            if value not in allowed:
                raise _out_of_range(name, value, allowed)

    @classmethod
    def check_params(cls, params: dict, exclude=()) -> None:
        """The names of ``params`` and the values the class declares ranges for, checked without an instance
        (before the work that would build one), with the messages of :meth:`set_params` and ``fit``."""
        valid = [k for k in cls._get_param_names() if k not in exclude]
        for k, v in params.items():
            if k not in valid:
                raise ConfigurationError(f"invalid parameter {k!r} for {cls.__name__}; valid: {valid}")
            allowed = cls._parameter_constraints.get(k)
            if allowed is not None and v not in allowed:
                raise _out_of_range(k, v, allowed)

    def get_params(self, deep: bool = True) -> dict:
        """The hyperparameters, as given to ``__init__``."""
        return {k: getattr(self, k) for k in self._get_param_names()}

    def set_params(self, **params):
        valid = self._get_param_names()
        for k, v in params.items():
            if k not in valid:
                raise ConfigurationError(f"invalid parameter {k!r} for {type(self).__name__}; valid: {valid}")
            setattr(self, k, v)
        return self

    def clone(self):
        """A fresh, unfitted instance with the same hyperparameters."""
        return type(self)(**self.get_params())

    def __repr__(self) -> str:
        args = ", ".join(f"{k}={v!r}" for k, v in self.get_params().items())
        return f"{type(self).__name__}({args})"
