"""Signed heights of an implicit surface along the body model's vertex normals (paper Sec. 3.1).

For every observer vertex ``v_i`` with unit normal ``n_i`` the signed height ``h_i`` is the
position of the zero crossing of the SDF along the line ``v_i + h n_i``, ``h in [h_min, h_max]``
(``[-2 cm, 8 cm]`` in the paper). The computation has two stages:

1. **Bracketing** (not differentiated). The SDF is evaluated at ``num_samples`` evenly spaced
   heights on every line, in one batched ``sdf_fn`` call on ``(N * num_samples, 3)`` points.
   The bracket is the first *inside -> outside* sign change: the outer end is the first sample
   with ``sdf >= 0`` that directly follows a sample with ``sdf < 0`` and the inner end is that
   preceding sample. Consequences of this definition:

   * a line that starts outside, dips inside and comes out again (outside -> inside -> outside)
     still gets its inside -> outside crossing; the earlier outside -> inside crossing is not a
     surface seen from inside and is skipped;
   * a line whose first sample is already outside and has no later inside -> outside change
     has no crossing: its height is ``h_min`` (paper: "If no zero-crossing is found inside
     this range, we set the signed height to h_min");
   * a line inside at every sample (in a fold, or under a surface more than ``h_max`` out)
     gets what the original implementation gives it: its last two samples interpolated with
     the weights ``|f|`` of the other end, which lands in the last sample interval, near
     ``h_max`` (:func:`inside_line_heights`; not differentiated: there is no root);
   * as with any sampling, two crossings between neighbouring samples (a sliver thinner than
     the sample spacing, 2.5 cm for the paper's range and 5 samples) are not seen.

   Given a guess of the heights (the previous frame's, in an evaluation rollout),
   :func:`bracket_near_guess` brackets within a few millimetres of it first, with two SDF
   values a line, and samples the whole range only on the lines where that holds no
   inside -> outside change.

2. **Refinement** of each bracket with the Illinois variant of regula falsi (a bracketing
   secant method, the paper's "iterative secant method as in DVR"), written as an optimistix
   root finder (:class:`IllinoisRegulaFalsi`; optimistix has no secant solver). The solve is
   ``jax.vmap``-ed over vertices; under ``vmap`` every ``sdf_fn(point[None])`` call inside the
   scalar root function is batched by JAX into one ``(N, 1, 3)`` evaluation per iteration, so
   the network runs once per iteration, never once per vertex, and the number of traced
   ``sdf_fn`` calls does not depend on ``N``.

Gradients flow through the implicit function theorem (``optx.ImplicitAdjoint``):
``dh/dtheta = -(df/dtheta) / (df/dh)`` with ``f(h) = sdf(v + h n)``, for anything ``sdf_fn``
closes over (network parameters) and for the vertices and normals. ``optx.root_find`` closure-
converts its function (``eqx.filter_closure_convert``), so arrays and tracers that ``sdf_fn``
closes over become differentiable inputs of the solve: no ``params`` argument is needed (this is
checked in ``tests/test_heights.py`` against analytic and finite-difference gradients).
Vertices without a crossing solve the dummy equation ``h - h_min = 0`` instead, so their height
is exactly ``h_min`` (or, on lines inside throughout, the interpolation near ``h_max``) with a
zero, finite gradient.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import optimistix as optx

__all__ = ["IllinoisRegulaFalsi", "bracket_first_crossing", "bracket_near_guess", "crossed", "inside_line_heights",
           "signed_heights"]

# points (P,3) -> SDF values (P,), negative inside.
SdfFn = Callable[[jax.Array], jax.Array]


def _default_tols(dtype) -> tuple[float, float]:
    """(rtol, atol) on the height in metres: float32 resolution or far below it in float64."""
    if jnp.finfo(dtype).bits >= 64:
        return 1e-10, 1e-12
    return 1e-6, 1e-7


class _IllinoisState(eqx.Module):
    lower: jax.Array  # last evaluated point with g < 0 (g = f oriented so that g(lower) < 0)
    upper: jax.Array  # last evaluated point with g >= 0
    g_lower: jax.Array  # g(lower), possibly halved by the Illinois rule
    g_upper: jax.Array  # g(upper), possibly halved by the Illinois rule
    side: jax.Array  # int32: -1 if the last step replaced `lower`, +1 if `upper`, 0 before any
    flip: jax.Array  # True when fn(lower) > 0, i.e. g = -fn


class IllinoisRegulaFalsi(optx.AbstractRootFinder):
    """Bracketing secant (regula falsi, Illinois variant) root finder for scalar ``R -> R``.

    Requires ``options=dict(lower=..., upper=...)`` with a sign change of ``fn`` between the
    two; optionally ``f_lower`` / ``f_upper`` (the already known values of ``fn`` there, which
    saves two function evaluations). The sign convention is detected from ``fn(lower)``:
    ``fn(lower) <= 0 <= fn(upper)`` or ``fn(lower) > 0 >= fn(upper)``. ``y0`` is the first
    point evaluated and must lie in ``[lower, upper]`` (e.g. the regula falsi point of the
    bracket).

    Each step evaluates ``fn(y)``, replaces the bracket end on the same side of the root and
    proposes the false-position point of the new bracket. Illinois rule: when the same end is
    replaced twice in a row, the stored function value at the other end is halved, which
    removes plain regula falsi's one-sided linear convergence (order about 1.44 per
    evaluation). Proposals are kept at least ``tol / 2`` inside the bracket (as in Dekker's
    method), so once an iterate is within ``tol / 2`` of the root the next one lands on the
    other side and closes the bracket. An exact zero collapses the bracket.

    Termination: the bracket ``[lower, upper]``, which always contains a sign change, is
    narrower than ``atol + rtol * |y|``. The returned value is the last false-position
    proposal, which lies inside that bracket, so ``|y - root| <= atol + rtol * |y|``.
    """

    rtol: float
    atol: float
    norm: ClassVar[Callable[[Any], jax.Array]] = jnp.abs

    def init(self, fn, y, args, options, f_struct, aux_struct, tags) -> _IllinoisState:
        del aux_struct, tags
        if jnp.shape(y) != () or (
            not isinstance(f_struct, jax.ShapeDtypeStruct) or f_struct.shape != ()
        ):
            raise ValueError("IllinoisRegulaFalsi only solves scalar -> scalar problems.")
        dtype = f_struct.dtype
        lower = jnp.asarray(options["lower"], dtype)
        upper = jnp.asarray(options["upper"], dtype)
        f_lower = options.get("f_lower")
        f_upper = options.get("f_upper")
        f_lower = fn(lower, args)[0] if f_lower is None else jnp.asarray(f_lower, dtype)
        f_upper = fn(upper, args)[0] if f_upper is None else jnp.asarray(f_upper, dtype)
        flip = f_lower > 0
        g_lower = jnp.where(flip, -f_lower, f_lower)
        g_upper = jnp.where(flip, -f_upper, f_upper)
        # A root exactly at `lower`: collapse the bracket there.
        upper = jnp.where(g_lower == 0, lower, upper)
        return _IllinoisState(
            lower=lower,
            upper=upper,
            g_lower=g_lower,
            g_upper=g_upper,
            side=jnp.array(0, jnp.int32),
            flip=flip,
        )

    def _tol(self, y):
        return self.atol + self.rtol * jnp.abs(y)

    def step(self, fn, y, args, options, state: _IllinoisState, tags):
        del options, tags
        f, aux = fn(y, args)
        g = jnp.where(state.flip, -f, f)
        hit_upper = g >= 0  # NaN counts as "lower" side; the bracket stays valid
        exact = g == 0
        lower = jnp.where(hit_upper, state.lower, y)
        upper = jnp.where(hit_upper, y, state.upper)
        g_lower = jnp.where(hit_upper, state.g_lower, g)
        g_upper = jnp.where(hit_upper, g, state.g_upper)
        # Illinois: the same end replaced twice in a row -> halve the other end's value.
        g_lower = jnp.where(hit_upper & (state.side == 1), 0.5 * g_lower, g_lower)
        g_upper = jnp.where(~hit_upper & (state.side == -1), 0.5 * g_upper, g_upper)
        lower = jnp.where(exact, y, lower)
        side = jnp.where(hit_upper, 1, -1).astype(jnp.int32)

        width = upper - lower
        denom = g_lower - g_upper  # < 0: g_lower < 0 <= g_upper
        t = jnp.where(denom < 0, g_lower / jnp.where(denom < 0, denom, -1.0), 0.5)
        t = jnp.clip(t, 0.0, 1.0)
        y_new = lower + t * width
        margin = jnp.minimum(0.5 * self._tol(y_new), 0.5 * width)
        y_new = jnp.clip(y_new, lower + margin, upper - margin)
        new_state = _IllinoisState(
            lower=lower, upper=upper, g_lower=g_lower, g_upper=g_upper, side=side,
            flip=state.flip,
        )
        return y_new, new_state, aux

    def terminate(self, fn, y, args, options, state: _IllinoisState, tags):
        del fn, args, options, tags
        done = (state.upper - state.lower) <= self._tol(y)
        return done, optx.RESULTS.successful

    def postprocess(self, fn, y, aux, args, options, state: _IllinoisState, tags, result):
        del fn, args, options, tags, result
        # Proposals already lie in the bracket; this only matters for a root exactly at
        # `lower`, where the solve terminates before evaluating anything.
        return jnp.clip(y, state.lower, state.upper), aux, {}


def bracket_first_crossing(
    sdf_fn: SdfFn,
    vertices: jax.Array,
    normals: jax.Array,
    h_min: float = -0.02,
    h_max: float = 0.08,
    num_samples: int = 5,
):
    """First inside -> outside bracket on each line (one batched ``sdf_fn`` call, no gradient).

    Returns ``(found, lower, upper, f_lower, f_upper)``, each ``(N,)``: ``found`` tells whether
    some sample with ``sdf >= 0`` directly follows a sample with ``sdf < 0``; for the first such
    pair ``lower``/``upper`` are its heights and ``f_*`` the SDF values there. On a line inside
    at every sample they are the last two samples (both ``f_*`` negative, which tells such
    lines apart); on any other line without a crossing, meaningless.
    """
    if num_samples < 2:
        raise ValueError("num_samples must be at least 2")
    vertices = jax.lax.stop_gradient(vertices)
    normals = jax.lax.stop_gradient(normals)
    dtype = jnp.result_type(vertices.dtype, normals.dtype)
    n = vertices.shape[0]
    hs = jnp.linspace(h_min, h_max, num_samples, dtype=dtype)
    points = vertices[:, None, :] + hs[None, :, None] * normals[:, None, :]
    f = sdf_fn(points.reshape(n * num_samples, 3)).reshape(n, num_samples)
    f = jax.lax.stop_gradient(f).astype(dtype)
    crossing = (f[:, :-1] < 0) & (f[:, 1:] >= 0)  # (N, S-1): crossing between k and k+1
    found = jnp.any(crossing, axis=1)
    inside = jnp.all(f < 0, axis=1)
    # The first crossing; the last sample pair on a line inside throughout, 0 on other lines.
    k = jnp.where(found, jnp.argmax(crossing, axis=1), jnp.where(inside, num_samples - 2, 0))
    f_lower = jnp.take_along_axis(f, k[:, None], axis=1)[:, 0]
    f_upper = jnp.take_along_axis(f, k[:, None] + 1, axis=1)[:, 0]
    return found, hs[k], hs[k + 1], f_lower, f_upper


def bracket_near_guess(
    sdf_fn: SdfFn,
    vertices: jax.Array,
    normals: jax.Array,
    guess: jax.Array,
    half_width: float,
    h_min: float = -0.02,
    h_max: float = 0.08,
    num_samples: int = 5,
    chunk: int | None = None,
):
    """`bracket_first_crossing`'s outputs (each (N,)) from a guess (N,) of the heights, such
    as the previous frame's: the bracket [guess - half_width, guess + half_width] (within
    [h_min, h_max]) where it holds an inside -> outside sign change and the guess is a
    crossing (> h_min); `bracket_first_crossing` on every other line, `chunk` lines per
    call (default N / 32: a few lines miss in a typical frame) in a loop that runs as often
    as there are such lines, and never when there are none. Two SDF evaluations a line
    instead of num_samples where the surface moved less than half_width.

    A line whose surface crosses more than once can keep a later crossing than the first one
    `bracket_first_crossing` would find; `benchmarks/evaluation_cost.py` reports how far the
    two brackets' rollouts differ.
    """
    vertices = jax.lax.stop_gradient(vertices)
    normals = jax.lax.stop_gradient(normals)
    guess = jax.lax.stop_gradient(guess)
    n = vertices.shape[0]
    dtype = jnp.result_type(vertices.dtype, normals.dtype)
    lower = jnp.clip(guess - half_width, h_min, h_max).astype(dtype)
    upper = jnp.clip(guess + half_width, h_min, h_max).astype(dtype)
    ends = jnp.concatenate([vertices + lower[:, None] * normals, vertices + upper[:, None] * normals])
    f = jax.lax.stop_gradient(sdf_fn(ends)).astype(dtype).reshape(2, n)
    f_lower, f_upper = f[0], f[1]
    found = (guess > h_min) & (f_lower < 0) & (f_upper >= 0)
    chunk = min(n, max(1, n // 32) if chunk is None else chunk)

    def bracket_missed_lines(state):
        todo = state[0]
        # The next `chunk` lines still to bracket; index n (out of range) pads the last call.
        (lines,) = jnp.nonzero(todo, size=chunk, fill_value=n)
        take = jnp.minimum(lines, n - 1)
        full = bracket_first_crossing(sdf_fn, vertices[take], normals[take], h_min, h_max, num_samples)
        put = lambda x, y: x.at[lines].set(y.astype(x.dtype), mode="drop")  # noqa: E731
        return (put(todo, jnp.zeros_like(full[0])),) + tuple(put(x, y) for x, y in zip(state[1:], full))

    state = jax.lax.while_loop(lambda state: jnp.any(state[0]), bracket_missed_lines,
                               (~found, found, lower, upper, f_lower, f_upper))
    return state[1:]


def crossed(heights, h_min: float = -0.02, h_max: float = 0.08, num_samples: int = 5):
    """True (same shape as heights) where a height is a crossing of the surface, not one of
    the values of lines without one: h_min, or the last sample interval where lines inside
    throughout land. A crossing further out than h_max's last interval (over 5.5 cm for the
    paper's range) is not a body's surface either."""
    return (heights > h_min) & (heights < h_max - (h_max - h_min) / (num_samples - 1))


def inside_line_heights(found, lower, upper, f_lower, f_upper):
    """Heights (N,) of the lines that a bracket (each (N,), as `bracket_first_crossing`
    returns it) marks inside throughout (not found, both ends negative), and a mask (N,) of
    them: the ends interpolated with the weights |f| of the other end, as the original
    implementation's linear interpolation does, so that a line stays within its last sample
    interval. Not differentiated."""
    inside = ~found & (f_lower < 0) & (f_upper < 0)
    weight = jnp.abs(f_lower) / jnp.maximum(jnp.abs(f_lower) + jnp.abs(f_upper), jnp.finfo(lower.dtype).tiny)
    return jax.lax.stop_gradient(lower + weight * (upper - lower)), inside


def signed_heights(
    sdf_fn: SdfFn,
    vertices: jax.Array,
    normals: jax.Array,
    h_min: float = -0.02,
    h_max: float = 0.08,
    num_samples: int = 5,
    max_steps: int = 32,
    rtol: float | None = None,
    atol: float | None = None,
    return_mask: bool = False,
    guess: jax.Array | None = None,
    guess_half_width: float = 0.005,
) -> jax.Array | tuple[jax.Array, jax.Array]:
    """Signed heights ``(N,)`` of the zero level set of ``sdf_fn`` along the vertex normals.

    Args:
        sdf_fn: maps points ``(P, 3)`` to SDF values ``(P,)`` (negative inside). It may close
            over arrays or tracers (network parameters); gradients with respect to them are
            exact via the implicit function theorem. It must accept any ``P`` and be
            ``vmap``-able (it is called on ``(N * num_samples, 3)`` once, and on ``(1, 3)``
            inside the vertex-vmapped refinement).
        vertices: ``(N, 3)`` observer points on the body model.
        normals: ``(N, 3)`` unit normals.
        h_min, h_max: the height range; ``h_min`` is also the value where no crossing is found.
        num_samples: evenly spaced bracketing samples in ``[h_min, h_max]``.
        max_steps: cap on Illinois iterations (typically 5-10 are used). Hitting it is not an
            error: the current estimate (inside the current bracket) is returned.
        rtol, atol: tolerance on the height, ``atol + rtol * |h|`` (metres); defaults
            ``1e-6, 1e-7`` in float32 and ``1e-10, 1e-12`` in float64.
        return_mask: also return ``found`` ``(N,)`` bool, True where a crossing was bracketed.
        guess: ``(N,)`` heights near the expected ones (the previous frame's): the bracket
            comes from ``bracket_near_guess`` with ``guess_half_width`` (metres) instead of
            ``num_samples`` samples on every line.

    Returns:
        Heights ``(N,)`` in ``[h_min, h_max]`` (and ``found`` if ``return_mask``).

    Differentiable (reverse and forward mode) with respect to ``vertices``, ``normals`` and
    whatever ``sdf_fn`` closes over; vertices without a crossing (at ``h_min``, or inside
    throughout, near ``h_max``) get zero gradient. The
    bracketing is piecewise constant and not differentiated. Works under ``jax.jit`` and
    ``jax.vmap`` (e.g. over frames). Call it inside ``jax.jit``: eagerly, every call builds a
    new root function and so recompiles the solve. At a tangential crossing (``df/dh = 0``)
    the implicit derivative is genuinely infinite and the gradient is not finite.
    """
    vertices = jnp.asarray(vertices)
    normals = jnp.asarray(normals)
    dtype = jnp.result_type(vertices.dtype, normals.dtype, jnp.float32)
    vertices = vertices.astype(dtype)
    normals = normals.astype(dtype)
    d_rtol, d_atol = _default_tols(dtype)
    rtol = d_rtol if rtol is None else rtol
    atol = d_atol if atol is None else atol

    if guess is None:
        found, lower, upper, f_lower, f_upper = bracket_first_crossing(
            sdf_fn, vertices, normals, h_min, h_max, num_samples
        )
    else:
        found, lower, upper, f_lower, f_upper = bracket_near_guess(
            sdf_fn, vertices, normals, jnp.asarray(guess, dtype), guess_half_width, h_min, h_max, num_samples
        )
    inside_heights, inside = inside_line_heights(found, lower, upper, f_lower, f_upper)
    # Lines without a crossing solve h - h_min = 0 on [h_min - d, h_min + d].
    half = jnp.asarray(0.5 * (h_max - h_min), dtype)
    h_min_arr = jnp.asarray(h_min, dtype)
    lower = jnp.where(found, lower, h_min_arr - half)
    upper = jnp.where(found, upper, h_min_arr + half)
    f_lower = jnp.where(found, f_lower, -half)
    f_upper = jnp.where(found, f_upper, half)
    # First iterate: the false-position point of the bracket (f_lower < 0 <= f_upper).
    t = jnp.clip(f_lower / (f_lower - f_upper), 0.0, 1.0)
    y0 = lower + t * (upper - lower)

    solver = IllinoisRegulaFalsi(rtol=rtol, atol=atol)

    def line_fn(h, args):
        v, n, has_root = args
        f = sdf_fn((v + h * n)[None, :])[0].astype(h.dtype)
        return jnp.where(has_root, f, h - h_min)

    def solve_one(y0_i, v_i, n_i, found_i, lo_i, up_i, flo_i, fup_i):
        sol = optx.root_find(
            line_fn,
            solver,
            y0_i,
            args=(v_i, n_i, found_i),
            options=dict(lower=lo_i, upper=up_i, f_lower=flo_i, f_upper=fup_i),
            max_steps=max_steps,
            adjoint=optx.ImplicitAdjoint(),
            throw=False,
        )
        return sol.value

    h = jax.vmap(solve_one)(y0, vertices, normals, found, lower, upper, f_lower, f_upper)
    h = jnp.where(found, jnp.clip(h, h_min, h_max), jnp.where(inside, inside_heights, h_min_arr))
    if return_mask:
        return h, found
    return h
