"""The embedded default data set and drive files.

``default.csv.gz`` was made by ``online_lmn.simulate(2500, seed=0, scenario="default")`` (see
:mod:`online_lmn.simulator`), written with round-trip floats; ``default.json`` beside it holds its metadata
(noise standard deviations, generator, seed). Regenerate with ``python -m online_lmn.datasets``.
"""

from __future__ import annotations

import json
from importlib import resources

import pandas as pd

from .schema import validate_drive, write_drive_csv

__all__ = ["load_default_dataset", "DEFAULT_SEED", "DEFAULT_SAMPLES"]

DEFAULT_SEED = 0
DEFAULT_SAMPLES = 2500


def load_default_dataset() -> pd.DataFrame:
    """The embedded default drive: 2500 rows at 10 Hz of moderate driving, like the paper's data set.

    ``df.attrs["noise_std"]`` gives the standard deviation of the sensor noise on each output.

    Examples
    --------
    >>> df = load_default_dataset()
    >>> len(df), df.attrs["noise_std"]["ay"]
    (2500, 0.05)
    """
    root = resources.files("online_lmn") / "data"
    with resources.as_file(root / "default.csv.gz") as path:
        df = pd.read_csv(path, compression="gzip")
    meta = json.loads((root / "default.json").read_text(encoding="utf-8"))
    df = validate_drive(df, source="default data set")
    df.attrs.update(meta)
    return df


def _regenerate() -> None:  # pragma: no cover - maintenance
    from pathlib import Path

    from .simulator import simulate

    df = simulate(DEFAULT_SAMPLES, seed=DEFAULT_SEED, scenario="default")
    out = Path(__file__).with_name("data")
    write_drive_csv(df, out / "default.csv.gz")
    meta = dict(df.attrs)
    meta["generator"] = f"online_lmn.simulate({DEFAULT_SAMPLES}, seed={DEFAULT_SEED}, scenario='default')"
    (out / "default.json").write_text(json.dumps(meta, indent=1) + "\n", encoding="utf-8")


if __name__ == "__main__":  # pragma: no cover
    _regenerate()
