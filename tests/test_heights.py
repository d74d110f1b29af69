"""Signed heights along vertex normals: bracketing, Illinois refinement, implicit gradients."""

import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
import pytest
from jax.test_util import check_grads

from autoavatar_jax.model.heights import (
    IllinoisRegulaFalsi,
    bracket_first_crossing,
    bracket_near_guess,
    signed_heights,
)

from helpers import jit_once

H_MIN, H_MAX = -0.02, 0.08
R = 0.3
CENTER = np.array([0.1, -0.2, 0.05])


def _unit(x):
    return x / np.linalg.norm(x, axis=-1, keepdims=True)


def _directions(n, seed=0):
    return _unit(np.random.default_rng(seed).normal(size=(n, 3)))


def sphere_sdf(radius, center=CENTER):
    center = jnp.asarray(center)
    return lambda p: jnp.linalg.norm(p - center, axis=-1) - radius


def _sphere_points(radius, n=200, seed=0):
    d = _directions(n, seed)
    return jnp.asarray(CENTER + radius * d, jnp.float32), jnp.asarray(d, jnp.float32)


bracket_first_crossing_jit = jit_once(bracket_first_crossing, static_argnums=0)
_heights_jit = jit_once(
    signed_heights,
    static_argnums=0,
    static_argnames=("h_min", "h_max", "num_samples", "max_steps", "rtol", "atol", "return_mask"),
)


# ------------------------------------------------------------------------------- exactness


@pytest.mark.parametrize("r", [R - 0.01, R + 0.015, R + 0.019, R - 0.075])
def test_sphere_exact(r):
    v, n = _sphere_points(r)
    h, found = _heights_jit(sphere_sdf(R), v, n, return_mask=True)
    assert bool(found.all())
    np.testing.assert_allclose(np.asarray(h), R - r, rtol=0, atol=1e-6)


def test_no_crossing_is_h_min_and_inside_throughout_is_near_h_max():
    """Lines that never leave the surface from inside: h_min where they start outside; lines
    inside at every sample land in the last sample interval (the original implementation's
    interpolation of its last two samples, weighted by the other end's |f|)."""
    sdf = sphere_sdf(R)
    d = _directions(30, seed=1)
    tangent = _unit(np.cross(d, _directions(30, seed=2)))
    v = np.concatenate(
        [
            CENTER + 5.0 * d,  # far outside, normals radial: all samples >= 0
            CENTER + (R + 0.2) * d,  # outside, normal tangential: never enters
            CENTER + 0.1 * d,  # deep inside: all samples < 0
        ]
    )
    n = np.concatenate([d, tangent, d])
    h, found = _heights_jit(sdf, jnp.asarray(v, jnp.float32), jnp.asarray(n, jnp.float32),
                            return_mask=True)
    assert not bool(found.any())
    h = np.asarray(h)
    np.testing.assert_array_equal(h[:60], np.float32(H_MIN))
    # Along the radius the sphere's SDF is 0.1 + h - R; the last samples are at 0.055 and 0.08.
    samples = np.linspace(H_MIN, H_MAX, 5)[-2:]
    f = np.abs(0.1 + samples - R)
    expected = samples[0] + f[0] / f.sum() * (samples[1] - samples[0])
    np.testing.assert_allclose(h[60:], expected, rtol=0, atol=1e-6)
    assert np.all((h[60:] > samples[0]) & (h[60:] < samples[1]))


# ------------------------------------------------------------------------- warm bracket


def _warm_case():
    """200 lines on spheres of four radii, their exact heights, and guesses that bracket the
    crossing (within 4 mm) on the first 120 lines, miss it by 3 cm on 50, and claim no
    crossing (h_min) on 30; plus 20 lines far outside, whose guess 0.0 has no sign change."""
    radii = np.repeat([R - 0.01, R + 0.015, R - 0.05, R + 0.005], 50)
    d = _directions(200, seed=3)
    truth = R - radii
    offsets = np.concatenate([np.random.default_rng(4).uniform(-0.004, 0.004, 120), np.full(50, 0.03),
                              np.full(30, np.nan)])
    guess = np.where(np.isnan(offsets), H_MIN, truth + np.nan_to_num(offsets))
    far = _directions(20, seed=5)
    v = np.concatenate([CENTER + radii[:, None] * d, CENTER + 5.0 * far])
    n = np.concatenate([d, far])
    guess = np.concatenate([guess, np.zeros(20)])
    return (jnp.asarray(v, jnp.float32), jnp.asarray(n, jnp.float32), jnp.asarray(guess, jnp.float32),
            np.concatenate([truth, np.full(20, H_MIN)]))


@pytest.mark.parametrize("chunk", [None, 7])
def test_warm_bracket_equals_the_full_bracket_and_falls_back_where_the_guess_misses(chunk):
    v, n, guess, truth = _warm_case()
    sdf = sphere_sdf(R)
    full = bracket_first_crossing_jit(sdf, v, n)
    warm = jit_once(lambda v, n, g: bracket_near_guess(sdf, v, n, g, 0.005, H_MIN, H_MAX, chunk=chunk))(v, n, guess)
    found, lower, upper = (np.asarray(x) for x in warm[:3])
    np.testing.assert_array_equal(found, np.asarray(full[0]))
    assert found[:200].all() and not found[200:].any()
    assert np.all((lower[:200] <= truth[:200]) & (truth[:200] <= upper[:200]))
    # Where the guess holds the crossing, the bracket is the guess's +- 5 mm, not a sample pair.
    g = np.asarray(guess)[:120]
    np.testing.assert_allclose(lower[:120], np.maximum(g - 0.005, H_MIN), atol=1e-7)
    np.testing.assert_allclose(upper[:120], np.minimum(g + 0.005, H_MAX), atol=1e-7)
    np.testing.assert_array_equal(lower[120:200], np.asarray(full[1])[120:200])
    h = jit_once(lambda v, n, g: signed_heights(sdf, v, n, guess=g, guess_half_width=0.005))(v, n, guess)
    np.testing.assert_allclose(np.asarray(h), truth, atol=1e-6)


def test_warm_bracket_follows_a_surface_that_moved_further_than_its_half_width():
    """Every line crosses a plane of its own, x = c_i (line i at y = i, along +x), guessed at
    the frame before's 1 cm: where the plane moved out by more than the 5 mm half-width the
    guess undershoots (both bracket ends inside), where it moved in by more it overshoots (both
    outside), and the full bracket must take over. Every height is its plane's offset c_i."""
    guess_height, half_width = 0.01, 0.005
    moved = np.array([0.012, 0.03, 0.065, -0.012, -0.025, 0.003, -0.004, 0.0, 0.0049, -0.0049])
    planes = jnp.asarray(guess_height + moved, jnp.float32)
    v = jnp.zeros((len(moved), 3)).at[:, 1].set(jnp.arange(len(moved), dtype=jnp.float32))
    n = jnp.tile(jnp.array([[1.0, 0.0, 0.0]]), (len(moved), 1))
    guess = jnp.full(len(moved), guess_height, jnp.float32)

    @jit_once
    def warm(planes):
        def sdf(p):
            return p[:, 0] - planes[jnp.round(p[:, 1]).astype(jnp.int32)]

        return signed_heights(sdf, v, n, guess=guess, guess_half_width=half_width, return_mask=True)

    heights, found = warm(planes)
    assert bool(found.all())
    np.testing.assert_allclose(np.asarray(heights), np.asarray(planes), atol=1e-6)


def test_warm_bracket_evaluates_two_points_a_line_and_the_full_bracket_only_where_the_guess_misses():
    v, n, guess, _ = _warm_case()
    evaluated = []

    def sdf(p):
        jax.debug.callback(lambda q: evaluated.append(len(q)), p)
        return jnp.linalg.norm(p - jnp.asarray(CENTER), axis=-1) - R

    run = jit_once(lambda v, n, g: bracket_near_guess(sdf, v, n, g, 0.005, H_MIN, H_MAX, chunk=40))
    jax.block_until_ready(run(v[:120], n[:120], guess[:120]))
    assert evaluated == [240]
    evaluated.clear()
    # 100 lines miss: three loop passes of 40 lines and 5 samples each.
    jax.block_until_ready(run(v, n, guess))
    assert evaluated == [440, 200, 200, 200]


# ------------------------------------------------------------------------ several crossings


def _shell_union(p):
    """Ball of radius R united with a shell R + 0.03 < |p - c| < R + 0.05."""
    r = jnp.linalg.norm(p - jnp.asarray(CENTER), axis=-1)
    return jnp.minimum(r - R, jnp.maximum(r - (R + 0.05), (R + 0.03) - r))


def _shell(p):
    """Shell R < |p - c| < R + 0.03 (hollow inside)."""
    r = jnp.linalg.norm(p - jnp.asarray(CENTER), axis=-1)
    return jnp.maximum(r - (R + 0.03), R - r)


def test_first_inside_to_outside_crossing_wins():
    # in -> out at h = 0.01, out -> in at 0.04, in -> out at 0.06: the lowest, 0.01, wins.
    v, n = _sphere_points(R - 0.01, n=50)
    h = _heights_jit(_shell_union, v, n)
    np.testing.assert_allclose(np.asarray(h), 0.01, atol=1e-6)


def test_outside_inside_outside():
    # Sample 0 (r = R - 0.015) is in the hollow (outside), the line enters the shell at
    # h = 0.005 and leaves it at h = 0.035: the inside -> outside crossing is returned.
    v, n = _sphere_points(R + 0.005, n=50)
    h, found = _heights_jit(_shell, v, n, return_mask=True)
    assert bool(found.all())
    np.testing.assert_allclose(np.asarray(h), 0.025, atol=1e-6)


def test_sine_field_along_line():
    # f(h) = sin(2 pi (h - h0) / lam) along the normal: crossings inside -> outside at
    # h0 + k lam and the reverse at h0 + (k + 1/2) lam; the lowest in -> out one in range wins.
    # Lines 2 and 4 start outside (sample 0 >= 0), dip inside and come out again.
    lam = 0.05
    h0 = jnp.array([-0.015, 0.0, 0.012, 0.045, -0.03])
    expected = np.array([-0.015, 0.0, 0.012, -0.005, 0.02])
    v = jnp.zeros((5, 3)).at[:, 1].set(jnp.arange(5.0))  # line index in y, h along x
    n = jnp.tile(jnp.array([[1.0, 0.0, 0.0]]), (5, 1))

    def sdf(p):
        i = jnp.round(p[:, 1]).astype(jnp.int32)
        return jnp.sin(2 * jnp.pi * (p[:, 0] - h0[i]) / lam)

    h = _heights_jit(sdf, v, n, num_samples=9)
    np.testing.assert_allclose(np.asarray(h), expected, atol=1e-6)


# ------------------------------------------------------------------------------- gradients


def test_grad_radial_sphere():
    v, n = _sphere_points(R - 0.01, n=100)
    dR = jit_once(jax.grad(lambda rad: signed_heights(sphere_sdf(rad), v, n).sum()))(jnp.float32(R))
    np.testing.assert_allclose(float(dR), 100.0, rtol=1e-4)
    dv = jit_once(jax.grad(lambda vv: signed_heights(sphere_sdf(R), vv, n).sum()))(v)
    np.testing.assert_allclose(np.asarray(dv), -np.asarray(n), atol=1e-4)


def _oblique_setup(dtype):
    rng = np.random.default_rng(3)
    d = _directions(40, seed=4)
    n = _unit(d + 0.6 * rng.normal(size=d.shape))
    n = np.where((n * d).sum(-1, keepdims=True) < 0.4, d, n)  # keep lines clearly oblique
    v = CENTER + (R - 0.005) * d
    return jnp.asarray(v, dtype), jnp.asarray(n, dtype)


def test_grad_oblique_normal_analytic():
    v, n = _oblique_setup(jnp.float32)
    h_fn = lambda rad: signed_heights(sphere_sdf(rad), v, n)
    h = jit_once(h_fn)(jnp.float32(R))
    q = np.asarray(v) + np.asarray(h)[:, None] * np.asarray(n) - CENTER
    np.testing.assert_allclose(np.linalg.norm(q, axis=-1), R, atol=1e-6)
    expected = R / (q * np.asarray(n)).sum(-1)
    dR = jit_once(jax.jacrev(h_fn))(jnp.float32(R))
    np.testing.assert_allclose(np.asarray(dR), expected, rtol=1e-4)


def test_check_grads_float64():
    with jax.enable_x64(True):
        v, n = _oblique_setup(jnp.float64)
        w = jnp.asarray(np.random.default_rng(5).normal(size=v.shape[0]))

        @jax.jit
        def loss(rad, vv, nn):
            return jnp.dot(w, signed_heights(sphere_sdf(rad), vv, nn))

        check_grads(loss, (jnp.float64(R), v, n), order=1, modes=["rev", "fwd"],
                    atol=1e-6, rtol=1e-6)


def _mlp_sdf(params, p):
    w1, b1, w2, b2 = params
    x = p - jnp.asarray(CENTER)
    pert = jnp.tanh(x @ w1 + b1) @ w2 + b2
    return jnp.linalg.norm(x, axis=-1) - R + 0.01 * pert[:, 0]


def test_mlp_params_grad_vs_finite_differences():
    with jax.enable_x64(True):
        rng = np.random.default_rng(6)
        params = [
            jnp.asarray(rng.normal(size=(3, 16)) * 2.0),
            jnp.asarray(rng.normal(size=(16,))),
            jnp.asarray(rng.normal(size=(16, 1)) / 4.0),
            jnp.asarray(rng.normal(size=(1,)) * 0.1),
        ]
        d = _directions(60, seed=7)
        v = jnp.asarray(CENTER + (R + rng.uniform(-0.01, 0.01, size=(60, 1))) * d)
        n = jnp.asarray(d)
        w = jnp.asarray(rng.normal(size=60))

        @jax.jit
        def heights(params):
            return signed_heights(lambda p: _mlp_sdf(params, p), v, n, return_mask=True)

        loss = jax.jit(lambda params: jnp.dot(w, heights(params)[0]))
        assert bool(heights(params)[1].all())
        check_grads(loss, (params,), order=1, modes=["rev"], atol=1e-6, rtol=1e-6)


def test_zero_grad_without_crossing():
    d = _directions(20, seed=8)
    v_in = CENTER + (R - 0.01) * d  # has a crossing
    v_far = CENTER + 5.0 * d  # no crossing
    v = jnp.asarray(np.concatenate([v_in, v_far]), jnp.float32)
    n = jnp.asarray(np.concatenate([d, d]), jnp.float32)
    mask = jnp.arange(40) >= 20

    def loss(rad, vv, nn):
        return jnp.where(mask, signed_heights(sphere_sdf(rad), vv, nn), 0.0).sum()

    g_rad, g_v, g_n = jit_once(jax.grad(loss, argnums=(0, 1, 2)))(jnp.float32(R), v, n)
    for g in (g_rad, g_v, g_n):
        assert np.all(np.isfinite(np.asarray(g)))
        np.testing.assert_array_equal(np.asarray(g), 0.0)
    # ... and the full loss: finite, gradient only from the vertices with a crossing.
    g_full = jit_once(jax.grad(lambda vv: signed_heights(sphere_sdf(R), vv, n).sum()))(v)
    assert np.all(np.isfinite(np.asarray(g_full)))
    np.testing.assert_array_equal(np.asarray(g_full[20:]), 0.0)


# ---------------------------------------------------------------------- vmap, jit, batching


def test_vmap_over_frames_matches_per_frame():
    radii = jnp.array([0.28, 0.3, 0.33], jnp.float32)  # sphere radius per frame
    vert_r = np.array([0.27, 0.31, 0.34])  # vertex sphere radius per frame
    d = _directions(64, seed=11)
    frames_v = jnp.asarray(CENTER + vert_r[:, None, None] * d[None], jnp.float32)
    n = jnp.asarray(d, jnp.float32)

    @jax.jit
    def one(rad, vv):
        return signed_heights(sphere_sdf(rad), vv, n)

    batched = jit_once(jax.vmap(one))(radii, frames_v)
    for k in range(3):
        per_frame = one(radii[k], frames_v[k])
        np.testing.assert_allclose(np.asarray(batched[k]), np.asarray(per_frame), atol=1e-7)
        np.testing.assert_allclose(np.asarray(batched[k]), float(radii[k]) - vert_r[k], atol=1e-6)
    # Gradients through the frame-batched solve: dh/dR = 1 for every frame.
    g = jax.grad(lambda rr: jax.vmap(one)(rr, frames_v).sum())(radii)
    np.testing.assert_allclose(np.asarray(g), 64.0, rtol=1e-4)


def test_sdf_calls_do_not_scale_with_n():
    counts = {}
    for size in (8, 2048):
        calls = []

        def sdf(p):
            calls.append(p.shape)
            return jnp.linalg.norm(p - jnp.asarray(CENTER), axis=-1) - R

        v, n = _sphere_points(R - 0.01, n=size)
        jit_once(lambda vv, nn: signed_heights(sdf, vv, nn))(v, n).block_until_ready()
        counts[size] = calls
    assert len(counts[8]) == len(counts[2048]) <= 4
    # The bracketing call is one batched evaluation of all N * num_samples points.
    assert (2048 * 5, 3) in counts[2048]


def test_matches_dense_brute_force():
    rng = np.random.default_rng(9)
    k = rng.normal(size=(6, 3)) * 25.0
    phase = rng.uniform(0, 2 * np.pi, size=6)
    amp = 0.002 * np.ones(6)  # gradient of the perturbation <= 6 * 0.002 * |k| < 0.9

    def field(p):
        x = p - jnp.asarray(CENTER, p.dtype)
        waves = jnp.sin(x @ jnp.asarray(k.T, p.dtype) + jnp.asarray(phase, p.dtype))
        pert = (jnp.asarray(amp, p.dtype) * waves).sum(-1)
        return jnp.linalg.norm(x, axis=-1) - R + pert

    num = 400
    d = _directions(num, seed=10)
    n = _unit(d + 0.2 * rng.normal(size=d.shape))
    v = CENTER + (R + rng.uniform(-0.04, 0.03, size=(num, 1))) * d
    v32, n32 = jnp.asarray(v, jnp.float32), jnp.asarray(n, jnp.float32)
    h, found = _heights_jit(field, v32, n32, return_mask=True)

    # Dense reference in float64: first sign change among 2000 samples, linear interpolation.
    hs = np.linspace(H_MIN, H_MAX, 2000)
    with jax.enable_x64(True):
        pts = v[:, None, :] + hs[None, :, None] * n[:, None, :]
        f = np.asarray(field(jnp.asarray(pts.reshape(-1, 3)))).reshape(num, -1)
    cross = (f[:, :-1] < 0) & (f[:, 1:] >= 0)
    has = cross.any(1)
    i = cross.argmax(1)
    rows = np.arange(num)
    f0, f1 = f[rows, i], f[rows, i + 1]
    ref = np.where(has, hs[i] + (hs[i + 1] - hs[i]) * f0 / (f0 - f1), H_MIN)
    # The lines were drawn so that most have a crossing and these are simple (one per line).
    assert has.mean() > 0.6
    np.testing.assert_array_equal(np.asarray(found), has)
    np.testing.assert_allclose(np.asarray(h), ref, atol=1e-5)


def test_illinois_solver_standalone():
    # Strongly curved function (plain regula falsi would stall on one side).
    fn = lambda y, args: jnp.exp(8.0 * y) - args
    sol = optx.root_find(
        fn, IllinoisRegulaFalsi(rtol=0.0, atol=1e-6), jnp.float32(0.5), args=jnp.float32(2.0),
        options=dict(lower=0.0, upper=1.0), max_steps=64, throw=True,
    )
    np.testing.assert_allclose(float(sol.value), np.log(2.0) / 8.0, atol=1e-6)
    # Flipped orientation (decreasing function).
    sol = optx.root_find(
        lambda y, args: 1.0 - 3.0 * y**3, IllinoisRegulaFalsi(rtol=0.0, atol=1e-6),
        jnp.float32(0.9), options=dict(lower=0.0, upper=1.0), max_steps=64, throw=True,
    )
    np.testing.assert_allclose(float(sol.value), (1 / 3) ** (1 / 3), atol=1e-6)
