"""The CPU workarounds (autoavatar_jax.cpu): each equals the XLA operation it stands in for,
with its gradients, and the switch reads its override, then the environment, then the backend."""

import argparse
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from autoavatar_jax import cpu

KEY = jax.random.key(0, impl="rbg")


@pytest.mark.parametrize("kernel, stride, padding", [
    (3, 1, ((1, 1), (1, 1))), (3, 2, ((1, 1), (1, 1))), (1, 2, "VALID"), (1, 1, ((0, 0), (0, 0))),
])
def test_conv_nhwc_matches_xla_convolution_and_its_gradients(kernel, stride, padding):
    """The convolution and its tap-by-tap weight gradient equal XLA's convolution
    differentiated by JAX, for a batch of 2 odd-sized maps."""
    kx, kw, kg = jax.random.split(KEY, 3)
    x = jax.random.normal(kx, (2, 9, 7, 5))
    w = jax.random.normal(kw, (kernel, kernel, 5, 6))

    def reference(x, w):
        return jax.lax.conv_general_dilated(x, w, (stride, stride), padding, dimension_numbers=("NHWC", "HWIO", "NHWC"))

    ours = lambda x, w: cpu.conv_nhwc(x, w, (stride, stride), padding)
    expected = reference(x, w)
    np.testing.assert_allclose(ours(x, w), expected, rtol=1e-5, atol=1e-5)
    cotangent = jax.random.normal(kg, expected.shape)
    got = jax.vjp(ours, x, w)[1](cotangent)
    want = jax.vjp(reference, x, w)[1](cotangent)
    for a, b in zip(got, want):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-4)


def test_conv_nhwc_refuses_what_it_does_not_compute():
    x, w = jnp.zeros((1, 4, 4, 2)), jnp.zeros((3, 3, 2, 2))
    with pytest.raises(ValueError, match="undilated, ungrouped"):
        cpu.conv_nhwc(x, w, (1, 1), "SAME", rhs_dilation=(2, 2))


def test_untied_bias_gradient_sums_every_leading_axis():
    y = jnp.zeros((3, 2, 4, 4, 5))
    bias = jnp.zeros((4, 4, 5))
    cotangent = jax.random.normal(KEY, y.shape)
    dy, dbias = jax.vjp(cpu.add_untied_bias, y, bias)[1](cotangent)
    np.testing.assert_array_equal(dy, cotangent)
    np.testing.assert_allclose(dbias, cotangent.sum(axis=(0, 1)), rtol=1e-6, atol=1e-6)


def test_the_switch_reads_its_override_then_the_environment_then_the_backend(monkeypatch):
    monkeypatch.delenv(cpu.ENVIRONMENT_VARIABLE, raising=False)
    assert cpu.workarounds_enabled() == (jax.default_backend() == "cpu")
    monkeypatch.setenv(cpu.ENVIRONMENT_VARIABLE, "0")
    assert not cpu.workarounds_enabled()
    assert cpu.workarounds_enabled(True)
    monkeypatch.setenv(cpu.ENVIRONMENT_VARIABLE, "1")
    assert cpu.workarounds_enabled()
    assert not cpu.workarounds_enabled(False)
    monkeypatch.setenv(cpu.ENVIRONMENT_VARIABLE, "yes")
    with pytest.raises(ValueError, match="AUTOAVATAR_CPU_WORKAROUNDS must be 1 .* or 0"):
        cpu.workarounds_enabled()


def test_the_benchmarks_flag_sets_the_switch_for_the_process(monkeypatch):
    monkeypatch.delenv(cpu.ENVIRONMENT_VARIABLE, raising=False)
    parser = argparse.ArgumentParser()
    cpu.add_workarounds_flag(parser)
    flag = lambda *argv: parser.parse_args(list(argv)).cpu_workarounds
    assert cpu.workarounds_choice(flag()) == (jax.default_backend() == "cpu")
    assert not cpu.workarounds_choice(flag(cpu.WORKAROUNDS_FLAG, "off"))
    assert not cpu.workarounds_enabled()
    assert cpu.workarounds_choice(flag(cpu.WORKAROUNDS_FLAG, "on"))
    assert cpu.workarounds_enabled()
    with pytest.raises(ValueError, match="--cpu-workarounds must be one of on, off"):
        cpu.workarounds_choice("auto")


def test_short_run_flags_are_added_once_and_only_those_xla_accepts(monkeypatch):
    """Flags already set stay once; a flag this XLA does not know (tried in a child process,
    where it aborts) is left out rather than aborting this process's backend."""
    unknown = "--xla_no_such_flag_anywhere=true"
    monkeypatch.setattr(cpu, "SHORT_RUN_XLA_FLAGS", (cpu.SHORT_RUN_XLA_FLAGS[0], unknown))
    monkeypatch.setenv("XLA_FLAGS", f"--xla_dump_to=/dev/null {cpu.SHORT_RUN_XLA_FLAGS[0]}")
    flags = cpu.compile_for_short_runs()
    assert flags == ["--xla_dump_to=/dev/null", cpu.SHORT_RUN_XLA_FLAGS[0]]
    assert os.environ["XLA_FLAGS"] == " ".join(flags)
