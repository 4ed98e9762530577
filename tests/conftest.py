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


@pytest.fixture
def rng():
    return np.random.default_rng(12345)
