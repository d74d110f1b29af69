import json
import pickle
import shutil

import numpy as np
import pytest
import trimesh
from PIL import Image

from autoavatar_jax.configs import get_config
from autoavatar_jax.data import formats, motions
from autoavatar_jax.meshing import MeshResult
from experiments import animate

FRAMES = 5


@pytest.fixture(scope="module")
def runs(tiny_experiment):
    """The tiny experiment's finished 'ours' and 'pose' runs, siblings as experiments.dfaust
    lays them out."""
    return tiny_experiment / "train"


def test_aist_pkl_round_trip(tmp_path):
    poses = motions.motion("dance", 6).astype(np.float64)
    scaling = 93.5
    path = tmp_path / "gBR_sBM_cAll_d04_mBR0_ch01.pkl"
    with open(path, "wb") as f:
        pickle.dump({"smpl_loss": 1.5, "smpl_poses": poses[:, 3:], "smpl_trans": poses[:, :3] * scaling,
                     "smpl_scaling": np.array([scaling])}, f)
    motion = animate.read_motion(str(path))
    assert motion.kind == "aist++" and motion.poses.shape == (6, 75) and motion.fps == 60
    np.testing.assert_allclose(motion.poses, poses, atol=1e-5)
    assert animate.read_motion(str(path), frames=4).poses.shape == (4, 75)


def test_amass_npz_round_trip(tmp_path, small_body):
    model, _ = small_body
    root_joint = np.asarray(model.rest_joints())[0]
    poses = motions.motion("dance", 6).astype(np.float64)
    amass_poses, trans = formats.smpl_to_amass_poses(poses, root_joint)
    path = tmp_path / "dance_poses.npz"
    formats.write_amass_npz(path, amass_poses, trans, np.zeros(16), "female")
    motion = animate.read_motion(str(path), root_joint)
    assert motion.kind == "amass" and motion.poses.shape == (6, 75)
    np.testing.assert_allclose(motion.poses, poses, atol=1e-5)


def test_animates_ours_from_the_pose_baseline(runs, tmp_path, capsys, monkeypatch):
    out = tmp_path / "dance"
    # A longer animation once wrote here: its extra frame must not pass for one of this one.
    stale = out / "frames" / f"frame_{FRAMES + 2:06d}.ply"
    stale.parent.mkdir(parents=True)
    stale.write_text("stale")
    # The last frame's prediction loses its surface: it must be reported, not crash anything.
    real_meshes = animate.segment_meshes

    def losing_the_last(segment, settings):
        for frame, mesh in real_meshes(segment, settings):
            last = segment.avatar.config.uses_heights and frame == segment.first + segment.num_frames - 1
            yield frame, (mesh._replace(vertices=mesh.vertices[:0], faces=mesh.faces[:0]) if last else mesh)

    monkeypatch.setattr(animate, "segment_meshes", losing_the_last)
    code = animate.main(["--run", str(runs / "ours"), "--motion", "synthetic:dance", "--frames", str(FRAMES),
                         "--mesh-resolution", "32", "--out", str(out), "--quiet"])
    assert code == 0, capsys.readouterr().err
    record = json.loads((out / "animation.json").read_text())
    history = get_config("quick").model.history
    assert record["frames"] == FRAMES and record["method"] == "ours"
    assert record["history_frames_from_pose_run"] == history
    assert [f["predicted_by"] for f in record["per_frame"]] == ["pose"] * history + ["ours"] * (FRAMES - history)
    assert record["empty_frames"] == [FRAMES - 1] and not stale.exists()
    for entry in record["per_frame"]:
        path = out / "frames" / f"frame_{entry['frame']:06d}.ply"
        if entry["frame"] in record["empty_frames"]:
            assert not path.exists()
            continue
        mesh = trimesh.load(path, process=False)
        assert len(mesh.faces) == entry["faces"] > 0 and len(mesh.vertices) == entry["vertices"]
    with Image.open(out / "animation.gif") as gif:
        assert gif.n_frames == FRAMES


def test_empty_frames_render_as_the_background(small_body):
    model, _ = small_body
    pose = np.zeros((75,), np.float32)
    body = MeshResult(np.asarray(model.v_template), np.asarray(model.faces), 0, 0)
    empty = MeshResult(np.zeros((0, 3), np.float32), np.zeros((0, 3), np.int32), 0, 0)
    full, blank = animate.render_frames([body, empty], [pose, pose], model, ["frame 0", "frame 1"])
    assert full.shape == blank.shape and full.dtype == np.uint8
    band = blank.shape[0] - 512
    assert np.all(blank[band:] == 255) and np.any(full[band:] < 200)


def _fails(argv, capsys, *phrases):
    assert animate.main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ")
    for phrase in phrases:
        assert phrase in err, err


def test_bad_motions_and_a_missing_pose_run(runs, tmp_path, capsys):
    run = ["--run", str(runs / "pose"), "--quiet", "--out", str(tmp_path / "out")]
    _fails(run + ["--motion", str(tmp_path / "missing.npz")], capsys, "not found", "missing.npz")
    text = tmp_path / "motion.txt"
    text.write_text("0 0 0\n")
    _fails(run + ["--motion", str(text)], capsys, "motion.txt", "unknown motion format '.txt'", ".npz", ".pkl")
    keyless = tmp_path / "keyless.pkl"
    with open(keyless, "wb") as f:
        pickle.dump({"smpl_trans": np.zeros((4, 3)), "smpl_scaling": np.ones(1)}, f)
    _fails(run + ["--motion", str(keyless)], capsys, "keyless.pkl", "missing key 'smpl_poses'")
    _fails(run + ["--motion", "synthetic:moonwalk"], capsys, "unknown synthetic motion", "synthetic:dance")

    lonely = tmp_path / "lonely" / "ours"
    shutil.copytree(runs / "ours", lonely)
    _fails(["--run", str(lonely), "--motion", "synthetic:dance", "--quiet"], capsys,
           "ours needs a pose baseline run", "--pose-run")
