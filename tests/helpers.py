"""Small helpers shared by the test modules."""

import contextlib
import functools

import jax
import numpy as np

# A test's own programs (references, initialisations, gradients to compare) run once or a few
# times, so they are compiled by LLVM at -O0: half the compile time of -O1, the code slower
# (docs/experiments.md, section 6). The project's programs keep their optimisation. Only for a
# jit called from Python: XLA takes compiler options for a whole program, not a nested one.
jit_once = functools.partial(jax.jit, compiler_options={"xla_backend_optimization_level": 0})


def perturbed(params, seed: int, scale: float):
    """params with every leaf moved by scale * N(0, 1) noise, so zero-initialised layers pass
    their inputs on. Drawn and added in numpy: a JAX draw or addition per leaf shape would
    compile a program each."""
    rng = np.random.default_rng(seed)
    return jax.tree_util.tree_map(
        lambda x: jax.device_put(np.asarray(x) + (scale * rng.standard_normal(x.shape)).astype(x.dtype)), params)


def count_writes(monkeypatch, module) -> list:
    """Records the path of every file that `module` writes through its `atomic_path` (every
    writer of the project goes through `files.atomic_path`, so pass `autoavatar_jax.files`);
    returns the growing list."""
    writes = []
    real_atomic_path = module.atomic_path

    @contextlib.contextmanager
    def counted(path):
        writes.append(str(path))
        with real_atomic_path(path) as temporary:
            yield temporary

    monkeypatch.setattr(module, "atomic_path", counted)
    return writes
