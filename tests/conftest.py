"""Session-wide fixtures: the bodies, one tiny synthetic subject, its cache and one tiny
finished experiment that the training, evaluation, experiment and animation tests all read.

XLA's persistent compilation cache points at a directory of this run only: tests that build
the same program from different Python functions (a re-traced jit, another module's wrapper)
then compile it once, and nothing is left behind or read from an earlier run.
"""

import fcntl
import gc
import os
import shutil
import tempfile
from pathlib import Path

from autoavatar_jax.cpu import add_xla_flags, compile_for_short_runs
from autoavatar_jax.host import keep_freed_host_memory

# This process, like a command at its start, sets the allocator before jax's backend starts (autoavatar_jax.host).
keep_freed_host_memory()

# The tests' models are tiny and run a few steps, so compiling is most of their time: they
# compile as the smoke preset does (`cpu.compile_for_short_runs`), and every comparison a test
# makes is between programs built alike.
# Under pytest-xdist each worker gets one core's worth of XLA threads: two workers that each
# ran a two-thread pool on two cores would only take turns. Workers inherit the controller's
# flags, and each flag is added once.
if os.environ.get("PYTEST_XDIST_WORKER"):
    add_xla_flags(["--xla_cpu_multi_thread_eigen=false"], probe=False)
compile_for_short_runs()
# Tracing makes many short-lived objects; at the collector's default thresholds a fifth of
# tracing a training update goes to collections (docs/experiments.md, section 6).
gc.set_threshold(100_000, 50, 100)

import jax  # noqa: E402
import pytest  # noqa: E402
from capsule_body import capsule_body  # noqa: E402

from autoavatar_jax.body.synthetic import synthetic_body  # noqa: E402

SEQUENCES = ["jumping_jacks", "chicken_wings", "one_leg_jump"]
SUBJECT_FRAMES = 12
# The tiny experiment: the smoke preset at the smallest sizes that keep every stage real
# (a UV map of 16, a few hundred points, both training stages, both metrics, the renders).
EXPERIMENT_ARGS = [
    "--preset", "smoke", "--methods", "ours,pose", "--quiet",
    *(arg for assignment in ("train.stage1_steps=3", "train.stage2_steps=2", "model.uv_resolution=16",
                             "train.stage1_points=64,64,32", "train.stage2_points=32,32,16", "evaluation.steps=1,2",
                             "evaluation.every=4", "evaluation.mesh_resolution=32")
      for arg in ("--set", assignment)),
]

# Set by the controller of a pytest-xdist run for its workers, which then share one cache:
# a program that both the tiny experiment and a training test compile is compiled once.
CACHE_VARIABLE = "AUTOAVATAR_TEST_XLA_CACHE"
_own_compilation_cache = None


def pytest_configure(config):
    global _own_compilation_cache
    directory = os.environ.get(CACHE_VARIABLE)
    if directory is None:
        directory = _own_compilation_cache = tempfile.mkdtemp(prefix="autoavatar-xla-cache-")
        os.environ[CACHE_VARIABLE] = directory
    jax.config.update("jax_compilation_cache_dir", directory)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


# Modules that read one expensive session fixture run in one test worker, so that it is made
# once: the tiny experiment, the compiled training steps, the full body. The evaluation tests
# read the tiny cache, which the experiment's worker already holds when it gets to them.
WORKER_GROUPS = {
    "test_animate": "experiment", "test_experiment": "experiment", "test_train": "training", "test_latent": "training",
    "test_data_formats": "full-body", "test_observers": "full-body", "test_synthetic4d": "full-body",
    "test_synthetic_body": "full-body", "test_uv": "full-body",
}
# Handed out in this order, two to each worker to begin with, longest first (measured) so
# that neither worker is left with a long group at the end. The training tests come after
# the tiny experiment has trained: its 'ours' steps are theirs, read from the shared cache.
GROUP_ORDER = ["experiment", "test_autoavatar", "test_sharding", "training", "test_evaluate", "full-body",
               "test_model_features", "test_unet", "test_heights", "test_prepare"]


def pytest_collection_modifyitems(config, items):
    # Every other module is a group of its own: pytest-xdist's loadgroup then hands out whole
    # modules, which keeps each module's tests in their written order in one process.
    def group(item):
        module = item.module.__name__.rsplit(".", 1)[-1]
        return WORKER_GROUPS.get(module, module)

    for item in items:
        item.add_marker(pytest.mark.xdist_group(group(item)))
    rank = {name: i for i, name in enumerate(GROUP_ORDER)}
    items.sort(key=lambda item: rank.get(group(item), len(rank)))


def pytest_unconfigure(config):
    if _own_compilation_cache is not None:
        shutil.rmtree(_own_compilation_cache, ignore_errors=True)


@pytest.fixture(scope="session")
def synthetic():
    """The default built-in body (model, layout), 6890 vertices."""
    return synthetic_body()


@pytest.fixture(scope="session")
def small_body():
    """The capsule mannequin (about 2500 vertices) for tests that write 4D data or train."""
    return capsule_body(num_vertices=2500, voxel_size=0.008)


def _shared_directory(tmp_path_factory, name: str) -> Path:
    """A directory of this run that every pytest-xdist worker sees (their base directories'
    parent), or of this process without xdist."""
    base = tmp_path_factory.getbasetemp()
    return (base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base) / name


def _made_once(directory: Path, make) -> Path:
    """directory, made by make(directory) in the first worker to ask for it. The others wait
    on an OS lock (flock, released if its holder dies) and find it made; if making it failed,
    the next worker tries again."""
    done = directory.with_name(f"{directory.name}.done")
    directory.parent.mkdir(parents=True, exist_ok=True)
    with open(directory.with_name(f"{directory.name}.lock"), "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if not done.exists():
            make(directory)
            done.touch()
    return directory


@pytest.fixture(scope="session")
def tiny_subject(tmp_path_factory, small_body):
    """A DFaust-layout tree of the synthetic subject: 3 sequences of 12 frames, coarse body.
    Made once for all test workers, which only read it."""
    from autoavatar_jax.data.synthetic4d import generate_subject

    def make(root):
        generate_subject(root, frames=SUBJECT_FRAMES, sequences=SEQUENCES, body=small_body, show_progress=False)

    return _made_once(_shared_directory(tmp_path_factory, "tiny-subject") / "data", make)


@pytest.fixture(scope="session")
def tiny_experiment_dir(tmp_path_factory):
    """The tiny experiment's OUT, shared by the workers for its cache; the experiment itself
    runs in one worker (`WORKER_GROUPS`)."""
    directory = _shared_directory(tmp_path_factory, "tiny-experiment")
    directory.mkdir(parents=True, exist_ok=True)
    return directory


@pytest.fixture(scope="session")
def tiny_cache(tiny_subject, tiny_experiment_dir):
    """The smoke-preset cache of the tiny subject, where the tiny experiment expects it. Made
    once for all test workers, which only read it."""
    from autoavatar_jax.data.prepare import prepare_cache

    def make(cache):
        prepare_cache(tiny_subject, "90001", cache, "smoke", show_progress=False)

    return _made_once(tiny_experiment_dir / "cache-smoke", make)


@pytest.fixture(scope="session")
def experiment_args():
    """The command-line arguments of the tiny experiment, less --data-root and --out."""
    return list(EXPERIMENT_ARGS)


@pytest.fixture(scope="session")
def tiny_experiment(tiny_subject, tiny_cache, tiny_experiment_dir):
    """`python -m experiments.dfaust` run to the end on the tiny subject (EXPERIMENT_ARGS):
    trained 'ours' and 'pose' runs in OUT/train, their scores, the report and renders."""
    from experiments import dfaust

    args = ["--data-root", str(tiny_subject), "--out", str(tiny_experiment_dir), *EXPERIMENT_ARGS]
    assert dfaust.main(args) == 0
    return tiny_experiment_dir
