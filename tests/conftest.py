"""Fixtures shared by the test modules."""

import pytest

from bayes_rheo.cli import BUNDLED_DATA
from bayes_rheo.io.datasets import load_datasets


@pytest.fixture(scope="session")
def bundled():
    """The eight bundled datasets."""
    return load_datasets([BUNDLED_DATA])
