import numpy as np
import pytest
import trimesh
from PIL import Image

from autoavatar_jax.render import (
    Camera,
    camera_for,
    error_colors,
    plot_error_vs_rollout,
    project,
    render_mesh,
    save_gif,
    save_png,
    side_by_side,
)

WHITE = np.array([255, 255, 255])


def front_camera(distance=10.0, width=384, height=512, fov_deg=30.0):
    """Looks down -z at the origin from +z, y up."""
    eye, up = np.array([0.0, 0.0, distance]), np.array([0.0, 1.0, 0.0])
    return Camera(eye, np.zeros(3), up, fov_deg, width, height)


def sphere(centre=(0.0, 0.0, 0.0), radius=1.0, subdivisions=4):
    mesh = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    return mesh.vertices + np.asarray(centre), mesh.faces


def silhouette(image, background=WHITE):
    return np.any(image != background, axis=-1)


def test_sphere_silhouette_area_and_shading():
    camera = front_camera()
    vertices, faces = sphere()
    image = render_mesh(vertices, faces, camera)
    assert image.shape == (512, 384, 3) and image.dtype == np.uint8
    focal = (camera.height / 2) / np.tan(np.radians(camera.fov_deg) / 2)
    # The exact radius is f r / sqrt(d^2 - r^2): r / d = 0.1 puts the approximation 0.5% high.
    r_px = focal * 1.0 / 10.0
    mask = silhouette(image)
    assert abs(mask.sum() / (np.pi * r_px**2) - 1) < 0.05
    rows, cols = np.nonzero(mask)
    assert abs(rows.mean() + 0.5 - 256) < 1 and abs(cols.mean() + 0.5 - 192) < 1  # a centred disc
    assert np.hypot(rows + 0.5 - 256, cols + 0.5 - 192).max() < r_px * 1.02

    brightness = image.astype(float).sum(axis=-1)
    centre = brightness[256, 192]
    angles = np.linspace(0, 2 * np.pi, 16, endpoint=False)
    rim_rows = (256 + 0.9 * r_px * np.sin(angles)).astype(int)
    rim = brightness[rim_rows, (192 + 0.9 * r_px * np.cos(angles)).astype(int)]
    assert np.all(centre > rim + 30)


def test_nearer_sphere_wins_whatever_the_order():
    camera = front_camera()
    focal = (camera.height / 2) / np.tan(np.radians(camera.fov_deg) / 2)
    red, blue = np.array([1.0, 0.0, 0.0]), np.array([0.0, 0.0, 1.0])
    rows, cols = np.mgrid[0:512, 0:384] + 0.5
    for near_colour, far_colour in ((red, blue), (blue, red)):
        near_v, near_f = sphere((-0.5, 0.0, 0.0))
        far_v, far_f = sphere((0.5, 0.0, -3.0))
        # Each sphere's disc from the small-sphere approximation, 2 px clear of its rim either way.
        near_distance = np.hypot(cols - (192 - focal * 0.5 / 10), rows - 256) - focal / 10
        far_distance = np.hypot(cols - (192 + focal * 0.5 / 13), rows - 256) - focal / 13
        overlap = (near_distance < -2) & (far_distance < -2)
        far_only = (far_distance < -2) & (near_distance > 2)
        assert overlap.sum() > 1000 and far_only.sum() > 1000
        for near_first in (True, False):
            parts = [(near_v, near_f, near_colour), (far_v, far_f, far_colour)]
            if not near_first:
                parts.reverse()
            meshes = [trimesh.Trimesh(v, f, process=False) for v, f, _ in parts]
            mesh = trimesh.util.concatenate(meshes)
            colours = np.concatenate([np.tile(c, (len(v), 1)) for v, _, c in parts])
            image = render_mesh(mesh.vertices, mesh.faces, camera, vertex_colors=colours)
            image = image.astype(int)
            near_channel, far_channel = int(np.argmax(near_colour)), int(np.argmax(far_colour))
            assert np.all(image[overlap, near_channel] > image[overlap, far_channel] + 20)
            assert np.all(image[far_only, far_channel] > image[far_only, near_channel] + 20)


def test_winding_does_not_matter():
    vertices, faces = sphere(subdivisions=3)
    camera = front_camera(distance=4.0)
    reference = render_mesh(vertices, faces, camera)
    assert np.array_equal(render_mesh(vertices, faces[:, ::-1], camera), reference)
    mixed = faces.copy()
    flip = np.random.default_rng(0).random(len(faces)) < 0.5
    mixed[flip] = mixed[flip][:, [0, 2, 1]]
    assert np.array_equal(render_mesh(vertices, mixed, camera), reference)


def test_camera_for_frames_boxes_and_sequences():
    rng = np.random.default_rng(1)
    box = trimesh.creation.box(extents=(0.6, 1.7, 0.3))
    box.apply_translation((2.0, -1.0, 0.5))
    inside = box.bounds[0] + rng.random((2000, 3)) * box.extents
    camera = camera_for(box.vertices)
    xy, depth = project(np.concatenate([box.vertices, inside]), camera)
    assert np.all(depth > 0)
    assert np.all((xy >= 0) & (xy <= [camera.width, camera.height]))
    # Framed tightly: the box spans most of its limiting dimension.
    span = (xy.max(axis=0) - xy.min(axis=0)) / [camera.width, camera.height]
    assert span.max() > 0.8
    assert not silhouette(render_mesh(box.vertices, box.faces, camera))[[0, -1]].any()

    # A sequence: one camera for the union, z-up this time.
    moved = box.vertices + [0.0, 3.0, 0.0]
    camera = camera_for([box.vertices, moved], up=(0.0, 0.0, 1.0), azimuth_deg=-30.0)
    xy, depth = project(np.concatenate([box.vertices, moved]), camera)
    assert np.all(depth > 0) and np.all((xy >= 0) & (xy <= [camera.width, camera.height]))
    stacked = camera_for(np.stack([box.vertices, moved]), up=(0.0, 0.0, 1.0), azimuth_deg=-30.0)
    assert all(np.array_equal(a, b) for a, b in zip(camera, stacked))


def test_empty_mesh_and_vertex_colours():
    camera = front_camera()
    vertices, _ = sphere()
    blank = render_mesh(vertices, np.zeros((0, 3), int), camera, background=(0.0, 0.5, 1.0))
    assert np.all(blank == [0, 128, 255])
    colours = error_colors(np.array([0.0, 0.5, 1.0, 2.0, np.nan]), vmax=1.0)
    assert colours.shape == (5, 3) and np.all((colours >= 0) & (colours <= 1))
    assert np.allclose(colours[2], colours[3])  # clipped at vmax
    assert colours[0].sum() < colours[1].sum() < colours[2].sum()  # viridis brightens
    with pytest.raises(ValueError, match="vmax"):
        error_colors(np.zeros(3), vmax=0.0)


def test_side_by_side_png_and_gif(tmp_path):
    camera = front_camera(width=96, height=128)
    frames = []
    for shift in np.linspace(-1.0, 1.0, 5):
        vertices, faces = sphere((shift, 0.0, 0.0), subdivisions=2)
        frames.append(render_mesh(vertices, faces, camera))
    panel = side_by_side(frames[:2], ["prediction", "scan"])
    assert panel.dtype == np.uint8 and panel.shape[1] == 192 and panel.shape[0] > 128
    assert np.any(panel[: panel.shape[0] - 128] < 128)  # label text in the band
    assert side_by_side(frames[:2]).shape == (128, 192, 3)
    # A label wider than its image takes more lines, and its ink stays above its own image.
    long_label = side_by_side(frames[:2], ["Pose+dPose (body prior, prior on head/hands/feet, dPose x60)", ""])
    band = long_label.shape[0] - 128
    assert band > 2 * (panel.shape[0] - 128)
    ink_columns = np.flatnonzero(np.any(long_label[:band] < 128, axis=(0, 2)))
    assert ink_columns.size and ink_columns.max() < 96, ink_columns.max()
    with pytest.raises(ValueError, match="labels"):
        side_by_side(frames[:2], ["only one"])

    save_png(tmp_path / "panel.png", panel)
    assert np.array_equal(np.asarray(Image.open(tmp_path / "panel.png").convert("RGB")), panel)

    save_gif(tmp_path / "out" / "seq.gif", frames, fps=10)
    with Image.open(tmp_path / "out" / "seq.gif") as gif:
        assert gif.n_frames == 5 and gif.size == (96, 128)
        assert gif.info["loop"] == 0 and gif.info["duration"] == 100
    assert [p.name for p in (tmp_path / "out").iterdir()] == ["seq.gif"]  # no temporary left


def test_plot_error_vs_rollout(tmp_path):
    results = {
        "interpolation": {
            "autoavatar": {"scan_to_pred_mm": {"1": 3.0, "2": 3.2, "4": 3.5, "8": 4.1},
                           "volume_change_mse": {"1": 0.1, "4": 0.2}},
            "pose": {"scan_to_pred_mm": {"1": 3.9, "2": 4.0, "8": None}},  # no volume metric
            "pose_dpose": {"scan_to_pred_mm": {"1": 3.5, "2": 3.7, "4": 3.8, "8": float("nan")},
                           "volume_change_mse": {"2": 0.3}},
        },
        # Two methods missing altogether, and one with no volume metric at all (a set too short
        # for any start records None there, as the evaluation writes it).
        "extrapolation": {"autoavatar": {"scan_to_pred_mm": {"1": 4.0, "16": 6.0}, "volume_change_mse": None}},
    }
    path = tmp_path / "plots" / "rollout.png"
    plot_error_vs_rollout(results, path)
    with Image.open(path) as image:
        assert image.format == "PNG" and image.width > 500 and image.height > 400
        pixels = np.asarray(image.convert("RGB"))
    assert len(np.unique(pixels.reshape(-1, 3), axis=0)) > 20  # lines, text, legend: not blank
    assert [p.name for p in path.parent.iterdir()] == ["rollout.png"]
