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
from autoavatar_jax.body.model import lbs
from autoavatar_jax.data import formats
from autoavatar_jax.data.motions import DEFAULT_LENGTHS, motion
from autoavatar_jax.data.softtissue import default_regions, deform, simulate
from autoavatar_jax.data.synthetic4d import generate_subject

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
    assert 0.5 < np.sqrt(np.mean(angle**2)) < 3.0
    root_error = np.linalg.norm(true[:, :3] - fitted[:, :3], axis=1)
    assert 0.0005 < np.sqrt(np.mean(root_error**2)) < 0.008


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
        assert 0.0005 < np.median(on_surface) < 0.002  # about 1 mm of noise
        assert np.percentile(on_surface, 99.9) < 0.006
        scan_body = trimesh.Trimesh(vertices, faces, process=False)
        assert not scan_body.is_watertight  # holes at the armpits, soles and crown


def test_registrations_are_the_exact_deformed_template(subject, small_body):
    root, _ = subject
    model, _ = small_body
    truth = np.load(root / "truth" / "90001" / "hips.npz")
    with h5py.File(formats.registrations_path(root, "male"), "r") as f:
        stored = np.transpose(f["90001_hips"][()], (2, 0, 1))
    np.testing.assert_array_equal(stored, truth["registration"])
    tissue = simulate(model, truth["true_poses"])
    np.testing.assert_allclose(stored, deform(model, truth["true_poses"], tissue["offsets"]), atol=1e-6)


def test_dynamics_depend_on_history(small_body):
    """The same final pose, reached by jumping or by standing still, gives different surfaces."""
    model, _ = small_body
    jumping = motion("jumping_jacks", 60)
    holding = np.repeat(jumping[-1:], 60, axis=0)
    surfaces = [deform(model, p[-1:], simulate(model, p)["offsets"][-1:])[0] for p in (jumping, holding)]
    assert np.linalg.norm(surfaces[0] - surfaces[1], axis=1).max() > 0.005
    # ... and it is the dynamic part alone that differs: a pose-only model cannot predict it.
    static = [simulate(model, p)["offsets"][-1] - simulate(model, p)["dynamic"][-1] for p in (jumping, holding)]
    np.testing.assert_allclose(static[0], static[1], atol=1e-7)


def test_soft_tissue_amplitudes_and_parameters(synthetic):
    model, _ = synthetic
    for region in default_regions():
        assert 2.0 <= region.frequency <= 6.0 and 0.1 <= region.damping <= 0.4
    for name in ("jumping_jacks", "light_hopping_loose", "one_leg_jump"):
        dynamic = simulate(model, motion(name))["dynamic"]
        peak = np.linalg.norm(dynamic, axis=-1).max()
        assert 0.005 <= peak <= 0.025, (name, peak)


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
