"""The workarounds for XLA:CPU, in one place, behind one switch.

Two operations of the UNet (`autoavatar_jax.model.unet`) are slow in XLA:CPU's own gradients,
so on a CPU their gradients are computed another way, with the same results to float32
rounding (measurements in docs/experiments.md):

* `conv_nhwc`: a convolution whose weight gradient is one (I x O) matrix product per kernel
  tap over the shifted input, because XLA:CPU's weight-gradient convolution runs far below its
  forward convolution's rate;
* `add_untied_bias`: ``y + bias`` whose bias gradient sums the leading axes as a chain of
  additions, because XLA:CPU's library reduction over a short leading axis is slow.

Both forwards are XLA's own ops, so only gradients (training) differ; evaluation runs the same
programs either way. With the workarounds off the UNet calls `jax.lax.conv_general_dilated`
and a plain ``y + bias``, both differentiated by JAX.

The switch is read in one function, `workarounds_enabled`, when a model is traced: the UNet's
modules take a field ``cpu_workarounds: bool | None`` (None: this process's default). The
default is on when JAX's default backend is the CPU and off otherwise; the environment
variable ``AUTOAVATAR_CPU_WORKAROUNDS`` (``1`` on, ``0`` off) overrides it for a process, and
is read at each trace, so set it before the first one: a compiled program keeps the choice it
was traced with. The benchmarks' ``--cpu-workarounds on|off`` flag sets it, so that a GPU run
can be timed with and without the workarounds.

A run that compiles for longer than it computes (the `smoke` preset, the tests) is better
served by XLA compiling faster and running slower: `compile_for_short_runs` sets the XLA flags
`SHORT_RUN_XLA_FLAGS` for the process, before its backend starts. The commands call it for the
`smoke` preset; results agree to float32 rounding.

The host allocator setting (`autoavatar_jax.host`) is a process setting, not part of any
traced program; each command applies it at its start.
"""

from __future__ import annotations

import functools
import os
import subprocess
import sys

import jax
import jax.numpy as jnp

__all__ = [
    "ENVIRONMENT_VARIABLE",
    "WORKAROUNDS_FLAG",
    "add_untied_bias",
    "SHORT_RUN_XLA_FLAGS",
    "add_workarounds_flag",
    "add_xla_flags",
    "compile_for_short_runs",
    "conv_nhwc",
    "workarounds_choice",
    "workarounds_enabled",
]

Array = jax.Array

ENVIRONMENT_VARIABLE = "AUTOAVATAR_CPU_WORKAROUNDS"
_SETTINGS = {"1": True, "0": False}


def workarounds_enabled(override: bool | None = None) -> bool:
    """Whether traced programs use this module's CPU workarounds: `override` when given, else
    ``AUTOAVATAR_CPU_WORKAROUNDS`` (``1`` / ``0``) when set, else whether JAX's default
    backend is the CPU. Raises ValueError naming the variable for any other value."""
    if override is not None:
        return bool(override)
    setting = os.environ.get(ENVIRONMENT_VARIABLE, "")
    if setting:
        if setting not in _SETTINGS:
            raise ValueError(f"{ENVIRONMENT_VARIABLE} must be 1 (CPU workarounds on) or 0 (off), got {setting!r}")
        return _SETTINGS[setting]
    return jax.default_backend() == "cpu"


WORKAROUNDS_FLAG = "--cpu-workarounds"
_FLAG_SETTINGS = {"on": "1", "off": "0"}


def add_workarounds_flag(parser) -> None:
    """Declares WORKAROUNDS_FLAG (``on`` / ``off``) on a benchmark's argparse parser."""
    parser.add_argument(WORKAROUNDS_FLAG, choices=tuple(_FLAG_SETTINGS), default=None,
                        help=f"trace with or without autoavatar_jax.cpu's workarounds (sets {ENVIRONMENT_VARIABLE}; "
                             "default: on for the CPU backend, off otherwise)")


def workarounds_choice(choice: str | None) -> bool:
    """The benchmarks' WORKAROUNDS_FLAG, applied before anything is traced: ``"on"`` or
    ``"off"`` sets ``AUTOAVATAR_CPU_WORKAROUNDS`` to 1 or 0 for this process, None leaves the
    default. Returns whether the workarounds are on, recorded beside the timings."""
    if choice is not None:
        if choice not in _FLAG_SETTINGS:
            raise ValueError(f"{WORKAROUNDS_FLAG} must be one of {', '.join(_FLAG_SETTINGS)}, got {choice!r}")
        os.environ[ENVIRONMENT_VARIABLE] = _FLAG_SETTINGS[choice]
    return workarounds_enabled()


#: LLVM at -O1 instead of XLA:CPU's -O2, and XLA:CPU's older loop emitters instead of its MLIR
#: fusion emitters: the tiny models' programs compile 16-40 % faster (docs/experiments.md).
SHORT_RUN_XLA_FLAGS = ("--xla_backend_optimization_level=1", "--xla_cpu_use_fusion_emitters=false")


def _xla_accepts(flag: str) -> bool:
    # A flag this XLA does not know aborts the process that reads it, so a child tries it first.
    env = {**os.environ, "XLA_FLAGS": flag, "JAX_PLATFORMS": "cpu"}
    probe = subprocess.run([sys.executable, "-c", "import jax; jax.devices()"], env=env, capture_output=True)
    return probe.returncode == 0


def add_xla_flags(flags, probe: bool = True) -> list[str]:
    """Adds to ``XLA_FLAGS`` those of `flags` that it lacks and, with probe, that this XLA
    accepts (each tried in a child process); returns the process's XLA_FLAGS as a list. Takes
    effect only when called before jax's backend starts (its first computation or
    `jax.devices()`)."""
    current = os.environ.get("XLA_FLAGS", "").split()
    current += [flag for flag in flags if flag not in current and (not probe or _xla_accepts(flag))]
    os.environ["XLA_FLAGS"] = " ".join(current)
    return current


def compile_for_short_runs() -> list[str]:
    """`add_xla_flags` of SHORT_RUN_XLA_FLAGS, each tried first."""
    return add_xla_flags(SHORT_RUN_XLA_FLAGS)


def _sum_leading(x: Array, ndim: int) -> Array:
    """x (..., *trailing) summed over all but its last `ndim` axes -> trailing: as a chain of
    additions for up to 16 rows, where XLA:CPU's reduction is slowest."""
    rows = x.reshape((-1,) + x.shape[x.ndim - ndim :])
    return functools.reduce(jnp.add, list(rows)) if rows.shape[0] <= 16 else rows.sum(axis=0)


@jax.custom_vjp
def add_untied_bias(y: Array, bias: Array) -> Array:
    """y (..., H, W, C) + bias (H, W, C) -> (..., H, W, C), the bias's gradient summed by
    `_sum_leading`."""
    return y + bias


add_untied_bias.defvjp(lambda y, bias: (y + bias, None), lambda _, g: (g, _sum_leading(g, 3)))


_NHWC = ("NHWC", "HWIO", "NHWC")


def _xla_conv(x: Array, kernel: Array, strides: tuple, padding: tuple) -> Array:
    return jax.lax.conv_general_dilated(x, kernel, strides, padding, dimension_numbers=_NHWC)


_conv = functools.partial(jax.custom_vjp, nondiff_argnums=(2, 3))(_xla_conv)


def _conv_fwd(x, kernel, strides, padding):
    return _conv(x, kernel, strides, padding), (x, kernel)


def _conv_bwd(strides, padding, residuals, cotangent):
    x, kernel = residuals
    _, input_pullback = jax.vjp(lambda x: _xla_conv(x, kernel, strides, padding), x)
    (input_gradient,) = input_pullback(cotangent)
    padded = jnp.pad(x, ((0, 0), tuple(padding[0]), tuple(padding[1]), (0, 0)))
    (sh, sw), (ho, wo) = strides, cotangent.shape[1:3]
    kh, kw = kernel.shape[:2]
    rows = cotangent.reshape(-1, cotangent.shape[-1])
    window = (x.shape[0], sh * (ho - 1) + 1, sw * (wo - 1) + 1, x.shape[-1])

    def tap(index):
        # One traced body for every tap: unrolled, a 3x3 convolution's 9 products doubled the
        # UNet's compile time.
        start = (0, index // kw, index % kw, 0)
        shifted = jax.lax.dynamic_slice(padded, start, window)[:, ::sh, ::sw]
        return shifted.reshape(-1, x.shape[-1]).T @ rows

    taps = jax.lax.map(tap, jnp.arange(kh * kw))
    return input_gradient, taps.reshape(kernel.shape).astype(kernel.dtype)


_conv.defvjp(_conv_fwd, _conv_bwd)


def conv_nhwc(x: Array, kernel: Array, strides, padding, *, lhs_dilation=None, rhs_dilation=None,
              dimension_numbers=None, feature_group_count=1, precision=None) -> Array:
    """A dense NHWC / HWIO convolution, x (B, H, W, I) * kernel (kh, kw, I, O) -> (B, H', W', O):
    XLA's convolution and input gradient, with the weight gradient as one (I x O) matrix
    product per kernel tap over the shifted input. The forward stays XLA's convolution (a 1x1
    forward as a matrix product had a wrong gradient under a batch sharded over two devices,
    tests/test_sharding.py). Has `nn.Conv`'s ``conv_general_dilated`` signature, so the
    parameters are those of an ordinary flax convolution; reverse-mode differentiable."""
    if (lhs_dilation not in (None, (1, 1)) or rhs_dilation not in (None, (1, 1)) or feature_group_count != 1
            or precision is not None):
        raise ValueError("conv_nhwc supports only undilated, ungrouped convolutions at default precision")
    del dimension_numbers  # flax's NHWC / HWIO numbering, the only one nn.Conv builds for 2-D inputs
    if isinstance(padding, str):
        padding = jax.lax.padtype_to_pads(x.shape[1:3], kernel.shape[:2], strides, padding)
    return _conv(x, kernel, tuple(strides), tuple(tuple(p) for p in padding))
