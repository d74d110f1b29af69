import pytest

from autoavatar_jax.body.synthetic import synthetic_body


@pytest.fixture(scope="session")
def synthetic():
    """The default synthetic body (model, layout), built once per test session."""
    return synthetic_body()
