import numpy as np
import pytest

import online_lmn


@pytest.fixture(scope="session")
def default_df():
    return online_lmn.load_default_dataset()


@pytest.fixture(scope="session")
def train_test(default_df):
    from online_lmn.studies import split_train_test
    return split_train_test(default_df)


@pytest.fixture(scope="session")
def fitted_paper(train_test):
    return online_lmn.VehicleIdentifier("paper").fit(train_test[0])


@pytest.fixture(scope="session")
def fitted_extended(train_test):
    return online_lmn.VehicleIdentifier("extended").fit(train_test[0])


@pytest.fixture(scope="session")
def fitted_extended_unmirrored(train_test):
    """The default fit on the drive alone (no mirror image, online_lmn.mirror)."""
    return online_lmn.VehicleIdentifier("extended", mirror=False).fit(train_test[0])


@pytest.fixture
def rng():
    return np.random.default_rng(12345)


def cli_drive_and_model(folder, rows: int, seed: int, *fit_args):
    """``folder/drive.csv`` simulated and ``folder/model.json`` fitted on it, through the CLI itself."""
    from online_lmn.cli import main
    assert main(["simulate", "-n", str(rows), "--seed", str(seed), "-o", str(folder / "drive.csv")]) == 0
    assert main(["fit", str(folder / "drive.csv"), "-o", str(folder / "model.json"), *fit_args]) == 0
    return folder


def write_can_log(path, frames):
    """``frames`` written by python-can's own writer for ``path``'s suffix (.asc, .blf, .log, .csv, ...)."""
    import can
    with can.Logger(str(path)) as logger:
        for f in frames:
            logger.on_message_received(f)
    return path
