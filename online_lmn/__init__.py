"""online_lmn: local model networks for vehicle-dynamics identification, offline (HBT) and online (RLS).

The numeric core (:mod:`~online_lmn.network`, :mod:`~online_lmn.hbt`, :mod:`~online_lmn.wls`,
:mod:`~online_lmn.regressors`, :mod:`~online_lmn.metrics`) is numpy only; data files, CAN, CLI and plots are edges.

The names below are loaded on first use (PEP 562): ``import online_lmn.canbus`` or ``lmn-replay`` do not pay for
scikit-learn, matplotlib or the identification code they do not need.
"""

from importlib import import_module

from .exceptions import (BusError, ConfigurationError, ConstantSignalWarning, DataValidationError, DriveAxleWarning,
                         LMNError, LMNWarning, ModelFileError, NotFittedError, ShortDataWarning)

__version__ = "0.1.0"

_LAZY = {
    "load_default_dataset": "datasets", "LMNRegressor": "estimator", "HBTHistory": "hbt", "fit_hbt": "hbt",
    "VehicleIdentifier": "identifier", "nmse": "metrics", "rmse": "metrics", "LocalModelNetwork": "network",
    "Flags": "online", "OnlineIdentifier": "online", "OutputEstimate": "online", "INPUTS": "schema",
    "OUTPUTS": "schema", "read_drive_csv": "schema", "validate_drive": "schema", "write_drive_csv": "schema",
    "NOISE_STD": "simulator", "simulate": "simulator",
}

__all__ = sorted(_LAZY) + ["LMNError", "DataValidationError", "ModelFileError", "NotFittedError",
                           "ConfigurationError", "BusError", "LMNWarning", "ShortDataWarning", "ConstantSignalWarning",
                           "DriveAxleWarning", "__version__"]


def __getattr__(name: str):
    if name in _LAZY:
        value = getattr(import_module(f".{_LAZY[name]}", __name__), name)
        globals()[name] = value  # once loaded, a plain attribute
        return value
    raise AttributeError(f"module 'online_lmn' has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(__all__))
