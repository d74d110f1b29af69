"""The paper's experiments as commands: `python -m experiments.dfaust` (data, training,
evaluation, report) and `python -m experiments.animate` (renders of trained runs)."""
