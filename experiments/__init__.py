"""The paper's experiments as commands: `python -m experiments.dfaust` (data, training,
evaluation, report) and `python -m experiments.animate` (renders of trained runs)."""

from autoavatar_jax.host import keep_freed_host_memory

# As the package loads, before numpy and jax start their threads (autoavatar_jax.host).
keep_freed_host_memory()
