"""UV-space UNet and pose compressors of AutoAvatar (flax.linen, NHWC / channels last).

Paper configuration (Sec. 3.4; the layer sizes in docs/architecture.md, "What the paper leaves
out"): UV maps of 256x256, T = 3 history frames. The pose feature map (92 ch) and each of the 3
pose-derivative maps (98 ch, one shared compressor) are compressed to 32 channels by
:class:`PoseCompressor` (a :class:`Block` with 1x1 kernels); with the 3 height channels the UNet
input has ``3 + 4 * 32 = 131`` channels and the UNet produces a 64-channel feature map in (-1, 1).

Every convolution inside a block is an :class:`UntiedConv`: no per-channel bias, but a learned
bias per texel *and* per channel, shape ``(H_out, W_out, C_out)``. The parameter tree therefore
depends on the resolution the model is initialised at; a model initialised at S x S only applies
to S x S inputs (flax reports a shape mismatch otherwise).

Conventions chosen here
-----------------------
* Kernel initialisation: PyTorch's default ``nn.Conv2d`` init, ``kaiming_uniform(a=sqrt(5))``,
  i.e. ``U(-1/sqrt(fan_in), 1/sqrt(fan_in))`` = ``variance_scaling(1/3, "fan_in", "uniform")``
  (the reference implementation is PyTorch). Untied biases are initialised to zero.
* Padding: symmetric ``k // 2`` on each side, as PyTorch's ``padding=k//2``. For stride 1 this is
  identical to ``'SAME'``; for the stride-2 3x3 conv of a down block, TF-style ``'SAME'`` would
  pad (0, 1) and sample the centres 1, 3, 5, ..., one texel off the stride-2 1x1 skip (which
  samples 0, 2, 4, ...); the symmetric (1, 1) padding keeps both on the same texels, like the
  PyTorch original. Output size is ``ceil(H / stride)`` either way.
* Upsampling: bilinear x2 with half-pixel centres, i.e. PyTorch's
  ``F.interpolate(mode="bilinear", align_corners=False)`` (edge texels clamped), which is also
  what ``jax.image.resize(..., "bilinear")`` computes; :func:`upsample2x` uses the equivalent
  fixed 0.75 / 0.25 stencil because it is cheaper than ``jax.image.resize``'s dense matrices.
* Gradients on a CPU: the convolutions' weight gradients and the untied biases' gradients are
  `autoavatar_jax.cpu`'s when its switch is on (by default on the CPU backend), XLA's own
  otherwise; each module's ``cpu_workarounds`` field overrides the default, with the same
  parameters and the same results to float32 rounding.
* The output layer is a 1x1 conv 64 -> out with an ordinary per-channel bias (not untied), weight
  and bias initialised to zero, followed by tanh: the UNet outputs exactly 0 at init. This is the
  reading that reproduces the pinned parameter count (see below).

Parameter count at the paper configuration (S = 256, 131 -> 64); ``conv(k, i, o, R)`` =
``k*k*i*o + R*R*o`` (weights + untied bias at output resolution R), skip = ``i*o``:

=============  ==================================================================  ==========
in  131->64    conv(3,131,131,256) + conv(3,131,64,256) + 131*64                   13,017,809
down1 64->128  conv(3,64,64,256)   + conv(3,64,128,128)  + 64*128                   6,410,240
down2 128->256 conv(3,128,128,128) + conv(3,128,256,64)  + 128*256                  3,620,864
down3 256->256 conv(3,256,256,64)  + conv(3,256,256,32)  + 256*256                  2,555,904
down4 256->256 conv(3,256,256,32)  + conv(3,256,256,16)  + 256*256                  1,572,864
up1 256->256   conv(3,256,256,32)  + conv(3,256,256,32)  + 256*256                  1,769,472
up2 256->256   conv(3,256,256,64)  + conv(3,256,256,64)  + 256*256                  3,342,336
up3 256->128   conv(3,256,128,128) + conv(3,128,128,128) + 256*128                  4,669,440
up4 128->64    conv(3,128,64,256)  + conv(3,64,64,256)   + 128*64                   8,507,392
out 64->64     1x1 weight 64*64 + per-channel bias 64                                   4,160
total                                                                              45,470,481
=============  ==================================================================  ==========

(No output bias would give 45,470,417; an untied output bias 49,664,721.)

:class:`PoseCompressor` (1x1, in -> in -> 32) at 256: ``i*i + i*65536 + i*32 + 32*65536 + i*32``
= 8,140,816 for 92 input channels and 8,535,556 for 98.

Inputs are batched ``(B, H, W, C)``; a single unbatched ``(H, W, C)`` map is also accepted by
:class:`UNet`, :class:`PoseCompressor` and :class:`Block` (a batch axis is added and removed
again, so the output is ``(H, W, C_out)``).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from autoavatar_jax import cpu

__all__ = [
    "UntiedConv",
    "Block",
    "PoseCompressor",
    "UNet",
    "upsample2x",
    "count_params",
    "torch_conv_kernel_init",
]

Array = jax.Array

#: PyTorch's default Conv2d weight init: kaiming_uniform(a=sqrt(5)) == U(+-1/sqrt(fan_in)).
torch_conv_kernel_init = nn.initializers.variance_scaling(1.0 / 3.0, "fan_in", "uniform")

LEAKY_SLOPE = 0.2
#: Number of stride-2 levels in the UNet: resolutions S, S/2, S/4, S/8, S/16.
NUM_LEVELS = 4
RESOLUTION_MULTIPLE = 2**NUM_LEVELS


def count_params(params: Any) -> int:
    """Total number of scalars in a parameter pytree (arrays or ``jax.ShapeDtypeStruct`` s)."""
    return int(sum(math.prod(leaf.shape) for leaf in jax.tree_util.tree_leaves(params)))


def _up2_axis(x: Array, axis: int) -> Array:
    """x2 linear upsampling along ``axis`` with half-pixel centres and clamped edges."""
    n = x.shape[axis]
    take = lambda a, b: jax.lax.slice_in_dim(x, a, b, axis=axis)
    prev = jnp.concatenate([take(0, 1), take(0, n - 1)], axis=axis)  # x[i-1], clamped
    nxt = jnp.concatenate([take(1, n), take(n - 1, n)], axis=axis)  # x[i+1], clamped
    even = 0.75 * x + 0.25 * prev  # output 2i   samples source i - 1/4
    odd = 0.75 * x + 0.25 * nxt  # output 2i+1 samples source i + 1/4
    out = jnp.stack([even, odd], axis=axis + 1)
    return out.reshape(x.shape[:axis] + (2 * n,) + x.shape[axis + 1 :])


def upsample2x(x: Array) -> Array:
    """x2 bilinear upsampling of ``(B, H, W, C)`` maps, half-pixel centres.

    Equals PyTorch ``F.interpolate(x, scale_factor=2, mode="bilinear", align_corners=False)``
    and ``jax.image.resize(x, (B, 2H, 2W, C), "bilinear")`` (tested), but is computed with the
    fixed 0.75 / 0.25 stencil of a x2 upsampling instead of ``jax.image.resize``'s dense
    (2H x H) interpolation matrices, which cost more forward and backward for the same result
    (docs/experiments.md).
    """
    if x.ndim != 4:
        raise ValueError(f"upsample2x expects (B, H, W, C), got shape {x.shape}")
    return _up2_axis(_up2_axis(x, 1), 2)


def _convolution(workarounds: bool) -> Callable:
    """nn.Conv's ``conv_general_dilated``: XLA's own, or `cpu.conv_nhwc` with the workarounds."""
    return cpu.conv_nhwc if workarounds else jax.lax.conv_general_dilated


def _leaky(x: Array) -> Array:
    return nn.leaky_relu(x, negative_slope=LEAKY_SLOPE)


def _batched(fn: Callable[[Array], Array], x: Array) -> Array:
    """Apply ``fn`` (expects (B, H, W, C)) to a batched or a single (H, W, C) map."""
    if x.ndim == 3:
        return fn(x[None])[0]
    if x.ndim != 4:
        raise ValueError(f"expected a (B, H, W, C) or (H, W, C) array, got shape {x.shape}")
    return fn(x)


class UntiedConv(nn.Module):
    """2D convolution with an untied bias: one learned bias per output texel and channel.

    The weight has no per-channel bias; instead a ``bias`` parameter of shape
    ``(H_out, W_out, features)`` is added, with ``H_out = ceil(H / stride)`` inferred at init
    from the input's spatial size. Padding is symmetric ``kernel // 2`` (PyTorch style).
    Kernel init: PyTorch's default (:data:`torch_conv_kernel_init`); bias init: zeros.

    Input ``(B, H, W, C_in)`` -> ``(B, H_out, W_out, features)``.
    ``cpu_workarounds``: whether to use `autoavatar_jax.cpu`'s gradients (None: that module's
    process default, read when the module is traced); the results agree either way.
    """

    features: int
    kernel_size: int = 3
    stride: int = 1
    kernel_init: Callable = torch_conv_kernel_init
    bias_init: Callable = nn.initializers.zeros_init()
    cpu_workarounds: bool | None = None

    @nn.compact
    def __call__(self, x: Array) -> Array:
        workarounds = cpu.workarounds_enabled(self.cpu_workarounds)
        k, s = self.kernel_size, self.stride
        pad = k // 2
        y = nn.Conv(
            self.features,
            (k, k),
            strides=(s, s),
            padding=((pad, pad), (pad, pad)),
            use_bias=False,
            kernel_init=self.kernel_init,
            conv_general_dilated=_convolution(workarounds),
            name="conv",
        )(x)
        h_out, w_out = -(-x.shape[-3] // s), -(-x.shape[-2] // s)
        assert y.shape[-3:-1] == (h_out, w_out), (y.shape, h_out, w_out)
        bias = self.param("bias", self.bias_init, (h_out, w_out, self.features), y.dtype)
        return cpu.add_untied_bias(y, bias) if workarounds else y + bias


class Block(nn.Module):
    """Residual conv block: ``lrelu(conv2(lrelu(conv1(x)))) + skip(x)``.

    * plain: conv1 in->in, conv2 in->out, skip 1x1 in->out (bias-free);
    * ``down``: as plain, but conv2 and the skip have stride 2 (output at half resolution);
    * ``up``: x is first upsampled x2 bilinearly, then conv1 in->out, conv2 out->out, and the
      skip 1x1 in->out is applied to the upsampled input.

    Both convs are :class:`UntiedConv` s with ``kernel x kernel`` kernels.
    ``cpu_workarounds``: whether to use `autoavatar_jax.cpu`'s gradients (None: that module's
    process default, read when the module is traced); the results agree either way.
    """

    features_in: int
    features_out: int
    kernel: int = 3
    down: bool = False
    up: bool = False
    cpu_workarounds: bool | None = None

    @nn.compact
    def __call__(self, x: Array) -> Array:
        if self.down and self.up:
            raise ValueError("a Block cannot be both down and up")
        return _batched(self._forward, x)

    def _forward(self, x: Array) -> Array:
        if x.shape[-1] != self.features_in:
            raise ValueError(
                f"Block expects {self.features_in} input channels, got {x.shape[-1]}"
            )
        if self.up:
            x = upsample2x(x)
            mid = self.features_out
        else:
            mid = self.features_in
        stride = 2 if self.down else 1
        workarounds = cpu.workarounds_enabled(self.cpu_workarounds)
        h = _leaky(UntiedConv(mid, self.kernel, cpu_workarounds=workarounds, name="conv1")(x))
        h = _leaky(UntiedConv(self.features_out, self.kernel, stride=stride, cpu_workarounds=workarounds,
                              name="conv2")(h))
        skip = nn.Conv(
            self.features_out,
            (1, 1),
            strides=(stride, stride),
            padding="VALID",
            use_bias=False,
            kernel_init=torch_conv_kernel_init,
            conv_general_dilated=_convolution(workarounds),
            name="skip",
        )(x)
        return h + skip


class PoseCompressor(nn.Module):
    """1x1 :class:`Block` (in -> in -> ``features_out``) compressing a pose(-derivative) map.

    ``(B, H, W, in_channels)`` -> ``(B, H, W, features_out)``; any resolution.
    ``cpu_workarounds``: whether to use `autoavatar_jax.cpu`'s gradients (None: that module's
    process default, read when the module is traced); the results agree either way.
    """

    in_channels: int
    features_out: int = 32
    cpu_workarounds: bool | None = None

    @nn.compact
    def __call__(self, x: Array) -> Array:
        return Block(self.in_channels, self.features_out, kernel=1, cpu_workarounds=self.cpu_workarounds,
                     name="block")(x)


class UNet(nn.Module):
    """UV-space UNet with untied biases and additive skips (see module docstring).

    ``(B, S, S', in_channels)`` -> ``(B, S, S', out_channels)`` in (-1, 1); also accepts a single
    ``(S, S', in_channels)`` map. ``S`` and ``S'`` must be divisible by 16 (four stride-2 levels);
    the untied biases take the resolution seen at init.
    ``cpu_workarounds``: whether to use `autoavatar_jax.cpu`'s gradients (None: that module's
    process default, read when the module is traced); the results agree either way.
    """

    in_channels: int
    out_channels: int = 64
    down_features: tuple[int, ...] = (64, 128, 256, 256, 256)
    up_features: tuple[int, ...] = (256, 256, 128, 64)
    cpu_workarounds: bool | None = None

    @nn.compact
    def __call__(self, x: Array) -> Array:
        return _batched(self._forward, x)

    def _forward(self, x: Array) -> Array:
        h, w = x.shape[1], x.shape[2]
        m = 2 ** (len(self.down_features) - 1)
        if h % m or w % m:
            raise ValueError(
                f"UNet input resolution {h}x{w} is not supported: height and width must be "
                f"divisible by {m} ({len(self.down_features) - 1} stride-2 levels)"
            )
        if x.shape[-1] != self.in_channels:
            raise ValueError(f"UNet expects {self.in_channels} input channels, got {x.shape[-1]}")
        if len(self.up_features) != len(self.down_features) - 1:
            raise ValueError("need one up block per down block")

        feats = self.down_features
        workarounds = cpu.workarounds_enabled(self.cpu_workarounds)
        y = Block(self.in_channels, feats[0], cpu_workarounds=workarounds, name="in_block")(x)
        skips = [y]  # resolutions S, S/2, S/4, S/8 (the S/16 output is not a skip)
        for i in range(1, len(feats)):
            y = Block(feats[i - 1], feats[i], down=True, cpu_workarounds=workarounds, name=f"down{i}")(y)
            skips.append(y)
        skips.pop()
        f_in = feats[-1]
        for i, f_out in enumerate(self.up_features, start=1):
            y = Block(f_in, f_out, up=True, cpu_workarounds=workarounds, name=f"up{i}")(y)
            y = y + skips.pop()
            f_in = f_out
        y = nn.Conv(
            self.out_channels,
            (1, 1),
            use_bias=True,
            kernel_init=nn.initializers.zeros_init(),
            bias_init=nn.initializers.zeros_init(),
            conv_general_dilated=_convolution(workarounds),
            name="out_conv",
        )(y)
        return jnp.tanh(y)
