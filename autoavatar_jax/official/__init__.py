"""The authors' released checkpoint: reading, mapping and the original's conventions.

    state = official.load_state_dict("dyn_net_097500.pth")   # key -> np.ndarray, no torch
    params = official.to_params(state)                        # the `Avatar.params` tree
    nets = official.modules(params)                           # NCHW, the original's channel order
    official.save_state_dict(official.from_params(params), "exported.pth")

`python -m autoavatar_jax.official import CHECKPOINT --smpl-dir DIR --out RUN` writes a run
directory that evaluation and animation open like a trained one, with the original's
conventions on (`model.official_conventions`).
"""

from autoavatar_jax.official.network import (
    NetworkModules,
    expected_shapes,
    from_params,
    modules,
    network_keys,
    to_params,
    unet_input_order,
)
from autoavatar_jax.official.pth import load_state_dict, save_state_dict

__all__ = ["NetworkModules", "expected_shapes", "from_params", "load_state_dict", "modules", "network_keys",
           "save_state_dict", "to_params", "unet_input_order"]
