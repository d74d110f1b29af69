import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

from autoavatar_jax.body import uv

from helpers import jit_once


def grid_plane(n=21):
    xs, ys = np.meshgrid(np.linspace(0, 1, n), np.linspace(0, 1, n))
    vertices = np.stack([xs.ravel(), ys.ravel(), 0.3 * xs.ravel() - 0.2 * ys.ravel()], axis=1)
    idx = np.arange(n * n).reshape(n, n)
    lower = np.stack([idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, 1:].ravel()], axis=1)
    upper = np.stack([idx[:-1, :-1].ravel(), idx[1:, 1:].ravel(), idx[1:, :-1].ravel()], axis=1)
    return vertices, np.concatenate([lower, upper])


def linear_features(vertices):
    return jnp.asarray(vertices @ np.array([[2.0, -1.0], [1.0, 0.5], [0.0, 3.0]]) + 0.25, jnp.float32)


def two_chart_plane(n=21):
    """The plane cut along x = 0.5 into two UV charts; seam vertices get two UV copies."""
    vertices, faces = grid_plane(n)
    centroid_x = vertices[faces].mean(axis=1)[:, 0]
    verts_uv, faces_uv, owner = [], np.zeros_like(faces), []
    for chart, selected in enumerate([centroid_x < 0.5, centroid_x >= 0.5]):
        used = np.unique(faces[selected])
        base = len(owner)
        remap = np.full(len(vertices), -1)
        remap[used] = base + np.arange(len(used))
        uv_xy = vertices[used, :2] * np.array([0.45, 0.9]) + np.array([0.05 + 0.25 * chart, 0.05])
        if chart == 1:
            uv_xy[:, 0] += 0.2
        verts_uv.append(uv_xy)
        owner.extend(used)
        faces_uv[selected] = remap[faces[selected]]
    return vertices, faces, uv.layout_from_uv_to_vertex(
        np.concatenate(verts_uv), faces_uv, np.asarray(owner), len(vertices)
    )


def test_linear_function_round_trips_exactly_on_a_plane():
    vertices, faces = grid_plane()
    layout = uv.layout_from_uv_to_vertex(vertices[:, :2] * 0.9 + 0.05, faces, np.arange(len(vertices)), len(vertices))
    f = linear_features(vertices)
    for resolution in (32, 64, 128):
        raster = uv.rasterize(layout, resolution)
        uv_map = uv.to_uv(raster, f)
        assert uv_map.shape == (resolution, resolution, 2)
        np.testing.assert_allclose(uv.from_uv(raster, uv_map), f, atol=2e-5)


def test_uv_map_matches_direct_interpolation_at_texel_centres():
    vertices, faces = grid_plane()
    uv_coords = vertices[:, :2] * 0.9 + 0.05
    layout = uv.layout_from_uv_to_vertex(uv_coords, faces, np.arange(len(vertices)), len(vertices))
    raster = uv.rasterize(layout, 40, dilation=0.0)
    uv_map = np.asarray(uv.to_uv(raster, linear_features(vertices)))
    # The UV map of a plane is affine in (u, v): the value at a texel centre is the feature
    # of the 3D point whose UV coordinates are that centre.
    rows, cols = np.nonzero(np.asarray(raster.texel_mask))
    u = (cols + 0.5) / 40
    v = 1 - (rows + 0.5) / 40
    xy = (np.stack([u, v], axis=1) - 0.05) / 0.9
    point = np.stack([xy[:, 0], xy[:, 1], 0.3 * xy[:, 0] - 0.2 * xy[:, 1]], axis=1)
    np.testing.assert_allclose(uv_map[rows, cols], linear_features(point), atol=1e-5)
    assert not np.any(uv_map[~np.asarray(raster.texel_mask)])


def test_seam_copies_are_averaged():
    vertices, faces, layout = two_chart_plane()
    v2uv = layout.v2uv
    on_seam = np.isclose(vertices[:, 0], 0.5)
    assert np.all((v2uv[on_seam] >= 0).sum(axis=1) == 2)
    assert np.all((v2uv[~on_seam] >= 0).sum(axis=1) == 1)
    raster = uv.rasterize(layout, 128)
    f = linear_features(vertices)
    np.testing.assert_allclose(uv.from_uv(raster, uv.to_uv(raster, f)), f, atol=2e-5)
    # A map that is 1 on the first chart and 3 on the second reads 2 on the seam.
    uv_map = jnp.where(jnp.arange(128)[None, :, None] < 0.5 * 128, 1.0, 3.0) * jnp.ones((128, 128, 1))
    values = np.asarray(uv.from_uv(raster, uv_map))[:, 0]
    np.testing.assert_allclose(values[on_seam], 2.0, atol=1e-6)


def test_batched_and_differentiable():
    vertices, faces, layout = two_chart_plane(9)
    raster = uv.rasterize(layout, 32)
    f = jax.random.normal(jax.random.key(0), (2, 3, len(vertices), 4))
    batched = uv.to_uv(raster, f)
    assert batched.shape == (2, 3, 32, 32, 4)
    np.testing.assert_allclose(batched[1, 2], uv.to_uv(raster, f[1, 2]), atol=1e-6)
    back = uv.from_uv(raster, batched)
    assert back.shape == f.shape
    check_grads(lambda x: uv.from_uv(raster, uv.to_uv(raster, x)), (f[0, 0],), order=1, modes=["rev"])
    jitted = jit_once(uv.to_uv)(raster, f)
    np.testing.assert_allclose(jitted, batched, atol=1e-6)


def test_obj_and_npz_round_trips(tmp_path):
    vertices, faces, layout = two_chart_plane(7)
    path = tmp_path / "template.obj"
    uv.save_obj_uv(path, vertices, faces, layout)
    v, f, loaded = uv.load_obj_uv(path)
    np.testing.assert_allclose(v, vertices, atol=1e-6)
    np.testing.assert_array_equal(f, faces)
    np.testing.assert_allclose(loaded.verts_uv, layout.verts_uv, atol=1e-7)
    np.testing.assert_array_equal(loaded.mesh_faces, faces)
    assert uv.load_uv_layout(path, len(vertices)).num_vertices == len(vertices)

    npz = tmp_path / "layout.npz"
    uv.save_uv_layout(npz, layout)
    again = uv.load_uv_layout(npz)
    np.testing.assert_array_equal(again.verts_uv, layout.verts_uv)
    np.testing.assert_array_equal(again.faces_uv, layout.faces_uv)
    np.testing.assert_array_equal(again.uv_to_vertex, layout.uv_to_vertex)

    # The original implementation's arrays: verts_uv in [-1,1] and v2uv padded with -1.
    signed = tmp_path / "signed.npz"
    np.savez(signed, verts_uv=layout.verts_uv * 2 - 1, faces_uv=layout.faces_uv, v2uv=layout.v2uv)
    np.testing.assert_allclose(uv.load_uv_layout(signed).verts_uv, layout.verts_uv, atol=1e-12)


def test_obj_polygons_are_fanned(tmp_path):
    path = tmp_path / "quad.obj"
    path.write_text("v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nvt 0 0\nvt 1 0\nvt 1 1\nvt 0 1\nf 1/1 2/2 3/3 4/4\n")
    _, faces, layout = uv.load_obj_uv(path)
    np.testing.assert_array_equal(faces, [[0, 1, 2], [0, 2, 3]])
    np.testing.assert_array_equal(layout.mesh_faces, faces)


def test_bad_layouts_are_refused(tmp_path):
    with pytest.raises(FileNotFoundError, match="missing.obj"):
        uv.load_uv_layout(tmp_path / "missing.obj")
    no_vt = tmp_path / "plain.obj"
    no_vt.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    with pytest.raises(ValueError, match="plain.obj:4: face record without texture"):
        uv.load_uv_layout(no_vt)
    partial = tmp_path / "partial.npz"
    np.savez(partial, verts_uv=np.zeros((3, 2)), faces_uv=np.zeros((1, 3), int))
    with pytest.raises(ValueError, match=r"partial.npz.*v2uv"):
        uv.load_uv_layout(partial)
    with pytest.raises(ValueError, match="2 of 5 mesh vertices have no UV"):
        uv.layout_from_uv_to_vertex(np.zeros((3, 2)), np.array([[0, 1, 2]]), np.array([0, 1, 2]), 5)
    with pytest.raises(ValueError, match="unknown UV layout format"):
        (tmp_path / "layout.txt").write_text("")
        uv.load_uv_layout(tmp_path / "layout.txt")
    vertices, faces, layout = two_chart_plane(5)
    good = tmp_path / "good.obj"
    uv.save_obj_uv(good, vertices, faces, layout)
    with pytest.raises(ValueError, match="covers 25 mesh vertices, the body model has 30"):
        uv.load_uv_layout(good, 30)


def texel_size_in_metres(vertices, layout, resolution):
    """Per-vertex edge length (m) of one texel, from the 3D/UV area ratio of its faces."""
    faces = layout.mesh_faces
    tri = vertices[faces]
    area_3d = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    tuv = layout.verts_uv[layout.faces_uv]
    e1, e2 = tuv[:, 1] - tuv[:, 0], tuv[:, 2] - tuv[:, 0]
    area_uv = 0.5 * np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])
    scale = np.sqrt(area_3d / np.maximum(area_uv, 1e-20)) / resolution
    per_vertex = np.zeros(len(vertices))
    np.maximum.at(per_vertex, faces.reshape(-1), np.repeat(scale, 3))
    return per_vertex


@pytest.mark.parametrize("resolution", [128, 256])
def test_synthetic_body_round_trip_within_texel_error(synthetic, resolution):
    model, layout = synthetic
    vertices = np.asarray(model.v_template, np.float64)
    frequency = 2 * np.pi / 0.5
    f = np.stack([np.sin(frequency * vertices[:, 0]) * np.cos(frequency * vertices[:, 1]),
                  np.cos(frequency * vertices[:, 2] + vertices[:, 1])], axis=1)
    gradient_bound = np.sqrt(2) * frequency
    raster = uv.rasterize(layout, resolution)
    error = np.abs(np.asarray(uv.from_uv(raster, uv.to_uv(raster, jnp.asarray(f, jnp.float32)))) - f).max(axis=1)
    # A bilinear read mixes texels within one texel of the sample, each an interpolation of the
    # vertex values within one texel of it: the error is at most two texels' worth of change.
    bound = 2.0 * gradient_bound * texel_size_in_metres(vertices, layout, resolution)
    assert np.all(error <= bound), float((error / bound).max())
    assert np.median(error) < 0.02
