"""Session-scoped synthetic datasets for the data tests (see synthetic.py)."""

import pytest

from tests.data.synthetic import LENGTHS, write_synthetic


@pytest.fixture(scope="session")
def dataset(tmp_path_factory):
    """5 episodes, T 20-30, one camera 'top', 32x32, with backgrounds."""
    d = tmp_path_factory.mktemp("ds1")
    write_synthetic(d, LENGTHS)
    return d


@pytest.fixture(scope="session")
def dataset2(tmp_path_factory):
    """4 episodes, two cameras ('top', 'angle'), 24x32."""
    d = tmp_path_factory.mktemp("ds2")
    write_synthetic(d, (22, 25, 20, 28), cameras=("top", "angle"), size=(24, 32))
    return d
