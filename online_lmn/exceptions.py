"""Exceptions raised by online_lmn.

One tree, rooted at :class:`LMNError`; each leaf also inherits the matching standard-library type, so callers
can catch either::

    LMNError
     +-- DataValidationError (ValueError)   a drive table breaks the schema (names column and row)
     +-- ModelFileError (ValueError)        a model or state file is corrupt, of another version or kind
     +-- NotFittedError (AttributeError)    predict before fit
     +-- ConfigurationError (ValueError)    an invalid hyperparameter, preset or signal map
     +-- BusError (RuntimeError)            wraps python-can / cantools failures at the CAN edge

and one of warnings, rooted at :class:`LMNWarning` (a ``UserWarning``)::

    LMNWarning
     +-- ShortDataWarning                   a fit had fewer rows than its networks' parameters need
     +-- ConstantSignalWarning              a signal the networks read never changed over the training rows
     +-- DriveAxleWarning                   the slips say another axle drives the car than the model's ``drive``
"""

from __future__ import annotations


class LMNError(Exception):
    """Root of every error online_lmn raises on purpose."""


class DataValidationError(LMNError, ValueError):
    """A drive table does not follow the schema; the message names the column and row at fault."""


class ModelFileError(LMNError, ValueError):
    """A model or state file cannot be loaded; the message names the file and the problem."""


class NotFittedError(LMNError, AttributeError):
    """An estimator was used before ``fit``."""


class ConfigurationError(LMNError, ValueError):
    """An invalid hyperparameter, regressor preset or signal map."""


class BusError(LMNError, RuntimeError):
    """A CAN bus or DBC operation failed (wraps python-can and cantools errors)."""


class LMNWarning(UserWarning):
    """Root of every warning online_lmn issues: the call did its work, but the result deserves a look."""


class ShortDataWarning(LMNWarning):
    """A fit had fewer rows than :data:`online_lmn.hbt.MIN_SAMPLES_PER_PARAMETER` per parameter of a network's local
    model: the model is fitted (a tiny ridge keeps the least squares solvable), but poorly determined, and its
    hold-out short."""


class ConstantSignalWarning(LMNWarning):
    """A signal the networks read (an input, or an output) has one value over every training row: the fit cannot
    tell how the outputs depend on it, and a constant output's plausibility envelope is that value widened by a little
    (:func:`online_lmn.envelope.output_bounds`): estimates beyond it are saturated and flagged implausible."""


class DriveAxleWarning(LMNWarning):
    """The training drives' slips say that another axle drives the car than the one the model reads as driven
    (``drive``): under traction the other axle's slips follow the acceleration much more
    (:func:`online_lmn.schema.warn_if_other_axle`). A front-wheel-drive model of a rear-wheel-drive car reads its
    undriven wheels' slips, which carry no traction, and its vx network learns little."""
