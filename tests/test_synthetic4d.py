import json

import h5py
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from autoavatar_jax import files
from autoavatar_jax.body.io import load_body_model
from autoavatar_jax.body.model import lbs, vertex_normals
from autoavatar_jax.body.observers import extremity_mask
from autoavatar_jax.data import formats, synthetic4d
from autoavatar_jax.data.motions import DEFAULT_LENGTHS, motion
from autoavatar_jax.data.softtissue import (
    J,
    default_regions,
    deform,
    joint_frames,
    simulate,
    soft_vertices,
    static_bulges,
)
from autoavatar_jax.data.synthetic4d import (
    CaptureSettings,
    error_budget,
    fitted_poses,
    generate_subject,
    scan_topology,
    uniform_remesh,
)

from helpers import count_writes

SEQUENCES = ["jumping_jacks", "hips"]
FRAMES = 8


@pytest.fixture(scope="module")
def subject(tmp_path_factory, small_body):
    root = tmp_path_factory.mktemp("synthetic")
    summary = generate_subject(root, frames=FRAMES, sequences=SEQUENCES, body=small_body, show_progress=False)
    return root, summary


def test_written_in_the_dfaust_layout(subject):
    root, summary = subject
    assert formats.list_subjects(root) == ["90001"]
    assert sorted(formats.list_sequences(root, "90001")) == sorted(SEQUENCES)
    for name in SEQUENCES:
        amass = formats.read_amass_npz(formats.amass_path(root, "90001", name))
        assert amass.poses.shape == (FRAMES, 156) and amass.trans.shape == (FRAMES, 3)
        assert amass.framerate == 60 and amass.gender == "male"
        np.testing.assert_array_equal(formats.list_scan_frames(root, "90001", name), np.arange(FRAMES))
    paths = formats.body_model_paths(root, "male")
    model = load_body_model(paths.model)
    registration = formats.read_registration(formats.registrations_path(root, "male"), "90001", "hips")
    assert registration.shape == (model.num_vertices, 3, FRAMES)
    faces = formats.read_registration_faces(formats.registrations_path(root, "male"))
    np.testing.assert_array_equal(faces, model.faces)
    assert (root / "animation" / "90001_dance_poses.npz").exists()
    assert set(summary["sequences"]) == set(SEQUENCES)


def test_amass_poses_convert_back_to_the_fitted_truth(subject, small_body):
    root, _ = subject
    model, _ = small_body
    truth = np.load(root / "truth" / "90001" / "jumping_jacks.npz")
    amass = formats.read_amass_npz(formats.amass_path(root, "90001", "jumping_jacks"))
    # AMASS files are z-up: the raw fit, posed as plain SMPL, is the y-up body turned on its back.
    z_up = np.concatenate([amass.trans, amass.poses[:, :72]], axis=1)
    np.testing.assert_allclose(
        np.asarray(lbs(model, jnp.asarray(z_up, jnp.float32)).vertices) @ formats.Z_UP_TO_Y_UP.T,
        np.asarray(lbs(model, jnp.asarray(truth["fitted_poses"])).vertices), atol=2e-5,
    )
    y_up = formats.amass_to_smpl_poses(amass.poses, amass.trans, np.asarray(model.rest_joints())[0])
    np.testing.assert_allclose(
        np.asarray(lbs(model, jnp.asarray(y_up, jnp.float32)).vertices),
        np.asarray(lbs(model, jnp.asarray(truth["fitted_poses"])).vertices), atol=2e-5,
    )


def test_fitting_error_is_mosh_sized(subject):
    root, _ = subject
    truth = np.load(root / "truth" / "90001" / "hips.npz")
    true, fitted = truth["true_poses"], truth["fitted_poses"]
    relative = (Rotation.from_rotvec(true[:, 3:].reshape(-1, 3)).inv()
                * Rotation.from_rotvec(fitted[:, 3:].reshape(-1, 3)))
    angle = np.degrees(relative.magnitude())
    # 0.3 degrees per bone in the world: about 0.4 degrees per joint angle.
    assert 0.15 < np.sqrt(np.mean(angle**2)) < 1.0
    root_error = np.linalg.norm(true[:, :3] - fitted[:, :3], axis=1)
    assert 0.0002 < np.sqrt(np.mean(root_error**2)) < 0.003


def test_scans_are_noisy_holed_remeshes_with_outliers(subject, small_body):
    root, _ = subject
    model, _ = small_body
    registration = np.load(root / "truth" / "90001" / "jumping_jacks.npz")["registration"]
    for frame in (0, FRAMES - 1):
        vertices, faces = formats.read_scan(formats.scan_path(root, "90001", "jumping_jacks", frame))
        surface = trimesh.Trimesh(registration[frame], np.asarray(model.faces), process=False)
        distance = cKDTree(surface.vertices).query(vertices)[0]
        body = distance < 0.1
        fragments = ~body
        assert fragments.sum() >= 42  # at least one detached icosphere blob
        assert distance[fragments].min() > 0.1
        assert body.sum() != model.num_vertices  # another topology than the template
        _, on_surface, _ = trimesh.proximity.closest_point(surface, vertices[body])
        assert 0.0002 < np.median(on_surface) < 0.001  # 0.5 mm of noise per axis
        assert np.percentile(on_surface, 99.9) < 0.004
        scan_body = trimesh.Trimesh(vertices, faces, process=False)
        assert not scan_body.is_watertight  # holes at the armpits, soles and crown


def test_scan_vertices_spread_over_the_area_not_the_template_density(small_body):
    """A scanner samples the surface evenly; the template is modelled densely at the face and
    hands, so a re-meshing that followed its density would weight those by far the most."""
    model, _ = small_body
    template_vertices, template_faces = np.asarray(model.v_template), np.asarray(model.faces)
    extremity = np.asarray(extremity_mask(np.asarray(model.lbs_weights))) > 0.5
    template = trimesh.Trimesh(template_vertices, template_faces, process=False)
    area_share = template.area_faces[extremity[template_faces].all(axis=1)].sum() / template.area
    topology = scan_topology(model, 4000)
    scan = topology.place(template_faces, template_vertices)
    assert 3000 < len(scan) < 5000
    nearest = cKDTree(template_vertices).query(scan)[1]
    assert 0.7 * area_share < extremity[nearest].mean() < 1.4 * area_share
    edges = np.linalg.norm(scan[topology.faces[:, 0]] - scan[topology.faces[:, 1]], axis=1)
    assert np.percentile(edges, 95) < 4 * np.median(edges)
    # Wound consistently and outwards, as a scanner's reconstruction is.
    mesh = trimesh.Trimesh(scan, topology.faces, process=False)
    assert mesh.is_winding_consistent
    _, _, nearest = trimesh.proximity.closest_point(template, mesh.triangles_center)
    assert np.mean(np.einsum("fa,fa->f", mesh.face_normals, template.face_normals[nearest]) > 0) > 0.99


def test_parts_closer_than_a_cube_stay_apart_in_the_scan():
    """Two spheres 4 mm apart, re-meshed with cubes of 1 cm, the gap in the middle of a row of
    cubes: every scan face stays on one sphere (clusters that joined the two would bridge the
    gap, as fused fingers would)."""
    radius, gap, cube = 0.02, 0.004, 0.01
    centres = np.array([[cube / 2 - gap / 2 - radius, 0.0, 0.0], [cube / 2 + gap / 2 + radius, 0.0, 0.0]])
    both = trimesh.util.concatenate(
        [trimesh.creation.icosphere(subdivisions=3, radius=radius).apply_translation(c) for c in centres])
    count = 1.3 * both.area / cube**2  # `uniform_remesh`'s cube for this count is `cube`
    scan = uniform_remesh(both.vertices, both.faces, round(count))
    assert 0.7 * count < len(scan.vertices) < 1.4 * count
    side = scan.vertices[:, 0] > cube / 2
    assert np.all(side[scan.faces] == side[scan.faces[:, :1]])
    for sphere_side, centre in zip((False, True), centres):
        on_it = scan.vertices[side == sphere_side]
        assert len(on_it) > 0.3 * count
        assert np.abs(np.linalg.norm(on_it - centre, axis=1) - radius).max() < 0.002


def test_registrations_are_the_exact_deformed_template(subject, small_body):
    root, _ = subject
    model, _ = small_body
    truth = np.load(root / "truth" / "90001" / "hips.npz")
    with h5py.File(formats.registrations_path(root, "male"), "r") as f:
        stored = np.transpose(f["90001_hips"][()], (2, 0, 1))
    np.testing.assert_array_equal(stored, truth["registration"])
    tissue = simulate(model, truth["true_poses"])
    np.testing.assert_allclose(stored, deform(model, truth["true_poses"], tissue["offsets"]), atol=1e-6)


def test_dynamics_depend_on_history_and_move_along_the_normals(small_body):
    """The same final pose, reached by jumping or by standing still, gives different surfaces;
    only the dynamic part differs (a pose-only model cannot predict it), and it moves the
    surface along its normals, where heights and scan distances see it."""
    model, _ = small_body
    jumping = motion("jumping_jacks", 60)
    holding = np.repeat(jumping[-1:], 60, axis=0)
    tissues = [simulate(model, p) for p in (jumping, holding)]
    surfaces = [deform(model, p[-1:], t["offsets"][-1:])[0] for p, t in zip((jumping, holding), tissues)]
    assert np.linalg.norm(surfaces[0] - surfaces[1], axis=1).max() > 0.005
    np.testing.assert_allclose(tissues[0]["static"][-1], tissues[1]["static"][-1], atol=1e-7)
    assert np.abs(tissues[1]["dynamic"][-1]).max() < 1e-6

    rest_normals = np.asarray(vertex_normals(model.v_template, model.faces))
    static_offsets = tissues[0]["offsets"][-1:] - tissues[0]["dynamic"][-1:, :, None] * rest_normals
    static_only = deform(model, jumping[-1:], static_offsets)[0]
    displacement = surfaces[0] - static_only
    normals = np.asarray(vertex_normals(jnp.asarray(static_only), model.faces))
    along = np.abs(np.einsum("na,na->n", displacement, normals))
    assert along.sum() > 0.95 * np.linalg.norm(displacement, axis=1).sum()


def _falling_then_standing(frames: int, stop: int, speed: float, root_rotation=(0.0, 0.0, 0.0)) -> np.ndarray:
    """Poses (frames,75) of a rigid body falling at `speed` (m/s) from the first frame, at rest
    from frame `stop` on: a landing, its acceleration upwards at the stop and zero elsewhere."""
    poses = np.zeros((frames, 75))
    poses[:, 1] = -speed * np.minimum(np.arange(frames), stop) / 60.0
    poses[:, 3:6] = root_rotation
    return poses


def test_a_landing_bulges_the_soft_regions_outwards_first(small_body):
    """Tissue lags behind its bone: while the body falls at a steady speed nothing bulges, and
    when it stops the flesh goes on down, which every region's lag direction (all point down)
    shows as an outward bulge, along the surface's outward normals."""
    model, _ = small_body
    stop = 30
    tissue = simulate(model, _falling_then_standing(45, stop, 0.5))
    displacement = tissue["region_displacement"]
    assert np.abs(displacement[: stop - 2]).max() < 1e-6
    first_lobe = displacement[stop + 1 : stop + 6]
    assert np.all(first_lobe > 0) and first_lobe.max() > 0.005, first_lobe
    # Outward by the mesh's own normals (trimesh's, not the generator's), wherever the bulge is.
    outward = trimesh.Trimesh(np.asarray(model.v_template), np.asarray(model.faces), process=False).vertex_normals
    frame = stop + 4
    moved = np.abs(tissue["dynamic"][frame]) > 1e-4
    assert moved.sum() > 100 and np.all(tissue["dynamic"][frame][moved] > 0)
    assert np.all(np.einsum("na,na->n", tissue["offsets"][frame][moved], outward[moved]) > 0)


def test_the_lag_is_read_in_the_bones_frame(small_body):
    """The body on its side (turned 90 degrees about z: its +x points up) lands the same way:
    in the bones' frame the landing's upward acceleration is along +x, so the left thigh (lag
    direction to the body's left) is pulled in first and the right one out; the belly's lag
    direction (down and forward) is across the acceleration and it stays still."""
    model, _ = small_body
    regions = [region.name for region in default_regions()]
    stop = 30
    poses = _falling_then_standing(45, stop, 0.5, root_rotation=(0.0, 0.0, np.pi / 2))
    displacement = simulate(model, poses)["region_displacement"]
    first_lobe = displacement[stop + 1 : stop + 6]
    assert np.all(first_lobe[:, regions.index("left_thigh")] < -1e-3)
    assert np.all(first_lobe[:, regions.index("right_thigh")] > 1e-3)
    assert np.abs(displacement[:, regions.index("belly")]).max() < 1e-6


def test_after_a_landing_each_region_rings_at_its_frequency_and_damping(small_body):
    """After a small landing (bulges well under the saturation) each region oscillates freely:
    x[k+1] = a x[k] + b x[k-1] with b = -exp(-2 zeta omega dt) and a = 2 sqrt(-b) cos(omega_d dt),
    omega_d = omega sqrt(1 - zeta^2), for every exact discretisation of a damped oscillator. The
    two coefficients, fitted by least squares, give back each region's frequency and damping."""
    model, _ = small_body
    stop, dt = 10, 1.0 / 60.0
    displacement = simulate(model, _falling_then_standing(64, stop, 0.02))["region_displacement"].astype(np.float64)
    for region, x in zip(default_regions(), displacement.T):
        free = x[stop + 3 :]  # the stop's acceleration is spread over the frames around it
        assert np.abs(free).max() > 1e-4
        (a, b), *_ = np.linalg.lstsq(np.stack([free[1:-1], free[:-2]], axis=1), free[2:], rcond=None)
        decay = -np.log(-b) / (2 * dt)
        damped = np.arccos(a / (2 * np.sqrt(-b))) / dt
        omega = np.hypot(damped, decay)
        assert omega / (2 * np.pi) == pytest.approx(region.frequency, rel=2e-3), region.name
        assert decay / omega == pytest.approx(region.damping, rel=2e-3), region.name


def test_the_static_bulges_grow_outwards_under_the_documented_flexions(small_body):
    """Bending forward bulges the belly, flexing a hip its thigh, bending an elbow its upper arm,
    outwards, by the documented few millimetres a radian; the opposite rotations (bending back,
    extending the hip) do not. The rotations are the ones that move the head and the knee forward
    on the body (+z)."""
    model, _ = small_body
    regions = default_regions()
    names = [region.name for region in regions]
    poses = np.zeros((3, 75))
    rotations = poses[:, 3:].reshape(3, 24, 3)  # a view: writes go into poses
    rotations[1, J["spine1"], 0], rotations[1, J["spine2"], 0] = 0.2, 0.1
    rotations[1, J["left_hip"], 0], rotations[1, J["right_hip"], 0] = -0.5, 0.5
    rotations[1, J["left_elbow"]] = (0.0, 0.6, 0.8)
    rotations[2] = -rotations[1]
    frames = joint_frames(model, poses)
    assert frames[1, J["head"], 2, 3] > frames[0, J["head"], 2, 3] + 0.05
    assert frames[1, J["left_knee"], 2, 3] > frames[0, J["left_knee"], 2, 3] + 0.05
    expected = np.zeros((3, len(regions)))
    expected[1, names.index("belly")] = 0.008 * 0.3
    expected[1, names.index("left_thigh")] = 0.004 * 0.5
    expected[2, names.index("right_thigh")] = 0.004 * 0.5
    expected[1:, names.index("left_upper_arm")] = 0.003
    np.testing.assert_allclose(static_bulges(poses, regions), expected, atol=1e-9)
    # Held still, the bent pose has no dynamic part: its offsets are the static part alone.
    tissue = simulate(model, np.repeat(poses[1:2], 3, axis=0))
    outward = trimesh.Trimesh(np.asarray(model.v_template), np.asarray(model.faces), process=False).vertex_normals
    bulging = tissue["static"][-1] > 1e-4
    assert bulging.sum() > 100 and tissue["static"].min() >= 0.0
    assert np.all(np.einsum("na,na->n", tissue["offsets"][-1][bulging], outward[bulging]) > 0)


def test_the_offsets_are_in_the_rest_pose_and_turn_with_the_body(small_body):
    """A surface is lbs(template + offsets): with the root alone turned and moved the body is
    rigid, so the offsets' share of every vertex's position is the offsets turned by the root
    about the rest pelvis joint, which the offsets move too (by its regressor's average)."""
    model, _ = small_body
    turn = Rotation.from_rotvec([0.3, -1.1, 0.5])
    poses = np.zeros((1, 75))
    poses[0, :3], poses[0, 3:6] = (0.1, 0.2, -0.3), turn.as_rotvec()
    offsets = 0.01 * np.random.default_rng(0).normal(size=(1, model.num_vertices, 3))
    moved = deform(model, poses, offsets) - deform(model, poses, np.zeros_like(offsets))
    pelvis_shift = np.asarray(model.J_regressor)[J["pelvis"]] @ offsets[0]
    np.testing.assert_allclose(moved[0], turn.apply(offsets[0] - pelvis_shift) + pelvis_shift, atol=2e-6)


def test_soft_tissue_amplitudes_and_parameters(synthetic):
    """Centimetre-scale jiggle at the peaks of jumps, on a seventh of the vertices (a quarter of
    the surface: the head and hands are densely meshed)."""
    model, _ = synthetic
    for region in default_regions():
        assert 2.0 <= region.frequency <= 6.0 and 0.1 <= region.damping <= 0.4
    for name in ("jumping_jacks", "light_hopping_loose", "one_leg_jump"):
        tissue = simulate(model, motion(name))
        peak = np.abs(tissue["dynamic"]).max()
        assert 0.015 <= peak <= 0.035, (name, peak)
        assert np.abs(tissue["static"]).max() < 0.5 * peak
    assert 0.1 < soft_vertices(model).mean() < 0.3


def test_the_tissue_not_the_fit_dominates_the_soft_regions(synthetic):
    """The error budget of a jump on the built-in body: along the fitted body's normals, in
    the soft regions, the dynamic tissue is several times the pose-fit error; and the three
    parts add up to the registration's departure from the fitted body."""
    model, _ = synthetic
    poses = motion("jumping_jacks", 120)
    tissue = simulate(model, poses)
    fitted = fitted_poses(np.random.default_rng(0), poses, CaptureSettings())
    truth = {"true_poses": poses, "fitted_poses": fitted, "static_tissue": tissue["static"],
             "dynamic_tissue": tissue["dynamic"]}
    budget = error_budget(model, truth)
    soft = soft_vertices(model)
    fit, dynamic = (np.abs(budget[part][:, soft]).mean() for part in ("fit", "dynamic"))
    assert dynamic > 3.0 * fit and 0.0002 < fit < 0.0015, (dynamic, fit)

    registration = deform(model, poses[::30], tissue["offsets"][::30])
    body = deform(model, fitted[::30], np.zeros_like(tissue["offsets"][::30]))
    normals = np.stack([np.asarray(vertex_normals(jnp.asarray(v), model.faces)) for v in body])
    total = np.einsum("tna,tna->tn", registration - body, normals)
    parts = sum(budget[part][::30] for part in ("fit", "static", "dynamic"))
    np.testing.assert_allclose(parts, total, atol=2e-6)


def test_deterministic_and_resumable(tmp_path, small_body, subject, monkeypatch):
    root, _ = subject
    again = tmp_path / "again"
    generate_subject(again, frames=FRAMES, sequences=["hips"], body=small_body, show_progress=False)
    for relative in ("scans/90001/hips/hips.000003.ply", "DFaust_67/90001/90001_hips_poses.npz"):
        assert (again / relative).read_bytes() == (root / relative).read_bytes()
    writes = count_writes(monkeypatch, files)
    generate_subject(again, frames=FRAMES, sequences=["hips"], body=small_body, show_progress=False)
    assert not [w for w in writes if "hips" in w], writes  # a finished sequence is not written again
    monkeypatch.undo()
    other = tmp_path / "other"
    generate_subject(other, seed=1, frames=FRAMES, sequences=["hips"], body=small_body, show_progress=False)
    scan = "scans/90001/hips/hips.000003.ply"
    assert (other / scan).read_bytes() != (root / scan).read_bytes()
    settings = json.loads((again / "truth" / "90001" / "hips.json").read_text())
    assert settings["seed"] == 0 and settings["frames"] == FRAMES


def test_a_re_run_with_other_settings_leaves_nothing_of_the_earlier_one(tmp_path, small_body, capsys):
    """Fewer frames leave no later scans behind, a sequence not asked for any more goes, and
    the temporaries of a killed run are deleted; a frame count below 1 is refused."""
    root = tmp_path / "data"
    generate_subject(root, frames=6, sequences=["hips"], body=small_body, show_progress=False)
    orphans = [root / ".registrations_m.hdf5.0123456789abcdef0123456789abcdef.tmp",
               root / "truth" / "90001" / ".hips.npz.0123456789abcdef0123456789abcdef.tmp"]
    for orphan in orphans:
        orphan.write_bytes(b"cut short")
    generate_subject(root, frames=4, sequences=["hips"], body=small_body, show_progress=False)
    assert sorted(p.name for p in (root / "scans" / "90001" / "hips").iterdir()) == [
        f"hips.{t:06d}.ply" for t in range(4)]
    assert not any(orphan.exists() for orphan in orphans)
    generate_subject(root, frames=4, sequences=["knees"], body=small_body, show_progress=False)
    assert [p.name for p in (root / "scans" / "90001").iterdir()] == ["knees"]
    assert formats.list_sequences(root, "90001") == ["knees"]
    assert not (root / "truth" / "90001" / "hips.npz").exists()
    for frames in (0, -1):
        with pytest.raises(ValueError, match=f"frames must be a positive number of frames .*got {frames}"):
            generate_subject(root, frames=frames, sequences=["knees"], body=small_body, show_progress=False)
    assert synthetic4d.main(["--out", str(root), "--frames", "0", "--sequences", "knees"]) == 2
    assert "error: data.frames must be a positive number" in capsys.readouterr().err


def test_motions_and_bad_names(small_body):
    assert set(DEFAULT_LENGTHS) == set(formats.DFAUST_SEQUENCES) | {"dance"}
    assert all(150 <= n <= 300 for n in DEFAULT_LENGTHS.values())
    with pytest.raises(ValueError, match="unknown motion 'moonwalk'"):
        motion("moonwalk")
    with pytest.raises(ValueError, match="unknown DFaust sequences"):
        generate_subject("/nonexistent", sequences=["moonwalk"], body=small_body)
    hops = motion("jumping_jacks")
    height = hops[:, 1]
    airborne = height > 0.01
    assert airborne.any() and (~airborne).any()  # flight phases and ground contact
