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


@pytest.fixture(scope="session")
def tiny_cache(tmp_path_factory, small_body):
    """A prepared cache of a tiny synthetic subject: 3 sequences of 8 frames, coarse body."""
    from autoavatar_jax.data.prepare import prepare_cache
    from autoavatar_jax.data.synthetic4d import generate_subject

    root = tmp_path_factory.mktemp("tiny-subject")
    sequences = ["jumping_jacks", "chicken_wings", "one_leg_jump"]
    generate_subject(root / "data", frames=8, sequences=sequences, body=small_body, show_progress=False)
    prepare_cache(root / "data", "90001", root / "cache", preset="quick", show_progress=False)
    return root / "cache"
