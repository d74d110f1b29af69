import pytest

from autoavatar_jax.body.synthetic import synthetic_body


@pytest.fixture(scope="session")
def synthetic():
    """The default synthetic body (model, layout), built once per test session."""
    return synthetic_body()


@pytest.fixture(scope="session")
def small_body():
    """A coarse synthetic body (about 2500 vertices) for tests that write 4D data."""
    return synthetic_body(num_vertices=2500, voxel_size=0.008)
