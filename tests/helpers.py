"""Small helpers shared by the test modules."""

import jax
import numpy as np


def perturbed(params, seed: int, scale: float):
    """params with every leaf moved by scale * N(0, 1) noise, so zero-initialised layers pass
    their inputs on. The noise is drawn with numpy: one JAX draw per leaf shape would compile
    a random kernel each."""
    rng = np.random.default_rng(seed)
    return jax.tree_util.tree_map(lambda x: x + (scale * rng.standard_normal(x.shape)).astype(x.dtype), params)
