"""The preprocessing cache: layout, ground-truth accuracy against the generator's exact surface,
scan cleaning, its body copy, resumption, settings guard and bad input."""

import dataclasses
import hashlib
import json
import os
import re
import shutil

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

from autoavatar_jax import files
from autoavatar_jax.body.io import load_body_model
from autoavatar_jax.body.model import lbs, pose_body
from autoavatar_jax.body.uv import load_uv_layout
from autoavatar_jax.configs import get_config
from autoavatar_jax.data import formats, prepare
from autoavatar_jax.data.cache import Cache
from autoavatar_jax.data.synthetic4d import SUBJECT, generate_subject

from helpers import count_writes

SEQUENCES = ("jumping_jacks", "chicken_wings", "one_leg_jump")
FRAMES = 6
H_MIN, H_MAX = -0.02, 0.08


@pytest.fixture(scope="module")
def subject(tmp_path_factory, small_body):
    """A tiny synthetic subject and its quick-preset cache, prepared once:
    (data root, cache, body, loaded arrays per sequence)."""
    root = tmp_path_factory.mktemp("synthetic")
    generate_subject(root, frames=FRAMES, sequences=list(SEQUENCES), body=small_body, show_progress=False)
    cache = tmp_path_factory.mktemp("cache") / "cache"
    prepare.prepare_cache(root, SUBJECT, cache, show_progress=False)
    arrays = {name: loaded(cache, name) for name in SEQUENCES}
    return root, cache, prepare.load_subject_body(root, SUBJECT), arrays


def loaded(cache, name):
    """A sequence's arrays, read into memory (a fresh Cache: no memory maps kept from before)."""
    return {key: np.array(value) for key, value in Cache(cache).arrays(name).items()}


def posed(body, poses):
    return pose_body(body.model, poses)


def files_under(folder):
    found = (os.path.join(d, f) for d, _, names in os.walk(folder) for f in names)
    return sorted(os.path.relpath(path, folder) for path in found)


# --- layout ----------------------------------------------------------------------------------


def test_cache_layout_and_shapes(subject):
    _, cache, body, _ = subject
    n = body.model.num_vertices
    expected = [".lock", "manifest.json", "settings.json", "body/model.npz", "body/uv.npz"] + [
        f"{name}/{f}"
        for name in SEQUENCES
        for f in [f"{a}.npy" for a in prepare.ARRAY_NAMES] + ["sequence.json"]
    ]
    assert files_under(cache) == sorted(expected)
    opened = Cache(cache)
    assert opened.height_range == (H_MIN, H_MAX)
    for name in SEQUENCES:
        a = opened.arrays(name)
        assert set(a) == set(prepare.ARRAY_NAMES)
        assert all(isinstance(array, np.memmap) for array in a.values())
        assert not any(array.flags.writeable for array in a.values())
        # Memoised: the same memory maps again, one array at a time or all together.
        assert opened.array(name, "heights") is a["heights"]
        shapes = {key: array.shape for key, array in a.items()}
        assert shapes["poses"] == (FRAMES, 75)
        assert shapes["heights"] == (FRAMES, n)
        assert shapes["points"] == shapes["normals"] == (FRAMES, 4096, 3)
        assert shapes["scan_vertex_offsets"] == shapes["scan_face_offsets"] == (FRAMES + 1,)
        for key in ("poses", "heights", "points", "normals", "scan_vertices"):
            assert a[key].dtype == np.float32, key
        assert a["scan_faces"].dtype == np.int32
        assert a["scan_vertex_offsets"].dtype == a["scan_face_offsets"].dtype == np.int64
        v_off, f_off = a["scan_vertex_offsets"], a["scan_face_offsets"]
        assert v_off[0] == f_off[0] == 0
        assert v_off[-1] == len(a["scan_vertices"]) and f_off[-1] == len(a["scan_faces"])
        assert np.all(np.diff(v_off) > 0) and np.all(np.diff(f_off) > 0)
        for t in range(FRAMES):
            vertices, faces = opened.scan(name, t)
            assert vertices.dtype == np.float32 and faces.dtype == np.int32
            np.testing.assert_array_equal(vertices, a["scan_vertices"][v_off[t] : v_off[t + 1]])
            np.testing.assert_array_equal(faces, a["scan_faces"][f_off[t] : f_off[t + 1]])
            assert faces.min() == 0 and faces.max() == len(vertices) - 1
            # Unreferenced vertices were dropped.
            assert len(np.unique(faces)) == len(vertices)
            # Decimated to about 10000 vertices (20000 faces) from a larger scan; the holes'
            # boundaries take some more vertices for the same faces.
            assert 8000 < len(vertices) <= 11000
        assert np.all(np.isfinite(a["heights"]))
        assert a["heights"].min() >= H_MIN and a["heights"].max() <= H_MAX
        # Most heights sit inside the search range, so they were found, not defaulted.
        assert np.mean(a["heights"] > H_MIN) > 0.7


def test_manifest(subject):
    root, cache, body, _ = subject
    opened = Cache(cache)
    manifest = opened.manifest
    assert manifest["subject"] == SUBJECT and manifest["gender"] == "male"
    assert manifest["data_root"] == os.path.abspath(root)
    # The settings are the scan settings themselves, not a preset's name.
    assert "preset" not in manifest
    assert manifest["settings"] == {
        "h_min": H_MIN, "h_max": H_MAX, "crop_margin_m": 0.1, "outlier_distance_m": 0.1,
        "decimation_vertices": 10000, "points": 4096,
    }  # fmt: skip
    assert manifest["settings"] == dataclasses.asdict(prepare.PreprocessSettings.of(get_config("quick")))
    assert opened.sequences == manifest["sequences"]
    model_file = formats.body_model_paths(root, "male").model
    with np.load(model_file) as f:
        digest = hashlib.sha256(f["v_template"].astype(np.float32).tobytes())
        digest.update(f["f"].astype(np.int32).tobytes())
    assert manifest["body_model"]["sha256"] == digest.hexdigest() == body.sha256
    assert manifest["body_model"]["path"] == os.path.abspath(model_file)
    assert manifest["body_model"]["num_vertices"] == 2500
    assert set(manifest["sequences"]) == set(SEQUENCES)
    for name in SEQUENCES:
        info = manifest["sequences"][name]
        assert info["frames"] == FRAMES and info["source"] == name
        assert info["frame_numbers"] == list(range(FRAMES))
    assert set(manifest["versions"]) == {"numpy", "jax", "trimesh", "autoavatar_jax"}
    assert manifest["ray_engine"] == ("embree" if trimesh.ray.has_embree else "trimesh")
    assert manifest["split"]["extrapolation"] == [["one_leg_jump", 0, FRAMES]]
    assert manifest["split"]["interpolation"] == [["chicken_wings", FRAMES // 2, FRAMES]]
    assert opened.split("extrapolation") == [("one_leg_jump", 0, FRAMES)]
    assert opened.split("interpolation") == [("chicken_wings", FRAMES // 2, FRAMES)]
    with open(os.path.join(cache, "settings.json")) as f:
        settings = json.load(f)
    assert set(settings) == {"subject", "data_root", "settings", "body_model"}
    for key in settings:
        assert settings[key] == manifest[key]


def test_split_covers_every_frame_once(subject):
    _, cache, _, _ = subject
    manifest = Cache(cache).manifest
    cover = {name: np.zeros(info["frames"], int) for name, info in manifest["sequences"].items()}
    for ranges in manifest["split"].values():
        for name, start, stop in ranges:
            cover[name][start:stop] += 1
    for name, counts in cover.items():
        np.testing.assert_array_equal(counts, 1, err_msg=name)


def test_poses_are_the_fitted_poses(subject):
    root, _, body, arrays = subject
    for name in SEQUENCES:
        with np.load(os.path.join(root, "truth", SUBJECT, f"{name}.npz")) as truth:
            fitted = truth["fitted_poses"]
        # Compared posed, since axis-angles of near-pi rotations have two spellings.
        ours = np.asarray(lbs(body.model, arrays[name]["poses"]).vertices)
        theirs = np.asarray(lbs(body.model, fitted).vertices)
        assert np.abs(ours - theirs).max() < 1e-4


# --- ground truth ----------------------------------------------------------------------------


def box(extents, centre, flip=False):
    mesh = trimesh.creation.box(extents, trimesh.transformations.translation_matrix(centre))
    return mesh.vertices, mesh.faces[:, ::-1] if flip else mesh.faces


def test_ray_heights_take_the_first_exit_within_range_and_h_max_inside_throughout():
    big_v, big_f = box([1.0, 1.0, 1.0], [0.0, 0.0, 0.0])
    small_v, small_f = box([0.1, 0.1, 0.02], [0.0, 0.0, 0.61])
    vertices = np.concatenate([big_v, small_v])
    faces = np.concatenate([big_f, small_f + len(big_v)])
    points = np.array([
        [0.01, 0.02, 0.47],  # inside, leaves the top at 0.5: h = 0.03
        [0.01, 0.02, 0.30],  # inside, the top is out of reach: inside throughout, h_max
        [0.01, 0.02, 0.58],  # outside: enters the small box at 0.60 (ignored), leaves at 0.62
        [0.30, 0.20, 0.45],  # leaves the top at 0.5 before reaching anything else: h = 0.05
        [0.01, 0.02, 0.99],  # outside everything: h_min
    ])  # fmt: skip
    normals = np.tile([0.0, 0.0, 1.0], (len(points), 1))
    heights = prepare.ray_heights(vertices, faces, points, normals, H_MIN, H_MAX)
    np.testing.assert_allclose(heights, [0.03, H_MAX, 0.04, 0.05, H_MIN], atol=1e-6)
    # Inward-wound faces are entered, never left, where the outward ones were left.
    flipped = prepare.ray_heights(vertices, faces[:, ::-1], points, normals, H_MIN, H_MAX)
    np.testing.assert_allclose(flipped, [H_MIN, H_MIN, 0.02, H_MIN, H_MIN], atol=1e-6)


def test_heights_match_the_exact_surface(subject):
    root, _, body, arrays = subject
    faces = np.asarray(body.model.faces)
    errors, at_h_min, compared = [], [], []
    for name in SEQUENCES:
        with np.load(os.path.join(root, "truth", SUBJECT, f"{name}.npz")) as truth:
            registration = truth["registration"]
        vertices, normals = posed(body, arrays[name]["poses"])
        for t in range(FRAMES):
            exact = prepare.ray_heights(
                registration[t], faces, vertices[t], normals[t], H_MIN, H_MAX
            )
            cached = arrays[name]["heights"][t]
            found = (exact > H_MIN) & (cached > H_MIN)
            errors.append(np.abs(exact - cached)[found])
            at_h_min.append(np.mean(cached <= H_MIN))
            compared.append(np.mean(found))
    errors = np.concatenate(errors)
    median, p90 = np.median(errors), np.percentile(errors, 90)
    print(
        f"\nheight error vs exact surface: median {1000 * median:.2f} mm, 90th percentile "
        f"{1000 * p90:.2f} mm; cached heights at h_min {100 * np.mean(at_h_min):.1f} %; "
        f"compared {100 * np.mean(compared):.1f} % of vertices"
    )
    assert median <= 0.002
    assert p90 <= 0.005
    assert np.mean(compared) > 0.7


def test_flipped_scan_gives_the_same_heights(subject):
    root, cache, body, arrays = subject
    vertices, normals = posed(body, arrays["jumping_jacks"]["poses"][:1])
    scan_v, scan_f = formats.read_scan(formats.scan_path(root, SUBJECT, "jumping_jacks", 0))
    settings = prepare.PreprocessSettings.of(get_config("quick"))
    assert dataclasses.asdict(settings) == Cache(cache).manifest["settings"]
    frame = prepare.prepare_frame(scan_v, scan_f, vertices[0], normals[0], settings, 0)
    flipped = prepare.prepare_frame(scan_v, scan_f[:, ::-1], vertices[0], normals[0], settings, 0)
    difference = np.abs(frame["heights"] - flipped["heights"])
    # Decimation may break ties differently on the flipped input: the surface is the same, but
    # a line that crosses it more than once (between arm and torso, at the fused fingers) may
    # take another crossing first on a few vertices.
    assert np.median(difference) == 0.0 and np.mean(difference > 0.002) < 0.005, np.sort(difference)[-20:]
    np.testing.assert_array_equal(frame["heights"], arrays["jumping_jacks"]["heights"][0])


def test_surface_points_lie_on_the_scan_with_unit_outward_normals(subject):
    _, cache, body, arrays = subject
    for name in SEQUENCES:
        vertices, normals = posed(body, arrays[name]["poses"])
        for t in (0, FRAMES - 1):
            mesh = trimesh.Trimesh(*Cache(cache).scan(name, t), process=False)
            points, point_normals = arrays[name]["points"][t], arrays[name]["normals"][t]
            _, distance, _ = trimesh.proximity.closest_point(mesh, points)
            assert distance.max() < 1e-5
            np.testing.assert_allclose(np.linalg.norm(point_normals, axis=1), 1.0, atol=1e-6)
            _, nearest = cKDTree(vertices[t]).query(points)
            assert np.mean(np.einsum("pa,pa->p", point_normals, normals[t][nearest]) > 0) > 0.95
    # Each frame draws its own points.
    points = arrays["jumping_jacks"]["points"]
    assert not np.array_equal(points[0], points[1])


def test_outlier_fragments_are_gone(subject):
    root, cache, body, arrays = subject
    raw_far = 0
    for name in SEQUENCES:
        vertices, _ = posed(body, arrays[name]["poses"])
        for t in range(FRAMES):
            tree = cKDTree(vertices[t])
            scan_vertices, _ = Cache(cache).scan(name, t)
            assert tree.query(scan_vertices)[0].max() <= 0.1
            raw, _ = formats.read_scan(formats.scan_path(root, SUBJECT, name, t))
            raw_far += np.sum(tree.query(raw)[0] > 0.1)
    # The raw scans do carry fragments, so the check above is not vacuous.
    assert raw_far > 0


# --- the body copy ---------------------------------------------------------------------------


def test_cache_is_self_contained(subject, tmp_path):
    root, cache, body, _ = subject
    opened = Cache(cache)
    copied = opened.body()
    for field in ("v_template", "faces", "lbs_weights", "J_regressor", "posedirs", "shapedirs"):
        ours, theirs = np.asarray(getattr(copied, field)), np.asarray(getattr(body.model, field))
        assert ours.dtype == theirs.dtype, field
        np.testing.assert_array_equal(ours, theirs, err_msg=field)
    assert copied.parents == body.model.parents
    layout = opened.uv_layout()
    original = load_uv_layout(formats.body_model_paths(root, "male").uv_template, body.model.num_vertices)
    assert layout.num_vertices == original.num_vertices == body.model.num_vertices
    np.testing.assert_array_equal(layout.faces_uv, original.faces_uv)
    np.testing.assert_array_equal(layout.uv_to_vertex, original.uv_to_vertex)
    np.testing.assert_allclose(layout.verts_uv, original.verts_uv, rtol=0, atol=1e-7)
    # A copy elsewhere reads them from its own files.
    moved = copy_cache(cache, tmp_path / "moved")
    np.testing.assert_array_equal(Cache(moved).body().v_template, body.model.v_template)
    np.testing.assert_array_equal(Cache(moved).uv_layout().faces_uv, original.faces_uv)
    # A body file that is not the one the manifest records is refused.
    with np.load(moved / "body" / "model.npz") as f:
        fields = {key: f[key] for key in f.files}
    fields["v_template"] = fields["v_template"] + np.float32(0.001)
    np.savez(moved / "body" / "model.npz", **fields)
    with pytest.raises(ValueError, match=r"model\.npz is not the body model .*manifest\.json records"):
        Cache(moved).body()


def test_body_copy_has_the_subjects_betas_baked(data_copy, tmp_path, monkeypatch):
    betas = np.zeros(16)
    betas[:3] = [1.5, -1.0, 0.5]
    formats.write_shape_npz(formats.shape_path(data_copy, SUBJECT), betas, "male")
    body = prepare.load_subject_body(data_copy, SUBJECT)
    assert body.betas_baked > 0

    def interrupted(*args):
        raise KeyboardInterrupt

    # The body is copied before any frame is computed.
    monkeypatch.setattr(prepare, "_prepare_scan", interrupted)
    out = tmp_path / "c"
    with pytest.raises(KeyboardInterrupt):
        prepare.prepare_cache(data_copy, SUBJECT, out, show_progress=False)
    copied = load_body_model(out / "body" / "model.npz")
    raw = load_body_model(formats.body_model_paths(data_copy, "male").model)
    np.testing.assert_array_equal(copied.v_template, body.model.v_template)
    # The betas made a difference, so the copy is the shaped template, not the file's.
    assert np.abs(np.asarray(copied.v_template) - np.asarray(raw.v_template)).max() > 1e-3
    with open(out / "settings.json") as f:
        assert json.load(f)["body_model"]["betas_baked"] == body.betas_baked


def test_check_model_refuses_another_height_range(subject):
    _, cache, _, _ = subject
    opened = Cache(cache)
    model = get_config("quick").model
    assert (model.h_min, model.h_max) == (H_MIN, H_MAX)
    opened.check_model(model)
    other = dataclasses.replace(model, h_max=0.1)
    message = re.escape(f"[{H_MIN}, {H_MAX}]") + ".*" + re.escape(f"[{H_MIN}, 0.1]")
    with pytest.raises(ValueError, match=message):
        opened.check_model(other)
    # Nor does it build a model's body context for one.
    with pytest.raises(ValueError, match=message):
        opened.context(other)


# --- resumption and the settings guard --------------------------------------------------------


def copy_cache(cache, tmp_path):
    copy = tmp_path / "cache"
    shutil.copytree(cache, copy)
    return copy


def test_resumes_after_an_interruption(subject, tmp_path, monkeypatch):
    root, cache, _, arrays = subject
    copy = copy_cache(cache, tmp_path)
    target = "chicken_wings"
    for array in prepare.ARRAY_NAMES:
        os.remove(copy / target / f"{array}.npy")
    os.remove(copy / target / "sequence.json")
    os.remove(copy / "manifest.json")

    real = prepare._prepare_scan
    calls = []

    def interrupted(data_root, sequence, t, *args):
        if len(calls) == 2:
            raise KeyboardInterrupt
        calls.append((sequence.name, t))
        return real(data_root, sequence, t, *args)

    monkeypatch.setattr(prepare, "_prepare_scan", interrupted)
    with pytest.raises(KeyboardInterrupt):
        prepare.prepare_cache(root, SUBJECT, copy, show_progress=False)
    frames_dir = copy / target / "frames"
    assert sorted(os.listdir(frames_dir)) == ["000000.npz", "000001.npz", "frame_numbers.json"]
    assert not (copy / "manifest.json").exists()
    with pytest.raises(FileNotFoundError, match=r"manifest\.json not found.*not a finished preprocessing cache"):
        Cache(copy)
    # What a kill in the middle of writing leaves behind.
    (frames_dir / ".000002.npz.dead.tmp").write_bytes(b"half a file")
    (copy / target / ".heights.npy.dead.tmp").write_bytes(b"half a file")

    calls.clear()

    def counted(data_root, sequence, t, *args):
        calls.append((sequence.name, t))
        return real(data_root, sequence, t, *args)

    monkeypatch.setattr(prepare, "_prepare_scan", counted)
    writes = count_writes(monkeypatch, files)
    manifest = prepare.prepare_cache(root, SUBJECT, copy, show_progress=False)
    assert calls == [(target, t) for t in range(2, FRAMES)]
    # The finished sequences and the body are not written again, only the interrupted sequence
    # and the manifest.
    assert {os.path.relpath(w, copy).split(os.sep)[0] for w in writes} == {target, "manifest.json"}, writes
    for name in SEQUENCES:
        resumed = loaded(copy, name)
        for key in prepare.ARRAY_NAMES:
            np.testing.assert_array_equal(resumed[key], arrays[name][key], err_msg=f"{name} {key}")
            assert resumed[key].dtype == arrays[name][key].dtype
    assert files_under(copy) == files_under(cache)
    original = Cache(cache).manifest
    for key in ("sequences", "split", "settings", "body_model"):
        assert manifest[key] == original[key]

    calls.clear()
    prepare.prepare_cache(root, SUBJECT, copy, show_progress=False)
    assert calls == []


def test_worker_processes_prepare_the_same_cache(subject, tmp_path):
    root, cache, _, arrays = subject
    parallel = tmp_path / "parallel"
    manifest = prepare.prepare_cache(root, SUBJECT, parallel, show_progress=False, workers=2)
    for name in SEQUENCES:
        made = loaded(parallel, name)
        for key in prepare.ARRAY_NAMES:
            np.testing.assert_array_equal(made[key], arrays[name][key], err_msg=f"{name} {key}")
    assert files_under(parallel) == files_under(cache)
    assert manifest["sequences"] == Cache(cache).manifest["sequences"]
    with pytest.raises(ValueError, match="workers must be a positive number of processes, got 0"):
        prepare.prepare_cache(root, SUBJECT, tmp_path / "none", show_progress=False, workers=0)
    assert not (tmp_path / "none").exists()


def test_frames_of_other_scan_frames_are_not_reused(subject, tmp_path, monkeypatch):
    root, cache, _, arrays = subject
    copy = copy_cache(cache, tmp_path)
    target = "one_leg_jump"
    shutil.rmtree(copy / target)
    frames_dir = copy / target / "frames"
    frames_dir.mkdir(parents=True)
    (frames_dir / "frame_numbers.json").write_text(json.dumps(list(range(10, 10 + FRAMES))))
    (frames_dir / "000000.npz").write_bytes(b"computed for another scan")
    real = prepare._prepare_scan
    calls = []

    def counted(data_root, sequence, t, *args):
        calls.append((sequence.name, t))
        return real(data_root, sequence, t, *args)

    monkeypatch.setattr(prepare, "_prepare_scan", counted)
    prepare.prepare_cache(root, SUBJECT, copy, show_progress=False)
    assert calls == [(target, t) for t in range(FRAMES)]
    resumed = loaded(copy, target)
    for key in prepare.ARRAY_NAMES:
        np.testing.assert_array_equal(resumed[key], arrays[target][key])


def test_refuses_a_cache_made_with_other_settings(subject, tmp_path, monkeypatch):
    root, cache, _, _ = subject
    copy = copy_cache(cache, tmp_path)
    with pytest.raises(ValueError, match=r"settings.points: 4096 there, 20000 now.*--force"):
        prepare.prepare_cache(root, SUBJECT, copy, config="paper", show_progress=False)
    # An ExperimentConfig counts by its settings too: here the model's height range.
    higher = get_config("quick", model={"h_max": 0.1})
    with pytest.raises(ValueError, match=r"settings.h_max: 0.08 there, 0.1 now.*--force"):
        prepare.prepare_cache(root, SUBJECT, copy, higher, show_progress=False)
    for name, edit in (
        ("subject", lambda r: r.update(subject="50002")),
        ("body_model.sha256", lambda r: r["body_model"].update(sha256="0" * 64)),
        ("data_root", lambda r: r.update(data_root="/elsewhere")),
    ):
        edited = copy_cache(cache, tmp_path / name.replace(" ", "_"))
        with open(edited / "settings.json") as f:
            record = json.load(f)
        edit(record)
        with open(edited / "settings.json", "w") as f:
            json.dump(record, f)
        with pytest.raises(ValueError, match=re.escape(name) + ".*--force"):
            prepare.prepare_cache(root, SUBJECT, edited, show_progress=False)
    # The refusals touched nothing, and --force keeps a cache of the same settings as it is.
    assert files_under(copy) == files_under(cache)
    kept = count_writes(monkeypatch, files)
    prepare.prepare_cache(root, SUBJECT, copy, show_progress=False, force=True)
    assert kept == [] and files_under(copy) == files_under(cache)
    # --force starts over, and gets the same cache: settings first, then the body copy, the
    # sequences, and the manifest last.
    writes = count_writes(monkeypatch, files)
    prepare.prepare_cache(root, SUBJECT, edited, show_progress=False, force=True)
    written = [os.path.relpath(w, edited) for w in writes]
    body_files = [os.path.join("body", "model.npz"), os.path.join("body", "uv.npz")]
    assert written[:3] == ["settings.json", *body_files], written
    assert written[-1] == "manifest.json"
    assert {w.split(os.sep)[0] for w in written[3:-1]} == set(SEQUENCES)
    assert files_under(edited) == files_under(cache)
    a_cache, b_cache = Cache(edited), Cache(cache)
    for name in SEQUENCES:
        a, b = a_cache.arrays(name), b_cache.arrays(name)
        for key in prepare.ARRAY_NAMES:
            np.testing.assert_array_equal(a[key], b[key])


def test_refuses_a_folder_that_is_not_a_cache(subject, tmp_path):
    root, _, _, _ = subject
    (tmp_path / "notes.txt").write_text("mine")
    with pytest.raises(ValueError, match="not a preprocessing cache"):
        prepare.prepare_cache(root, SUBJECT, tmp_path, show_progress=False, force=True)
    assert os.listdir(tmp_path) == ["notes.txt"]


# --- bad input -------------------------------------------------------------------------------


def test_unknown_subject_and_preset(subject, tmp_path):
    root, _, _, _ = subject
    with pytest.raises(ValueError, match=r"unknown subject '12345'.*90001"):
        prepare.prepare_cache(root, "12345", tmp_path / "c", show_progress=False)
    with pytest.raises(ValueError, match="unknown preset 'huge'"):
        prepare.prepare_cache(root, SUBJECT, tmp_path / "c", config="huge", show_progress=False)
    assert not (tmp_path / "c").exists()


@pytest.fixture
def data_copy(subject, tmp_path):
    root, _, _, _ = subject
    copy = tmp_path / "data"
    shutil.copytree(root, copy, ignore=shutil.ignore_patterns("truth", "animation"))
    return copy


def test_scan_without_faces(data_copy, tmp_path):
    path = formats.scan_path(data_copy, SUBJECT, "chicken_wings", 2)
    vertices, _ = formats.read_scan(path)
    trimesh.PointCloud(vertices).export(path)
    message = r"'chicken_wings' frame 2.*" + re.escape(path) + ".*no faces"
    with pytest.raises(ValueError, match=message):
        prepare.prepare_cache(data_copy, SUBJECT, tmp_path / "c", show_progress=False)
    assert not (tmp_path / "c" / "manifest.json").exists()


def test_scan_with_nan_vertices(data_copy, tmp_path):
    path = formats.scan_path(data_copy, SUBJECT, "chicken_wings", 1)
    vertices, faces = formats.read_scan(path)
    vertices[5] = np.nan
    trimesh.Trimesh(vertices, faces, process=False).export(path)
    with pytest.raises(ValueError, match=r"'chicken_wings' frame 1.*" + re.escape(path) + ".*NaN"):
        prepare.prepare_cache(data_copy, SUBJECT, tmp_path / "c", show_progress=False)


def test_missing_pose_file_and_scan_folder(data_copy, tmp_path):
    pose_file = formats.amass_path(data_copy, SUBJECT, "one_leg_jump")
    os.remove(pose_file)
    with pytest.raises(FileNotFoundError, match=re.escape(pose_file)):
        prepare.prepare_cache(data_copy, SUBJECT, tmp_path / "c", show_progress=False)
    shutil.rmtree(formats.scan_dir(data_copy, SUBJECT, "one_leg_jump"))
    folder = formats.scan_dir(data_copy, SUBJECT, "jumping_jacks")
    shutil.move(folder, tmp_path / "moved")
    with pytest.raises(FileNotFoundError, match=re.escape(folder)):
        prepare.prepare_cache(data_copy, SUBJECT, tmp_path / "c", show_progress=False)


def test_frame_count_mismatch(data_copy, tmp_path):
    os.remove(formats.scan_path(data_copy, SUBJECT, "jumping_jacks", FRAMES - 1))
    with pytest.raises(ValueError, match=f"{FRAMES} pose rows but .* has {FRAMES - 1} scans"):
        prepare.prepare_cache(data_copy, SUBJECT, tmp_path / "c", show_progress=False)


def test_cli_on_a_finished_cache(subject, monkeypatch, capsys):
    root, cache, _, _ = subject
    monkeypatch.setattr(prepare, "_prepare_scan", None)
    argv = ["--data-root", str(root), "--subject", SUBJECT, "--out", str(cache), "--quiet"]
    assert prepare.main(argv) == 0
    printed = capsys.readouterr().out
    assert all(f"{name}" in printed for name in SEQUENCES) and "ready" in printed
    # --set data.points overrides the preset's pool size, and so asks for another cache.
    assert prepare.main(argv + ["--set", "data.points=100"]) == 2
    assert "settings.points: 4096 there, 100 now" in capsys.readouterr().err
    assert prepare.main(argv + ["--set", "data.point=100"]) == 2
    assert "data has no field 'point'" in capsys.readouterr().err


def test_reader_errors(subject):
    _, cache, _, _ = subject
    opened = Cache(cache)
    with pytest.raises(KeyError, match="no sequence 'hips'"):
        opened.arrays("hips")
    with pytest.raises(KeyError, match="no sequence 'hips'"):
        opened.array("hips", "poses")
    with pytest.raises(IndexError, match="out of range"):
        opened.scan("jumping_jacks", FRAMES)
    with pytest.raises(IndexError, match="out of range"):
        opened.scan("jumping_jacks", -1)
    with pytest.raises(ValueError, match=r"no split 'test'; it has .*extrapolation"):
        opened.split("test")


def test_damaged_cache_files_are_named_and_remade(subject, tmp_path):
    """A cut-short manifest or array, or an array of another shape than the manifest's, is an
    error naming the file when the cache is opened (before any training writes its run); the
    next preprocessing run makes the damaged sequence again."""
    root, cache, _, arrays = subject
    copy = tmp_path / "cache"
    shutil.copytree(cache, copy)
    manifest = copy / "manifest.json"
    text = manifest.read_text()
    manifest.write_text(text[: len(text) // 2])
    with pytest.raises(ValueError, match=rf"{manifest} is not valid JSON"):
        Cache(copy)
    manifest.write_text(text)

    heights = copy / "jumping_jacks" / "heights.npy"
    whole = heights.read_bytes()
    heights.write_bytes(whole[: len(whole) // 2])
    with pytest.raises(ValueError, match=rf"{heights} is not a readable .npy array .*cut short"):
        Cache(copy)
    np.save(heights, arrays["jumping_jacks"]["heights"][:, :-1])
    expected = arrays["jumping_jacks"]["heights"].shape
    with pytest.raises(ValueError, match=re.escape(f"{heights} holds an array of shape "
                                                   f"{(expected[0], expected[1] - 1)}, expected {expected}")):
        Cache(copy)
    from autoavatar_jax import train as train_module

    run = tmp_path / "run"
    assert train_module.main(["--cache", str(copy), "--out", str(run), "--quiet"]) == 2
    assert not run.exists()

    prepare.prepare_cache(root, SUBJECT, copy, show_progress=False)
    np.testing.assert_array_equal(Cache(copy).array("jumping_jacks", "heights"), arrays["jumping_jacks"]["heights"])
