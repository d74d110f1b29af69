"""DFaust + AMASS file formats: pose conversion, npz/PLY/HDF5 round trips, layout, splits."""

import os
import re

import numpy as np
import pytest
import trimesh

from autoavatar_jax.body.model import SMPL_PARENTS, lbs, make_body_model
from autoavatar_jax.data import formats
from autoavatar_jax.data.formats import (
    DFAUST_SEQUENCES,
    Z_UP_TO_Y_UP,
    Sequence,
    amass_path,
    amass_to_smpl_poses,
    body_model_paths,
    list_scan_frames,
    list_sequences,
    list_subjects,
    load_sequences,
    paper_split,
    read_amass_npz,
    read_registration,
    read_registration_faces,
    read_scan,
    read_shape_npz,
    registrations_path,
    scan_dir,
    scan_path,
    shape_path,
    smpl_to_amass_poses,
    split_at_gaps,
    write_amass_npz,
    write_registrations,
    write_scan,
    write_shape_npz,
)

from helpers import jit_once

NUM_JOINTS = len(SMPL_PARENTS)
TETRA_VERTICES = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
TETRA_FACES = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])


def random_rotvecs(rng, shape, max_angle):
    """Axis-angles with angles uniform in [0, max_angle), shape + (3,)."""
    axis = rng.normal(size=shape + (3,))
    axis /= np.linalg.norm(axis, axis=-1, keepdims=True)
    return axis * rng.uniform(0.0, max_angle, size=shape + (1,))


def random_amass(rng, num_frames):
    poses = np.zeros((num_frames, 156))
    # Global orientations below pi: axis-angle is unique there, so round trips are exact.
    poses[:, :72] = random_rotvecs(rng, (num_frames, NUM_JOINTS), 3.0).reshape(num_frames, 72)
    poses[:, 72:] = rng.normal(scale=0.1, size=(num_frames, 84))
    return poses, rng.normal(scale=0.5, size=(num_frames, 3))


def tiny_body_model(rng):
    num_vertices = 30
    weights = rng.uniform(size=(num_vertices, NUM_JOINTS)) ** 3
    regressor = rng.uniform(size=(NUM_JOINTS, num_vertices)) ** 4
    return make_body_model(
        v_template=rng.normal(scale=0.4, size=(num_vertices, 3)) + [0.0, 0.9, 0.0],
        shapedirs=None,
        posedirs=np.zeros((num_vertices, 3, 9 * (NUM_JOINTS - 1))),
        J_regressor=regressor / regressor.sum(axis=1, keepdims=True),
        lbs_weights=weights / weights.sum(axis=1, keepdims=True),
        faces=rng.integers(0, num_vertices, size=(20, 3)),
        parents=SMPL_PARENTS,
    )


def assert_no_temp_files(directory):
    leftovers = [name for name in os.listdir(directory) if name.endswith(".tmp")]
    assert leftovers == []


# --- pose conversion -------------------------------------------------------------------------


def test_z_up_to_y_up_is_the_x_axis_flip():
    np.testing.assert_array_equal(Z_UP_TO_Y_UP @ [1.0, 2.0, 3.0], [1.0, 3.0, -2.0])
    np.testing.assert_allclose(Z_UP_TO_Y_UP @ Z_UP_TO_Y_UP.T, np.eye(3), atol=0)
    assert np.linalg.det(Z_UP_TO_Y_UP) == pytest.approx(1.0)
    with pytest.raises(ValueError):
        Z_UP_TO_Y_UP[0, 0] = 2.0


def test_smpl_amass_round_trip():
    rng = np.random.default_rng(0)
    root_joint = rng.normal(size=3)
    poses75 = np.concatenate(
        [rng.normal(size=(7, 3)), random_rotvecs(rng, (7, NUM_JOINTS), 3.0).reshape(7, 72)], axis=1
    )
    poses156, trans = smpl_to_amass_poses(poses75, root_joint)
    assert poses156.shape == (7, 156) and trans.shape == (7, 3)
    np.testing.assert_array_equal(poses156[:, 72:], 0.0)
    np.testing.assert_array_equal(poses156[:, 3:72], poses75[:, 6:])
    # The conversion really changes the global part, so the round trip is not vacuous.
    assert np.abs(poses156[:, :3] - poses75[:, 3:6]).max() > 0.1
    assert np.abs(trans - poses75[:, :3]).max() > 0.1
    np.testing.assert_allclose(amass_to_smpl_poses(poses156, trans, root_joint), poses75, atol=1e-5)

    amass_poses, amass_trans = random_amass(rng, 5)
    back_poses, back_trans = smpl_to_amass_poses(
        amass_to_smpl_poses(amass_poses, amass_trans, root_joint), root_joint
    )
    np.testing.assert_allclose(back_poses[:, :72], amass_poses[:, :72], atol=1e-5)
    np.testing.assert_allclose(back_trans, amass_trans, atol=1e-5)


def test_converted_poses_pose_the_flipped_body():
    """Posing with the y-up poses equals posing with the raw z-up fit, then flipping the world."""
    rng = np.random.default_rng(1)
    model = tiny_body_model(rng)
    root_joint = np.asarray(model.rest_joints()[0])
    amass_poses, amass_trans = random_amass(rng, 4)

    y_up = amass_to_smpl_poses(amass_poses, amass_trans, root_joint)
    posed = jit_once(lambda poses: lbs(model, poses).vertices)
    vertices_y = np.asarray(posed(np.asarray(y_up, np.float32)))
    # Independently: the plain SMPL layout of the z-up fit, then the flip applied to the world.
    z_up = np.concatenate([amass_trans, amass_poses[:, :72]], axis=1)
    vertices_z = np.asarray(posed(z_up.astype(np.float32)))
    flip = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])

    assert vertices_y.shape == (4, 30, 3)
    assert np.abs(vertices_y - vertices_z).max() > 0.1
    np.testing.assert_allclose(vertices_y, vertices_z @ flip.T, atol=1e-5)


def test_pose_conversion_checks_shapes():
    poses, trans = np.zeros((3, 156)), np.zeros((3, 3))
    with pytest.raises(ValueError, match=r"poses must have shape \(T,156\).*\(3, 60\)"):
        amass_to_smpl_poses(np.zeros((3, 60)), trans, np.zeros(3))
    with pytest.raises(ValueError, match=r"trans must have shape \(T,3\)"):
        amass_to_smpl_poses(poses, np.zeros((3, 2)), np.zeros(3))
    with pytest.raises(ValueError, match=r"root_joint must have shape \(3,\)"):
        amass_to_smpl_poses(poses, trans, np.zeros(2))
    with pytest.raises(ValueError, match="same frames"):
        amass_to_smpl_poses(poses, np.zeros((4, 3)), np.zeros(3))
    with pytest.raises(ValueError, match=r"poses75 must have shape \(T,75\)"):
        smpl_to_amass_poses(np.zeros((3, 72)), np.zeros(3))
    # SMPL-only fits (72 numbers) are accepted.
    assert amass_to_smpl_poses(np.zeros((3, 72)), trans, np.zeros(3)).shape == (3, 75)


# --- AMASS and shape files -------------------------------------------------------------------


def test_amass_npz_round_trip(tmp_path):
    rng = np.random.default_rng(2)
    poses, trans = random_amass(rng, 6)
    betas = rng.normal(size=16)
    path = tmp_path / "DFaust_67" / "90001" / "90001_hips_poses.npz"
    write_amass_npz(path, poses, trans, betas, gender="m", framerate=60.0)

    with np.load(path) as npz:
        assert set(npz.files) == {"poses", "trans", "betas", "dmpls", "gender", "mocap_framerate"}
        assert str(npz["gender"]) == "male"
    sequence = read_amass_npz(path)
    np.testing.assert_array_equal(sequence.poses, poses)
    np.testing.assert_array_equal(sequence.trans, trans)
    np.testing.assert_array_equal(sequence.betas, betas)
    np.testing.assert_array_equal(sequence.dmpls, np.zeros((6, 8)))
    assert sequence.gender == "male" and sequence.framerate == 60.0 and sequence.num_frames == 6
    assert_no_temp_files(path.parent)


def test_amass_npz_errors(tmp_path):
    missing = tmp_path / "nope_poses.npz"
    with pytest.raises(FileNotFoundError, match=re.escape(str(missing))):
        read_amass_npz(missing)

    full = dict(
        poses=np.zeros((5, 156)), trans=np.zeros((5, 3)), betas=np.zeros(16),
        gender=np.array("female"), mocap_framerate=np.array(60.0),
    )  # fmt: skip
    no_trans = tmp_path / "no_trans.npz"
    np.savez(no_trans, **{k: v for k, v in full.items() if k != "trans"})
    with pytest.raises(ValueError, match=r"no_trans\.npz: missing key 'trans'"):
        read_amass_npz(no_trans)

    mismatched = tmp_path / "mismatched.npz"
    np.savez(mismatched, **{**full, "trans": np.zeros((4, 3))})
    message = r"mismatched\.npz: 'poses' has 5 frames but 'trans' has 4"
    with pytest.raises(ValueError, match=message):
        read_amass_npz(mismatched)

    with_nan = tmp_path / "with_nan.npz"
    poses = full["poses"].copy()
    poses[2, 7] = np.nan
    np.savez(with_nan, **{**full, "poses": poses})
    with pytest.raises(ValueError, match=r"with_nan\.npz: 'poses' contains NaN"):
        read_amass_npz(with_nan)

    with pytest.raises(ValueError, match=r"poses156 must have shape \(T,156\)"):
        write_amass_npz(tmp_path / "bad.npz", np.zeros((5, 72)), full["trans"], np.zeros(16), "m")
    with pytest.raises(ValueError, match="gender"):
        write_amass_npz(tmp_path / "bad.npz", full["poses"], full["trans"], np.zeros(16), "x")
    assert not (tmp_path / "bad.npz").exists()


def test_shape_npz_round_trip_and_missing_key(tmp_path):
    path = shape_path(tmp_path, "90001")
    betas = np.linspace(-1, 1, 16)
    write_shape_npz(path, betas, "female")
    read_betas, gender = read_shape_npz(path)
    np.testing.assert_array_equal(read_betas, betas)
    assert gender == "female"

    no_gender = tmp_path / "shape_no_gender.npz"
    np.savez(no_gender, betas=betas)
    with pytest.raises(ValueError, match=r"shape_no_gender\.npz: missing key 'gender'"):
        read_shape_npz(no_gender)


def test_failed_write_keeps_the_previous_file(tmp_path, monkeypatch):
    path = tmp_path / "shape.npz"
    write_shape_npz(path, np.ones(16), "male")

    def broken_savez(file, **arrays):
        file.write(b"partial")
        raise RuntimeError("disk full")

    monkeypatch.setattr(np, "savez", broken_savez)
    with pytest.raises(RuntimeError, match="disk full"):
        write_shape_npz(path, np.zeros(16), "female")
    monkeypatch.undo()
    betas, gender = read_shape_npz(path)
    np.testing.assert_array_equal(betas, np.ones(16))
    assert gender == "male"
    assert_no_temp_files(tmp_path)


# --- scans and registrations -----------------------------------------------------------------


def test_scan_round_trip(tmp_path):
    rng = np.random.default_rng(3)
    vertices = TETRA_VERTICES + rng.normal(scale=0.01, size=(4, 3))
    path = scan_path(tmp_path, "90001", "hips", 12)
    assert path.endswith(os.path.join("scans", "90001", "hips", "hips.000012.ply"))
    write_scan(path, vertices, TETRA_FACES)
    read_vertices, read_faces = read_scan(path)
    assert read_vertices.dtype == np.float64 and read_faces.dtype == np.int64
    # PLY stores float32 coordinates.
    np.testing.assert_allclose(read_vertices, vertices, atol=1e-6)
    np.testing.assert_array_equal(read_faces, TETRA_FACES)
    with open(path, "rb") as f:
        assert b"format binary_little_endian" in f.read(200)
    assert_no_temp_files(os.path.dirname(path))


def test_bad_scans_raise(tmp_path):
    points = tmp_path / "points.ply"
    trimesh.PointCloud(np.random.default_rng(4).normal(size=(20, 3))).export(points)
    with pytest.raises(ValueError, match=r"points\.ply: the scan has no faces"):
        read_scan(points)

    with_nan = tmp_path / "with_nan.ply"
    vertices = TETRA_VERTICES.copy()
    vertices[1, 2] = np.nan
    trimesh.Trimesh(vertices, TETRA_FACES, process=False).export(with_nan)
    with pytest.raises(ValueError, match=r"with_nan\.ply: .*NaN"):
        read_scan(with_nan)

    past_the_end = tmp_path / "past_the_end.ply"
    past_the_end.write_text("ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
                            "property float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n"
                            "0 0 0\n1 0 0\n0 1 0\n3 0 1 7\n")
    with pytest.raises(ValueError, match=r"past_the_end\.ply: the scan's faces index vertices outside \[0, 3\): "
                                         "from 0 to 7"):
        read_scan(past_the_end)

    empty = tmp_path / "empty.ply"
    empty.write_bytes(b"")
    with pytest.raises(ValueError, match=r"empty\.ply: the scan file is empty"):
        read_scan(empty)
    with pytest.raises(FileNotFoundError, match=r"missing\.ply"):
        read_scan(tmp_path / "missing.ply")
    with pytest.raises(ValueError, match="NaN"):
        write_scan(tmp_path / "out.ply", vertices, TETRA_FACES)
    with pytest.raises(ValueError, match="outside"):
        write_scan(tmp_path / "out.ply", TETRA_VERTICES, TETRA_FACES + 1)


def test_registrations_round_trip(tmp_path):
    rng = np.random.default_rng(5)
    path = registrations_path(tmp_path, "f")
    assert os.path.basename(path) == "registrations_f.hdf5"
    assert os.path.basename(registrations_path(tmp_path, "male")) == "registrations_m.hdf5"
    with pytest.raises(ValueError):
        registrations_path(tmp_path, "neutral")

    hips = rng.normal(size=(10, 3, 6))
    knees = rng.normal(size=(10, 3, 4)).astype(np.float32)
    faces = rng.integers(0, 10, size=(7, 3))
    write_registrations(path, {"90001_hips": hips, "90001_knees": knees}, faces)
    np.testing.assert_array_equal(read_registration(path, "90001", "hips"), hips)
    np.testing.assert_array_equal(read_registration(path, 90001, "knees"), knees)
    assert read_registration(path, "90001", "punching") is None
    np.testing.assert_array_equal(read_registration_faces(path), faces)
    assert_no_temp_files(tmp_path)

    with pytest.raises(ValueError, match=r"must have shape \(N,3,T\)"):
        write_registrations(path, {"90001_hips": np.zeros((10, 6))}, faces)
    with pytest.raises(FileNotFoundError, match="registrations_m"):
        read_registration(registrations_path(tmp_path, "m"), "90001", "hips")


# --- layout, sequences and splits ------------------------------------------------------------


def make_sequence(root, subject, sequence, frames, num_poses=None):
    """An AMASS file with one row per frame (or num_poses rows) and a scan per frame."""
    rng = np.random.default_rng(len(frames))
    poses, trans = random_amass(rng, len(frames) if num_poses is None else num_poses)
    write_amass_npz(amass_path(root, subject, sequence), poses, trans, np.zeros(16), "male")
    for frame in frames:
        write_scan(scan_path(root, subject, sequence, frame), TETRA_VERTICES, TETRA_FACES)


def test_scan_frames_and_gaps(tmp_path):
    frames = [0, 1, 2, 3, 4, 7, 8, 9]
    for frame in frames[::-1]:
        write_scan(scan_path(tmp_path, "90001", "knees", frame), TETRA_VERTICES, TETRA_FACES)
    directory = scan_dir(tmp_path, "90001", "knees")
    for stray in ("notes.txt", "hips.000005.ply", "knees.000006.obj", "knees.ply"):
        open(os.path.join(directory, stray), "w").close()

    listed = list_scan_frames(tmp_path, "90001", "knees")
    assert listed.dtype == np.int64
    np.testing.assert_array_equal(listed, frames)
    assert split_at_gaps(listed) == [(0, 5), (5, 8)]
    assert split_at_gaps([5, 6, 7]) == [(0, 3)]
    assert split_at_gaps([3, 3, 4, 10]) == [(0, 1), (1, 3), (3, 4)]
    assert split_at_gaps(np.zeros(0, int)) == []
    with pytest.raises(FileNotFoundError):
        list_scan_frames(tmp_path, "90001", "hips")


def test_load_sequences_splits_at_gaps(tmp_path):
    make_sequence(tmp_path, "90001", "hips", range(6))
    make_sequence(tmp_path, "90001", "knees", [0, 1, 2, 3, 4, 7, 8, 9])
    # A pose file without scans and a scan folder without poses are not sequences.
    make_sequence(tmp_path, "90001", "punching", [])
    os.makedirs(scan_dir(tmp_path, "90001", "shake_hips"))
    os.makedirs(os.path.join(tmp_path, "scans", "50002"))

    assert list_subjects(tmp_path) == ["90001"]
    assert list_sequences(tmp_path, "90001") == ["hips", "knees"]
    sequences = load_sequences(tmp_path, 90001)
    assert [s.name for s in sequences] == ["hips", "knees_part1", "knees_part2"]
    assert [s.source for s in sequences] == ["hips", "knees", "knees"]
    assert all(s.subject == "90001" for s in sequences)
    np.testing.assert_array_equal(sequences[0].frames, np.arange(6))
    np.testing.assert_array_equal(sequences[1].frames, [0, 1, 2, 3, 4])
    np.testing.assert_array_equal(sequences[2].frames, [7, 8, 9])
    np.testing.assert_array_equal(sequences[1].pose_index, np.arange(5))
    np.testing.assert_array_equal(sequences[2].pose_index, [5, 6, 7])
    assert formats.source_of("knees_part2") == "knees" and formats.source_of("knees") == "knees"

    with pytest.raises(ValueError, match=r"unknown subject '50004'.*subjects found.*90001"):
        list_sequences(tmp_path, "50004")


def test_load_sequences_pose_count_mismatch(tmp_path):
    make_sequence(tmp_path, "90001", "hips", range(4))
    make_sequence(tmp_path, "90001", "knees", [0, 1, 2, 5, 6], num_poses=7)
    with pytest.raises(ValueError, match=r"sequence 'knees'.* 7 pose rows .* 5 scans"):
        load_sequences(tmp_path, "90001")


def test_missing_folders_give_the_layout(tmp_path):
    with pytest.raises(ValueError, match=r"missing folder 'DFaust_67'(.|\n)*scans/<subject>/"):
        list_subjects(tmp_path)
    os.makedirs(tmp_path / "DFaust_67")
    with pytest.raises(ValueError, match=r"missing folder 'scans'(.|\n)*_poses\.npz"):
        list_sequences(tmp_path, "90001")


def split_lengths():
    return {name: 10 + i for i, name in enumerate(DFAUST_SEQUENCES)}


def covered(split, name):
    """The frame indices of `name` each split holds, as sorted lists."""
    return {
        which: sorted(i for n, start, stop in ranges if n == name for i in range(start, stop))
        for which, ranges in split.items()
    }


@pytest.mark.parametrize(
    "subject, extrapolation", [("50002", "one_leg_jump"), ("50004", "one_leg_loose")]
)
def test_paper_split(subject, extrapolation):
    lengths = split_lengths()
    split = paper_split(subject, lengths)
    cw, ros = lengths["chicken_wings"], lengths["running_on_spot"]
    assert split["interpolation"] == [
        ("chicken_wings", cw // 2, cw),
        ("running_on_spot", ros // 2, ros),
    ]
    assert split["extrapolation"] == [(extrapolation, 0, lengths[extrapolation])]
    assert ("chicken_wings", 0, cw // 2) in split["train"]
    assert ("running_on_spot", 0, ros // 2) in split["train"]
    for name, length in lengths.items():
        held = covered(split, name)
        # Every frame of every sequence is in exactly one split.
        everything = held["train"] + held["interpolation"] + held["extrapolation"]
        assert sorted(everything) == list(range(length))
    other = "one_leg_loose" if extrapolation == "one_leg_jump" else "one_leg_jump"
    assert (other, 0, lengths[other]) in split["train"]
    assert len(split["train"]) == len(DFAUST_SEQUENCES) - 1


def test_paper_split_synthetic_subject_unknown_subjects_and_parts():
    lengths = split_lengths()
    assert paper_split("90001", lengths) == paper_split(50002, lengths)
    with pytest.raises(ValueError, match=r"subject '12345'.*50002, 50004, 90001"):
        paper_split("12345", lengths)
    assert paper_split("12345", lengths, split_like="50004") == paper_split("50004", lengths)
    with pytest.raises(ValueError, match=r"split_like='777'"):
        paper_split("50002", lengths, split_like="777")

    parts = {"chicken_wings_part1": 7, "chicken_wings_part2": 4, "one_leg_jump_part2": 3, "hips": 1}
    split = paper_split("50002", parts)
    assert split["interpolation"] == [("chicken_wings_part1", 3, 7), ("chicken_wings_part2", 2, 4)]
    assert split["train"] == [
        ("chicken_wings_part1", 0, 3),
        ("chicken_wings_part2", 0, 2),
        ("hips", 0, 1),
    ]
    assert split["extrapolation"] == [("one_leg_jump_part2", 0, 3)]

    sequences = [
        Sequence("running_on_spot", "90001", "running_on_spot", np.arange(8), np.arange(8)),
        Sequence("one_leg_jump", "90001", "one_leg_jump", np.arange(5), np.arange(5)),
    ]
    assert paper_split("90001", sequences) == {
        "train": [("running_on_spot", 0, 4)],
        "interpolation": [("running_on_spot", 4, 8)],
        "extrapolation": [("one_leg_jump", 0, 5)],
    }
    with pytest.raises(TypeError, match="mapping"):
        paper_split("90001", ["hips", "knees"])


# --- body model folder -----------------------------------------------------------------------


def touch(directory, *names):
    os.makedirs(directory, exist_ok=True)
    for name in names:
        open(os.path.join(directory, name), "w").close()


def test_body_model_paths(tmp_path):
    with pytest.raises(FileNotFoundError, match=r"no body model found; looked for .*SMPL_MALE"):
        body_model_paths(tmp_path)

    synthetic = tmp_path / "synthetic"
    touch(synthetic / "SMPL", "body.npz", "body.obj", "readme.txt")
    assert body_model_paths(synthetic) == (
        str(synthetic / "SMPL" / "body.npz"), str(synthetic / "SMPL" / "body.obj")
    )
    assert body_model_paths(synthetic, gender="male").model.endswith("body.npz")

    real = tmp_path / "real"
    touch(
        real / "SMPL", "basicmodel_m_lbs_10_207_0_v1.0.0.pkl",
        "basicModel_f_lbs_10_207_0_v1.0.0.pkl", "smpl_uv.obj",
    )  # fmt: skip
    female = body_model_paths(real, gender="f")
    assert os.path.basename(female.model) == "basicModel_f_lbs_10_207_0_v1.0.0.pkl"
    assert os.path.basename(female.uv_template) == "smpl_uv.obj"
    assert os.path.basename(body_model_paths(real, "male").model).startswith("basicmodel_m")
    with pytest.raises(ValueError, match="several body models"):
        body_model_paths(real)

    no_uv = tmp_path / "no_uv"
    touch(no_uv / "SMPL", "SMPL_MALE.pkl")
    with pytest.raises(FileNotFoundError, match="no UV template OBJ found"):
        body_model_paths(no_uv)
