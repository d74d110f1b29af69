"""Data parallelism: one `Mesh` over the visible devices with a single axis, `batch`.

Training splits its windows along it and evaluation its rollout starts; parameters, optimiser
state and data are replicated. The computation follows the data: the jitted step constrains
its batch of window keys to the axis, so every device draws and differentiates its own
windows, and XLA reduces the gradient across devices. Nothing else changes with the device
count, so a run on one device and on several compute the same update to float tolerance.

With several hosts, `jax.distributed.initialize()` (the train CLI's --distributed) makes
`jax.devices()` every host's devices, and the mesh spans them all.
"""

from __future__ import annotations

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

BATCH_AXIS = "batch"


def is_main_process() -> bool:
    """Whether this process writes a run's files: the first one of a multi-host run (every
    process computes the same metrics), the only one otherwise."""
    return jax.process_index() == 0


def data_mesh(devices: int | None = None) -> Mesh:
    """A one-axis mesh over the first `devices` of `jax.devices()` (default: all of them)."""
    available = jax.devices()
    count = len(available) if devices is None else devices
    if not isinstance(count, int) or not 1 <= count <= len(available):
        raise ValueError(f"devices must be between 1 and the {len(available)} visible "
                         f"{available[0].platform} devices, got {devices}")
    return Mesh(np.array(available[:count]), (BATCH_AXIS,))


def check_batch(batch: int, mesh: Mesh) -> None:
    """Refuses a batch of windows that the mesh's devices cannot share evenly."""
    if batch % mesh.size:
        raise ValueError(
            f"train.batch = {batch} windows cannot be split evenly over {mesh.size} devices: use a "
            f"multiple of {mesh.size} (--set train.batch=N) or fewer devices (--devices)"
        )


def replicate(tree, mesh: Mesh):
    """Every array leaf of `tree` on every device of `mesh`. On a one-device mesh the arrays
    are committed to that device, as jit's outputs are, so the first step compiles once. With
    several processes each passes its own, equal, copy."""
    if mesh.size == 1:
        return jax.device_put(tree, mesh.devices.flat[0])
    sharding = NamedSharding(mesh, PartitionSpec())
    if jax.process_count() == 1:
        return jax.device_put(tree, sharding)

    def put(leaf):
        host = np.asarray(leaf)
        return jax.make_array_from_callback(host.shape, sharding, lambda index: host[index])

    return jax.tree_util.tree_map(put, tree)


def shard_leading(tree, mesh: Mesh):
    """Every array leaf of `tree` split along its leading axis (a multiple of mesh.size) over
    `mesh`'s devices (one process)."""
    return jax.device_put(tree, NamedSharding(mesh, PartitionSpec(BATCH_AXIS)))
