"""Hyperparameters are ``__init__``'s keyword arguments, stored as given (scikit-learn's and river's convention):
``get_params`` / ``set_params`` / ``clone`` read them off the signature, so no class lists them twice."""

from __future__ import annotations

import inspect

from .exceptions import ConfigurationError

__all__ = ["Hyperparameters"]


class Hyperparameters:
    @classmethod
    def _get_param_names(cls) -> list[str]:
        sig = inspect.signature(cls.__init__)
        return sorted(p.name for p in sig.parameters.values()
                      if p.name != "self" and p.kind not in (p.VAR_POSITIONAL, p.VAR_KEYWORD))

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
