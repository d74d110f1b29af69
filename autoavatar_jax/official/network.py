"""The authors' network tensors <-> this project's `ours` parameters, and the network's modules
in the original's NCHW layout and channel order.

The released checkpoint (`dyn_net_*.pth`, a state_dict of the original `DynNet`) holds 70
network tensors: the decoder under `shape_enc_dec.` (weight-normalised linear layers as
`weight_g` (out,1) / `weight_v` (out,in)), the two pose compressors and the UNet under
`dynamics_net.` (OIHW kernels, untied biases (1,C,H,W), bias-free 1x1 skips). Every tensor has
a counterpart of equal size here; only layouts differ, and the order of the UNet's input
channels: the original stacks the derivative maps (oldest first), the pose map, then the height
maps; this project stacks heights, pose, derivatives (`AutoAvatar.features`). The first UNet
block's `conv1` and skip read the input, so their input axis is permuted (`unet_input_order`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from autoavatar_jax.configs import get_config
from autoavatar_jax.model.autoavatar import ModelConfig
from autoavatar_jax.model.decoder import decode, init_decoder
from autoavatar_jax.model.unet import PoseCompressor, UNet

__all__ = ["NetworkModules", "expected_shapes", "from_params", "history_of_unet_inputs", "modules", "network_keys",
           "to_params", "unet_input_order"]

POSE_CHANNELS = 92
DERIVATIVE_CHANNELS = 98
# The original's UNet blocks, in its state_dict's order, and their names here.
_UNET_BLOCKS = (("conv_in", "in_block"), ("conv_down0", "down1"), ("conv_down1", "down2"), ("conv_down2", "down3"),
                ("conv_down3", "down4"), ("conv_up3", "up1"), ("conv_up2", "up2"), ("conv_up1", "up3"),
                ("conv_up0", "up4"))


class _Tensor(NamedTuple):
    """One original tensor: its key, where its counterpart sits in `params['params']`, and the
    layout change between them (`_LAYOUTS`)."""

    key: str
    path: tuple[str, ...]
    layout: str


def _to_kernel(w):  # OIHW -> HWIO
    return np.transpose(w, (2, 3, 1, 0))


def _from_kernel(k):
    return np.transpose(k, (3, 2, 0, 1))


# layout: (original -> ours, ours -> original, our shape -> original shape)
_LAYOUTS: dict[str, tuple[Callable, Callable, Callable]] = {
    "kernel": (_to_kernel, _from_kernel, lambda s: (s[3], s[2], s[0], s[1])),
    "untied_bias": (lambda b: np.transpose(b[0], (1, 2, 0)), lambda b: np.transpose(b, (2, 0, 1))[None],
                    lambda s: (1, s[2], s[0], s[1])),
    "same": (lambda x: x, lambda x: x, lambda s: s),
    "linear": (lambda w: w.T, lambda k: k.T, lambda s: (s[1], s[0])),
    "norm": (lambda g: g[:, 0], lambda g: g[:, None], lambda s: (s[0], 1)),
    "row": (lambda w: w[0], lambda v: v[None], lambda s: (1, s[0])),
    "scalar": (lambda b: b[0], lambda b: np.reshape(b, (1,)), lambda s: (1,)),
}


def _block(prefix: str, path: tuple[str, ...]) -> list[_Tensor]:
    tensors = []
    for conv in ("conv1", "conv2"):
        tensors += [_Tensor(f"{prefix}.{conv}.weight", (*path, conv, "conv", "kernel"), "kernel"),
                    _Tensor(f"{prefix}.{conv}.bias", (*path, conv, "bias"), "untied_bias")]
    return tensors + [_Tensor(f"{prefix}.conv_skip.weight", (*path, "skip", "kernel"), "kernel")]


def _weight_normed(prefix: str, name: str) -> list[_Tensor]:
    return [_Tensor(f"{prefix}.bias", ("decoder", f"{name}_bias"), "same"),
            _Tensor(f"{prefix}.weight_g", ("decoder", f"{name}_scale"), "norm"),
            _Tensor(f"{prefix}.weight_v", ("decoder", name), "linear")]


def _tensors() -> list[_Tensor]:
    """The 70 network tensors in the original state_dict's order."""
    decoder = [*_weight_normed("shape_enc_dec.sdf_mlp.mlp.0", "head"),
               _Tensor("shape_enc_dec.sdf_mlp.mlp.1.weight", ("decoder", "out"), "row"),
               _Tensor("shape_enc_dec.sdf_mlp.mlp.1.bias", ("decoder", "out_bias"), "scalar"),
               *_weight_normed("shape_enc_dec.pts_mlp.mlp.0", "first"),
               *_weight_normed("shape_enc_dec.pts_mlp.mlp.1", "hidden"),
               _Tensor("shape_enc_dec.weights_fc.weight", ("decoder", "pool"), "row"),
               _Tensor("shape_enc_dec.weights_fc.bias", ("decoder", "pool_bias"), "scalar")]
    network = [*_block("dynamics_net.local_pose_conv_block", ("pose_compressor", "block")),
               *_block("dynamics_net.local_pose_vel_conv_block", ("derivative_compressor", "block"))]
    for original, ours in _UNET_BLOCKS:
        network += _block(f"dynamics_net.unet.{original}", ("unet", ours))
    network += [_Tensor("dynamics_net.unet.conv_out.0.weight", ("unet", "out_conv", "kernel"), "kernel"),
                _Tensor("dynamics_net.unet.conv_out.0.bias", ("unet", "out_conv", "bias"), "same")]
    return decoder + network


TENSORS = _tensors()
# The tensors that read the UNet's input, whose input axis follows the channel order.
_READS_UNET_INPUT = ("dynamics_net.unet.conv_in.conv1.weight", "dynamics_net.unet.conv_in.conv_skip.weight")


def network_keys() -> list[str]:
    """The original's 70 network keys, in its state_dict's order."""
    return [t.key for t in TENSORS]


def _paper_model(config: ModelConfig | None) -> ModelConfig:
    config = get_config("paper").model if config is None else getattr(config, "model", config)
    if config.method != "ours" or config.additions is not None:
        raise ValueError(f"the original checkpoint is the paper's method 'ours' without additions; got method "
                         f"{config.method!r} with additions {config.additions}")
    return config


def history_of_unet_inputs(inputs: int, compressed: int = 32) -> int:
    """The history T of a UNet that reads `inputs` channels: T height maps and T + 1
    compressed maps of `compressed` channels, so inputs = (compressed + 1) T + compressed."""
    return (inputs - compressed) // (compressed + 1)


def unet_input_order(history: int, compressed: int = 32) -> np.ndarray:
    """order (T + C (T+1),): our UNet input channel i is the original's channel order[i].
    Ours: T height channels, the pose's C, the T derivatives' C each (oldest first); the
    original's: the derivatives, the pose, the heights."""
    derivatives = history * compressed
    return np.concatenate([derivatives + compressed + np.arange(history),
                           derivatives + np.arange(compressed),
                           np.arange(derivatives)])


def _param_shapes(config: ModelConfig) -> dict:
    """Shapes of `params['params']` of an `AutoAvatar` with this config, without initialising it."""
    s, c = config.uv_resolution, config.compressed_channels

    def shapes(module, channels):
        tree = jax.eval_shape(module.init, jax.random.PRNGKey(0), jnp.zeros((1, s, s, channels)))["params"]
        return jax.tree_util.tree_map(lambda leaf: tuple(leaf.shape), tree)

    decoder = jax.eval_shape(lambda: init_decoder(jax.random.PRNGKey(0), config.feature_channels,
                                                  config.decoder_hidden))
    return {
        "pose_compressor": shapes(PoseCompressor(POSE_CHANNELS, c), POSE_CHANNELS),
        "derivative_compressor": shapes(PoseCompressor(DERIVATIVE_CHANNELS, c), DERIVATIVE_CHANNELS),
        "unet": shapes(UNet(config.unet_input_channels, config.unet_output_channels), config.unet_input_channels),
        "decoder": jax.tree_util.tree_map(lambda leaf: tuple(leaf.shape), decoder),
    }


def _at(tree: dict, path: tuple[str, ...]):
    for name in path:
        tree = tree[name]
    return tree


def expected_shapes(config: ModelConfig | None = None) -> dict[str, tuple[int, ...]]:
    """The original's network key -> shape for a model config (default: the `paper`
    preset's, UV 256, 3 history frames): what a checkpoint must hold to load."""
    shapes = _param_shapes(_paper_model(config))
    return {t.key: tuple(_LAYOUTS[t.layout][2](_at(shapes, t.path))) for t in TENSORS}


def to_params(state_dict: dict, config: ModelConfig | None = None) -> dict:
    """The `Avatar.params` tree {'params': {...}} of the original's state_dict (key -> array;
    any keys besides the 70 network tensors, such as the body's and the UV raster's buffers,
    are ignored). config: the model to load into (default: the `paper` preset's model,
    method 'ours'). A ValueError names the first network key that is missing or whose shape
    is not the model's, with both shapes."""
    config = _paper_model(config)
    expected = expected_shapes(config)
    order = unet_input_order(config.history, config.compressed_channels)
    params: dict = {}
    for tensor in TENSORS:
        if tensor.key not in state_dict:
            raise ValueError(f"the checkpoint has no tensor '{tensor.key}' (expected shape {expected[tensor.key]}); "
                             "it is not a state_dict of the original DynNet at the auto-regressive stage")
        value = np.asarray(state_dict[tensor.key])
        if value.shape != expected[tensor.key]:
            raise ValueError(
                f"'{tensor.key}' has shape {value.shape}, the model (UV {config.uv_resolution}, {config.history} "
                f"history frames) expects {expected[tensor.key]}: the checkpoint was trained with other settings")
        if tensor.key in _READS_UNET_INPUT:
            value = value[:, order]
        node = params
        for name in tensor.path[:-1]:
            node = node.setdefault(name, {})
        node[tensor.path[-1]] = jnp.asarray(_LAYOUTS[tensor.layout][0](value), jnp.float32)
    return {"params": params}


def from_params(params: dict) -> dict[str, np.ndarray]:
    """The original's 70 network tensors (key -> float32 array, its layouts and key order)
    of an `ours` model's `Avatar.params` tree: the inverse of `to_params`."""
    tree = params["params"]
    inputs = _at(tree, ("unet", "in_block", "conv1", "conv", "kernel")).shape[2]
    compressed = _at(tree, ("pose_compressor", "block", "skip", "kernel")).shape[3]
    inverse = np.argsort(unet_input_order(history_of_unet_inputs(inputs, compressed), compressed))
    state = {}
    for tensor in TENSORS:
        value = _LAYOUTS[tensor.layout][1](np.asarray(_at(tree, tensor.path), np.float32))
        if tensor.key in _READS_UNET_INPUT:
            value = value[:, inverse]
        state[tensor.key] = np.ascontiguousarray(value)
    return state


@dataclasses.dataclass(frozen=True)
class NetworkModules:
    """The network's parts in the original's layout (NCHW) and channel order:

    unet(x (B, T + 32 (T+1), S, S)) -> (B, 64, S, S), after the tanh; the input's channels as
        the original stacks them: derivative maps (oldest first), pose map, height maps;
    pose_compressor(x (B, 92, H, W)) -> (B, 32, H, W);
    derivative_compressor(x (B, 98, H, W)) -> (B, 32, H, W);
    decoder(geometry (M, K, 2), features (M, K, 64)) -> SDF (M,), geometry holding each
        neighbour's (cosine, distance) as the original's decoder reads them.
    """

    unet: Callable
    pose_compressor: Callable
    derivative_compressor: Callable
    decoder: Callable


def _nchw(apply: Callable) -> Callable:
    return lambda x: jnp.moveaxis(apply(jnp.moveaxis(jnp.asarray(x, jnp.float32), 1, -1)), -1, 1)


def modules(params: dict, config: ModelConfig | None = None) -> NetworkModules:
    """The `NetworkModules` of an `ours` model's params (`to_params`'s, or a trained run's),
    each jit-compiled; config as for `to_params`."""
    config = _paper_model(config)
    tree = params["params"]
    c = config.compressed_channels
    order = jnp.asarray(unet_input_order(config.history, c))
    unet = UNet(config.unet_input_channels, config.unet_output_channels)
    pose = PoseCompressor(POSE_CHANNELS, c)
    derivative = PoseCompressor(DERIVATIVE_CHANNELS, c)

    def decoder(geometry, features):
        geometry = jnp.asarray(geometry, jnp.float32)
        if geometry.shape[-1] != 2 or features.shape[:-1] != geometry.shape[:-1]:
            raise ValueError(f"decoder takes geometry (M,K,2) and features (M,K,C), got {geometry.shape} and "
                             f"{features.shape}")
        return decode(tree["decoder"], jnp.asarray(features, jnp.float32), geometry[..., 1], geometry[..., 0])

    return NetworkModules(
        unet=jax.jit(_nchw(lambda x: unet.apply({"params": tree["unet"]}, x[..., order]))),
        pose_compressor=jax.jit(_nchw(lambda x: pose.apply({"params": tree["pose_compressor"]}, x))),
        derivative_compressor=jax.jit(_nchw(lambda x: derivative.apply({"params": tree["derivative_compressor"]}, x))),
        decoder=jax.jit(decoder),
    )
