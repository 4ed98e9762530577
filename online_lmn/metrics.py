"""Error measures of the seed paper (eqs. 15-17)."""

from __future__ import annotations

import numpy as np

__all__ = ["rmse", "nmse", "score_outputs", "MIN_SCORED_ROWS"]

MIN_SCORED_ROWS = 10
"""A score needs at least this many estimated rows (after a model's initial conditions): fewer give an RMSE of
noise and an NMSE of a variance of almost nothing (one row: 0, so NMSE inf)."""


def _pair(y, y_hat):
    y = np.asarray(y, dtype=float).ravel()
    y_hat = np.asarray(y_hat, dtype=float).ravel()
    if y.shape != y_hat.shape:
        raise ValueError(f"y and y_hat differ in length: {y.shape[0]} vs {y_hat.shape[0]}")
    ok = np.isfinite(y) & np.isfinite(y_hat)
    return y[ok], y_hat[ok]


def rmse(y, y_hat) -> float:
    """Root mean squared error, eq. 15: sqrt(mean((y - y_hat)^2)); rows where either is NaN are left out."""
    y, y_hat = _pair(y, y_hat)
    return float(np.sqrt(np.mean((y - y_hat) ** 2))) if y.size else float("nan")


def nmse(y, y_hat) -> float:
    """Normalised mean squared error, eqs. 16-17: sum((y - y_hat)^2) / sum((y - mean(y))^2)."""
    y, y_hat = _pair(y, y_hat)
    if not y.size:
        return float("nan")
    den = float(np.sum((y - y.mean()) ** 2))
    return float(np.sum((y - y_hat) ** 2) / den) if den > 0 else float("inf")


def score_outputs(measured: dict, estimated: dict) -> dict:
    """RMSE, NMSE, the number of scored rows and the largest |estimate| among them, for each output name present in
    both mappings."""
    out = {}
    for name, y in measured.items():
        if name not in estimated:
            continue
        yy, yh = _pair(y, estimated[name])
        out[name] = {"rmse": rmse(yy, yh), "nmse": nmse(yy, yh), "n": int(yy.size),
                     "max_abs": float(np.abs(yh).max()) if yh.size else float("nan")}
    return out
