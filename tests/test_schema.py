import numpy as np
import pandas as pd
import pytest

from online_lmn import DataValidationError, read_drive_csv, validate_drive, write_drive_csv


@pytest.fixture
def drive(default_df):
    return default_df.iloc[:100].copy()


def test_valid_drive_passes(drive):
    out = validate_drive(drive)
    assert len(out) == 100


def test_missing_column_is_named(drive):
    with pytest.raises(DataValidationError, match=r"missing column\(s\) \['steer'\]"):
        validate_drive(drive.drop(columns="steer"))


@pytest.mark.parametrize("value", [np.nan, np.inf, -np.inf])
def test_nan_and_inf_name_column_and_row(drive, value):
    drive.loc[17, "slip_fr"] = value
    with pytest.raises(DataValidationError, match=r"column 'slip_fr', row 17"):
        validate_drive(drive)


def test_non_numeric_value_names_column_and_row(drive):
    drive["ay"] = drive["ay"].astype(object)
    drive.loc[42, "ay"] = "n/a"
    with pytest.raises(DataValidationError, match=r"column 'ay', row 42: not a number"):
        validate_drive(drive)


def test_non_monotonic_time_names_row(drive):
    drive.loc[30, "t"] = drive.loc[28, "t"]
    with pytest.raises(DataValidationError, match=r"column 't', row 30: time is not strictly increasing"):
        validate_drive(drive)


def test_non_uniform_time_reports_measured_period(drive):
    drive["t"] = np.arange(100) * 0.02  # a 50 Hz log
    with pytest.raises(DataValidationError, match=r"row 1: .*measured median period 0\.02 s"):
        validate_drive(drive)
    d2 = drive.copy()
    d2["t"] = np.arange(100) * 0.1
    d2.loc[60:, "t"] += 0.05  # a gap
    with pytest.raises(DataValidationError, match=r"row 60: .*step at row 60 is 0\.15 s"):
        validate_drive(d2)


def test_too_few_rows(drive):
    with pytest.raises(DataValidationError, match=r"3 rows, but at least 10"):
        validate_drive(drive.iloc[:3], min_rows=10)
    with pytest.raises(DataValidationError, match=r"0 rows, but at least 10"):
        validate_drive(drive.iloc[:0], min_rows=10)
    with pytest.raises(DataValidationError, match=r"^data: no rows$"):  # not "at least 1 are needed"
        validate_drive(drive.iloc[:0])


def test_csv_errors_name_the_file(tmp_path):
    p = tmp_path / "drive.csv"
    pd.DataFrame({"t": [0.0, 0.1]}).to_csv(p, index=False)
    with pytest.raises(DataValidationError, match=r"drive\.csv: missing column"):
        read_drive_csv(p)
    with pytest.raises(DataValidationError, match=r"nope\.csv: cannot read"):
        read_drive_csv(tmp_path / "nope.csv")


def test_drive_csv_round_trips_exactly_in_short_text(tmp_path):
    """Every float reads back bit for bit, each written as the shortest text that does (0.1, not
    0.10000000000000001), so a drive file stays readable."""
    rng = np.random.default_rng(3)
    df = pd.DataFrame({"t": np.arange(200) * 0.1})
    for c in ("slip_fl", "slip_fr", "steer", "vx", "ay", "yaw_rate"):
        df[c] = rng.normal(0, 1e-2, 200) + (10.0 if c == "vx" else 0.0)
    p = tmp_path / "drive.csv"
    write_drive_csv(df, p)
    back = read_drive_csv(p)
    assert np.array_equal(back[list(df.columns)].to_numpy(), df.to_numpy())
    assert p.read_text().splitlines()[2].startswith("0.1,")


@pytest.mark.parametrize("sep, decimal, shown", [(";", ",", "';'"), (";", ".", "';'"), ("\t", ".", "'\\\\t'")])
def test_a_spreadsheet_export_with_another_separator_says_so(tmp_path, drive, sep, decimal, shown):
    """A spreadsheet in a German or French locale exports ';'-separated CSV with decimal commas; it read as one
    column, and the error listed every schema column as missing."""
    path = tmp_path / "export.csv"
    drive.to_csv(path, index=False, sep=sep, decimal=decimal)
    with pytest.raises(DataValidationError, match=f"export.csv: its columns are separated by {shown}, not by commas"):
        read_drive_csv(path)
