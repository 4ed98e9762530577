"""online_lmn: local model networks for vehicle-dynamics identification, offline (HBT) and online (RLS).

The numeric core (:mod:`~online_lmn.network`, :mod:`~online_lmn.hbt`, :mod:`~online_lmn.wls`,
:mod:`~online_lmn.regressors`, :mod:`~online_lmn.metrics`) is numpy only; data files, CAN, CLI and plots are edges.
"""

from .datasets import load_default_dataset
from .estimator import LMNRegressor
from .exceptions import (BusError, ConfigurationError, DataValidationError, LMNError, ModelFileError,
                         NotFittedError)
from .hbt import HBTHistory, fit_hbt
from .identifier import VehicleIdentifier
from .metrics import nmse, rmse
from .network import LocalModelNetwork
from .online import Flags, OnlineIdentifier, OutputEstimate
from .schema import INPUTS, OUTPUTS, read_drive_csv, validate_drive, write_drive_csv
from .simulator import NOISE_STD, simulate

__version__ = "0.1.0"

__all__ = ["simulate", "NOISE_STD", "load_default_dataset", "LocalModelNetwork", "fit_hbt", "HBTHistory",
           "LMNRegressor", "VehicleIdentifier", "OnlineIdentifier", "OutputEstimate", "Flags", "rmse", "nmse",
           "INPUTS", "OUTPUTS", "validate_drive",
           "read_drive_csv", "write_drive_csv", "LMNError", "DataValidationError", "ModelFileError",
           "NotFittedError", "ConfigurationError", "BusError", "__version__"]
