"""The original implementation's conventions (`model.original`, `model.official_conventions`),
each against an independent numpy statement of what the original computes."""

import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from autoavatar_jax.body.uv import from_uv, make_uv_layout, rasterize, to_uv
from autoavatar_jax.configs import get_config
from autoavatar_jax.model import features as F
from autoavatar_jax.model import original

from helpers import jit_once


def grid_sample(image, grid):
    """torch's F.grid_sample(bilinear, zeros, align_corners=False) of image (H,W,C) at grid
    (...,2) of (x, y) in [-1,1] -> (...,C)."""
    h, w = image.shape[:2]
    x = ((grid[..., 0] + 1) * w - 1) / 2
    y = ((grid[..., 1] + 1) * h - 1) / 2
    out = 0.0
    for yi, wy in ((np.floor(y), 1 - (y - np.floor(y))), (np.floor(y) + 1, y - np.floor(y))):
        for xi, wx in ((np.floor(x), 1 - (x - np.floor(x))), (np.floor(x) + 1, x - np.floor(x))):
            inside = (xi >= 0) & (xi < w) & (yi >= 0) & (yi < h)
            value = image[np.clip(yi, 0, h - 1).astype(int), np.clip(xi, 0, w - 1).astype(int)]
            out = out + (np.where(inside, wx * wy, 0.0))[..., None] * value
    return out


def test_copy_table_lists_copies_by_first_appearance_padded_with_the_first():
    # Vertex 0 has UV copies 3 and 1 (3 seen first), vertex 1 copy 0, vertex 2 copies 2 and 4.
    faces_uv = np.array([[3, 0, 2], [1, 0, 4]])
    v2uv = np.array([[1, 3], [0, -1], [2, 4]])
    layout = make_uv_layout(np.random.default_rng(0).uniform(0, 1, (5, 2)), faces_uv, v2uv)
    np.testing.assert_array_equal(original.copy_table(layout), [[3, 1], [0, 0], [2, 4]])


def test_the_raster_runs_v_down_the_rows_undilated(small_body):
    _, layout = small_body
    ours = rasterize(layout, 32, dilation=0.0)
    theirs = original.raster(layout, 32)
    np.testing.assert_array_equal(np.asarray(theirs.texel_vertices), np.asarray(ours.texel_vertices)[::-1])
    np.testing.assert_allclose(np.asarray(theirs.texel_weights), np.asarray(ours.texel_weights)[::-1], atol=1e-6)
    dilated = rasterize(layout, 32)
    assert np.asarray(dilated.texel_mask).sum() > np.asarray(theirs.texel_mask).sum()


def test_the_original_sampling_is_grid_sample_with_zero_padding_averaged_over_padded_copies(small_body):
    body, layout = small_body
    raster = original.raster(layout, 16)
    uv_map = np.random.default_rng(1).standard_normal((16, 16, 3))
    got = np.asarray(from_uv(raster, jnp.asarray(uv_map, jnp.float32)))
    table = original.copy_table(layout)
    grid = layout.verts_uv[table] * 2 - 1  # the original's [-1,1], v down the rows as its raster
    expected = grid_sample(uv_map, grid).mean(axis=1)
    np.testing.assert_allclose(got, expected, atol=1e-5)
    # Reads near the border lose weight to the zero padding, this project's clamp keeps it.
    ones = jnp.ones((16, 16, 1))
    assert float(from_uv(raster, ones).min()) < 0.99 < float(from_uv(rasterize(layout, 16), ones).min())


def test_a_checkpoints_raster_buffers_are_read_as_the_original_reads_them():
    rng = np.random.default_rng(2)
    s, n = 8, 5
    pix_to_v = rng.integers(-1, n, (s, s, 3))
    pix_to_v[pix_to_v[..., :1].repeat(3, -1) < 0] = -1
    bary_w = rng.uniform(0, 1, (s, s, 3))
    verts_uv = rng.uniform(-1, 1, (7, 2))
    v2uv = rng.integers(0, 7, (n, 2))
    raster = original.raster_from_buffers(pix_to_v, bary_w, verts_uv, v2uv)
    features = rng.standard_normal((n, 4))
    padded = np.concatenate([np.zeros((1, 4)), features])
    expected_map = (padded[pix_to_v + 1] * bary_w[..., None]).sum(axis=-2)
    np.testing.assert_allclose(np.asarray(to_uv(raster, jnp.asarray(features))), expected_map, atol=1e-6)
    np.testing.assert_allclose(np.asarray(from_uv(raster, jnp.asarray(expected_map, jnp.float32))),
                               grid_sample(expected_map, verts_uv[v2uv]).mean(axis=1), atol=1e-5)
    with pytest.raises(ValueError, match=r"\(S,S,3\)"):
        original.raster_from_buffers(pix_to_v[:, :4], bary_w, verts_uv, v2uv)


def test_the_original_quaternion_has_w_cos_half_angle_negative_past_pi():
    rng = np.random.default_rng(3)
    axes = rng.standard_normal((24, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    angles = np.linspace(0.0, 2 * np.pi - 0.1, 24)
    poses = np.concatenate([np.zeros(3), (axes * angles[:, None]).ravel()])[None]
    got = np.asarray(jit_once(original.quaternions)(poses.astype(np.float32)))[0]
    np.testing.assert_allclose(got[:, 0], np.cos(angles / 2), atol=1e-6)
    xyzw = Rotation.from_rotvec(axes * angles[:, None]).as_quat()
    same_rotation = np.minimum(np.abs(got - xyzw[:, [3, 0, 1, 2]]).max(1), np.abs(got + xyzw[:, [3, 0, 1, 2]]).max(1))
    assert same_rotation.max() < 1e-5
    ours = np.asarray(jit_once(F.quaternions)(poses.astype(np.float32)))[0]
    past_pi = angles > np.pi
    np.testing.assert_allclose(got[~past_pi], ours[~past_pi], atol=1e-5)
    np.testing.assert_allclose(got[past_pi], -ours[past_pi], atol=1e-5)


def test_the_feet_rule_takes_the_magnitude_on_the_outer_side_far_from_the_observers():
    sdf = jnp.array([-0.01, -0.01, -0.01, -0.01, 0.02])
    distance = jnp.array([[0.05] * 4, [0.05] * 4, [0.01] * 4, [0.05] * 4, [0.05] * 4])
    cosine = jnp.array([[0.5] * 4, [-0.5] * 4, [0.5] * 4, [0.5] * 4, [0.5] * 4])
    feet = jnp.array([1.0, 1.0, 1.0, 0.25, 1.0])
    got = np.asarray(original.feet_rule(sdf, distance, cosine, feet))
    # outside and far: |sdf|; behind the observer; near the observers; a quarter feet; positive.
    np.testing.assert_allclose(got, [0.01, -0.01, -0.01, 0.25 * 0.01 + 0.75 * -0.01, 0.02], atol=1e-7)


def _reference_encoding(sdf, h_min, h_max):
    """The original's procedure line by line, for sdf(h) of one line."""
    offsets = np.linspace(h_min, h_max, 5)
    values = [sdf(h) for h in offsets]
    outer = next((i for i, v in enumerate(values) if v >= 0), 4)
    inner = max(outer - 1, 0)
    low, high, f_low, f_high = offsets[inner], offsets[outer], values[inner], values[outer]
    for _ in range(2):
        mid = (low + high) / 2
        if sdf(mid) <= 0:
            low, f_low = mid, sdf(mid)
        else:
            high, f_high = mid, sdf(mid)
    total = abs(f_low) + abs(f_high)
    if inner == outer or total <= 1e-10:
        return (low + high) / 2
    return abs(f_high) / total * low + abs(f_low) / total * high


def test_the_original_reencoding_follows_its_five_samples_two_bisections_and_interpolation():
    rng = np.random.default_rng(4)
    n = 64
    vertices = rng.standard_normal((n, 3))
    normals = rng.standard_normal((n, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    # A curved surface per line: sdf(h) = h - c + a h^2, crossing anywhere in the range, and
    # lines that are outside at once (c < h_min) or inside throughout (c > h_max).
    crossing = np.concatenate([rng.uniform(-0.02, 0.08, n - 4), [-0.05, -0.03, 0.1, 0.2]])
    curve = rng.uniform(-3, 3, n)

    def field(points):
        # The points come line by line: (N * samples, 3), line-major.
        local = np.asarray(points, np.float64).reshape(n, -1, 3)
        h = np.einsum("nkc,nc->nk", local - vertices[:, None], normals)
        return jnp.asarray((h - crossing[:, None] + curve[:, None] * h**2).reshape(-1))

    got = np.asarray(original.encode_heights(field, jnp.asarray(vertices), jnp.asarray(normals), -0.02, 0.08))
    expected = [_reference_encoding(lambda h, i=i: h - crossing[i] + curve[i] * h**2, -0.02, 0.08) for i in range(n)]
    np.testing.assert_allclose(got, expected, atol=1e-6)
    assert got[-4] == pytest.approx(-0.02) and got[-1] > 0.055


def test_official_conventions_need_the_papers_model():
    with pytest.raises(ValueError, match="model.additions=none"):
        get_config("quick", model=dict(official_conventions=True))
