"""Device-side window and point sampling: cache bookkeeping, window contents, jit behaviour.

The fake cache encodes (sequence id, frame) into every array: frame t of sequence id k has the
code 1000 k + t in poses[t, 0], heights[t, :] (plus 0.01 n at vertex n), and in the x coordinate
of its pool points and normals, whose y coordinate is the point's pool index.
"""

import json
import os
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from autoavatar_jax.configs import get_config
from autoavatar_jax.data.cache import Cache
from autoavatar_jax.data.pipeline import (
    DeviceCache,
    PointCounts,
    Window,
    device_cache_from_arrays,
    load_device_cache,
    sample_batch,
    sample_window,
    source_frame,
)

from helpers import jit_once

N, P = 50, 64
SEQUENCES = {"seq_a": (1, 10), "seq_b": (2, 12), "seq_c": (3, 4)}  # name: (id, frames)
SPLIT = {
    # seq_b's two ranges touch at frame 6: no window may straddle them. seq_c's is too short.
    "train": [["seq_a", 0, 10], ["seq_b", 0, 6], ["seq_b", 6, 12], ["seq_c", 0, 3]],
    "interpolation": [["seq_a", 5, 10]],
    "extrapolation": [["seq_c", 0, 4]],
    "empty": [],
}
COUNTS = PointCounts(surface=16, perturbed=24, uniform=2048)
# The paper's stage-1 point counts, larger than the fake cache's pools.
PAPER_STAGE1 = PointCounts(*get_config("paper").train.stage1_points)


def fake_sequence(seq_id, frames, rng):
    code = (1000 * seq_id + np.arange(frames, dtype=np.float32))[:, None]
    index = np.broadcast_to(np.arange(P, dtype=np.float32), (frames, P))
    poses = np.concatenate([code, rng.normal(0, 0.1, (frames, 74))], axis=1)
    points = np.stack([np.broadcast_to(code, (frames, P)), index,
                       rng.uniform(-0.5, 0.5, (frames, P))], axis=-1)  # fmt: skip
    normals = np.stack([np.broadcast_to(code, (frames, P)), index, np.ones((frames, P))], -1)
    return {
        "poses": poses.astype(np.float32),
        "heights": (code + 0.01 * np.arange(N)).astype(np.float32),
        "points": points.astype(np.float32),
        "normals": normals.astype(np.float32),
    }


def write_cache(root, sequences=SEQUENCES, split=SPLIT, corrupt=None):
    rng = np.random.default_rng(0)
    # The fields a Cache checks its arrays against, as in a real manifest.
    manifest = {
        "subject": "90001",
        "settings": {"h_min": -0.02, "h_max": 0.08, "points": P},
        "body_model": {"num_vertices": N},
        "sequences": {name: {"frames": frames} for name, (_, frames) in sequences.items()},
        "split": split,
    }
    for name, (seq_id, frames) in sequences.items():
        os.makedirs(root / name)
        arrays = fake_sequence(seq_id, frames, rng)
        if corrupt == name:
            arrays["heights"] = arrays["heights"][:-1]
        for key, array in arrays.items():
            np.save(root / name / f"{key}.npy", array)
        np.save(root / name / "scan_vertices.npy", np.zeros((5 * frames, 3), np.float32))
        np.save(root / name / "scan_vertex_offsets.npy", 5 * np.arange(frames + 1, dtype=np.int64))
        np.save(root / name / "scan_faces.npy", np.zeros((0, 3), np.int32))
        np.save(root / name / "scan_face_offsets.npy", np.zeros(frames + 1, np.int64))
    (root / "manifest.json").write_text(json.dumps(manifest))
    return root


@pytest.fixture(scope="module")
def cache_dir(tmp_path_factory):
    return write_cache(tmp_path_factory.mktemp("cache"))


@pytest.fixture(scope="module")
def cache(cache_dir):
    return load_device_cache(cache_dir, "train", history=3, rollout=2)


@pytest.fixture(scope="module")
def batch(cache):
    return sample_batch(jax.random.key(1), cache, COUNTS, 16)


def decode(codes):
    """Integer codes -> (sequence id, frame) arrays."""
    codes = np.rint(np.asarray(codes)).astype(int)
    return codes // 1000, codes % 1000


def expected_windows(split, length):
    ids = {name: seq_id for name, (seq_id, _) in SEQUENCES.items()}
    return {(ids[name], t) for name, start, stop in split for t in range(start, stop - length + 1)}


def primitive_names(jaxpr):
    """Every primitive in a jaxpr, sub-jaxprs (jit, scan, cond, ...) included."""
    for eqn in jaxpr.eqns:
        yield eqn.primitive.name
        for param in eqn.params.values():
            for sub in param if isinstance(param, (tuple, list)) else (param,):
                sub = getattr(sub, "jaxpr", sub)
                if hasattr(sub, "eqns"):
                    yield from primitive_names(sub)


def test_load_reads_layout_and_windows_stay_inside_ranges(cache):
    assert isinstance(cache, DeviceCache)
    kept = SPLIT["train"][:3]
    frames = sum(stop - start for _, start, stop in kept)
    assert cache.poses.shape == (frames, 75) and cache.heights.shape == (frames, N)
    assert cache.points.shape == cache.normals.shape == (frames, P, 3)
    assert cache.window_starts.dtype == jnp.int32
    assert all(a.dtype == jnp.float32 for a in (cache.poses, cache.heights, cache.points))
    assert cache.window_length == 5
    assert cache.ranges == tuple(tuple(r) for r in kept)  # seq_c's 3 frames are left out

    poses = np.asarray(cache.poses)
    seen = set()
    for s in np.asarray(cache.window_starts):
        seq, t = decode(poses[s : s + cache.window_length, 0])
        assert len(set(seq)) == 1 and np.array_equal(t, t[0] + np.arange(5))
        seen.add((seq[0], t[0]))
    assert seen == expected_windows(kept, 5)
    assert len(seen) == len(cache.window_starts)
    # The range boundary at seq_b frame 6: no window from frames 2..5 of seq_b.
    assert not {(2, t) for t in (2, 3, 4, 5)} & seen


class RecordingCache(Cache):
    """A Cache that records which (sequence, array) pairs are read."""

    def array(self, name, array):
        self.read.append((name, array))
        return super().array(name, array)


def test_load_from_an_open_cache(cache_dir, cache):
    # An open Cache loads the same as its directory.
    opened = RecordingCache(cache_dir)
    opened.read = []
    from_cache = load_device_cache(opened, "train", history=3, rollout=2)
    for field in ("poses", "heights", "points", "normals", "window_starts"):
        np.testing.assert_array_equal(getattr(from_cache, field), getattr(cache, field), err_msg=field)
    assert from_cache.ranges == cache.ranges and from_cache.window_length == cache.window_length
    # Only the four arrays the device needs, of the split's sequences (seq_c's short range
    # included: it is read and checked before it is left out), each once.
    assert sorted(opened.read) == sorted((n, a) for n in ("seq_a", "seq_b", "seq_c")
                                         for a in ("poses", "heights", "points", "normals"))  # fmt: skip


def test_other_splits_and_short_ranges(cache_dir):
    interpolation = load_device_cache(cache_dir, "interpolation", history=3, rollout=1)
    assert decode(np.asarray(interpolation.poses[:, 0]))[1].tolist() == [5, 6, 7, 8, 9]
    assert np.asarray(interpolation.window_starts).tolist() == [0, 1]
    # seq_c holds exactly one 4-frame window (L = 3 + 1), its train range of 3 none.
    extrapolation = load_device_cache(cache_dir, "extrapolation", history=3, rollout=1)
    assert extrapolation.window_starts.shape == (1,)
    with pytest.raises(ValueError, match=r"'extrapolation'.*L = 5.*seq_c\[0:4\].*4 frames"):
        load_device_cache(cache_dir, "extrapolation", history=3, rollout=2)


def test_load_errors(cache_dir, tmp_path):
    message = re.escape(f"{cache_dir} has no split 'test'; it has train, interpolation, extrapolation")
    with pytest.raises(ValueError, match=message):
        load_device_cache(cache_dir, "test")
    with pytest.raises(FileNotFoundError, match=r"manifest\.json not found.*not a finished"):
        load_device_cache(tmp_path / "nothing", "train")
    with pytest.raises(ValueError, match="'empty'.* is empty"):
        load_device_cache(cache_dir, "empty")
    with pytest.raises(ValueError, match="rollout must be a positive integer"):
        load_device_cache(cache_dir, "train", rollout=0)
    broken = write_cache(tmp_path / "broken", corrupt="seq_b")
    with pytest.raises(ValueError, match=r"seq_b/heights\.npy holds an array of shape \(11, 50\), expected \(12, 50\)"):
        load_device_cache(broken, "train")
    stray = write_cache(tmp_path / "stray", split={"train": [["seq_a", 0, 10], ["seq_z", 0, 5]]})
    with pytest.raises(ValueError, match="split 'train' of .*: sequence 'seq_z' is not in the manifest"):
        load_device_cache(stray, "train")


def test_from_arrays_and_source_frame():
    rng = np.random.default_rng(1)
    sequences = {"a": fake_sequence(1, 8, rng), "b": fake_sequence(2, 6, rng)}
    cache = device_cache_from_arrays(sequences, [("b", 1, 6), ("a", 0, 8)], history=2, rollout=2)
    assert cache.window_starts.tolist() == [0, 1, 5, 6, 7, 8, 9]
    assert source_frame(cache, 0) == ("b", 1) and source_frame(cache, 5) == ("a", 0)
    with pytest.raises(IndexError):
        source_frame(cache, 13)
    bad = dict(sequences, b={**sequences["b"], "points": sequences["b"]["points"][:5]})
    with pytest.raises(ValueError, match="'b'.*poses 6, heights 6, points 5, normals 6"):
        device_cache_from_arrays(bad, [("a", 0, 8)])
    with pytest.raises(ValueError, match="unknown sequence"):
        device_cache_from_arrays(sequences, [("c", 0, 4)])
    with pytest.raises(ValueError, match="outside the sequence's 6 frames"):
        device_cache_from_arrays(sequences, [("b", 0, 7)])
    wider = {**sequences, "b": fake_sequence(2, 6, rng) | {"heights": np.zeros((6, N + 1))}}
    with pytest.raises(ValueError, match="heights differ in per-frame shape"):
        device_cache_from_arrays(wider, [("a", 0, 8), ("b", 0, 6)])


def test_point_counts():
    # The configurations' point counts per stage, as the PointCounts training draws.
    paper, quick = get_config("paper").train, get_config("quick").train
    assert PointCounts(surface=10000, perturbed=10000, uniform=2000) == PAPER_STAGE1
    assert PointCounts(*paper.stage2_points) == PointCounts(1000, 1000, 500)
    assert PointCounts(*quick.stage1_points) == PointCounts(1024, 1024, 256)
    assert PointCounts(*quick.stage2_points) == PointCounts(512, 512, 256)
    assert PAPER_STAGE1.sigma == 0.1 and PAPER_STAGE1.margin == 0.1
    assert jax.tree_util.tree_leaves(PAPER_STAGE1) == []
    with pytest.raises(ValueError, match="unknown preset 'fast'"):
        get_config("fast")
    with pytest.raises(ValueError, match=r"train.stage1_points takes three positive integers.*\(0, 1, 1\)"):
        get_config("quick", stage1_points=(0, 1, 1))
    with pytest.raises(ValueError, match="surface must be a positive integer"):
        PointCounts(0, 1, 1)


def check_window(window: Window, cache: DeviceCache):
    """The bookkeeping of one window, through the codes."""
    history, rollout = cache.history, cache.rollout
    seq, t = decode(window.poses[:, 0])
    assert len(set(seq)) == 1 and np.array_equal(t, t[0] + np.arange(history + rollout))
    assert int(window.start) in np.asarray(cache.window_starts).tolist()
    assert window.poses[0, 0] == cache.poses[int(window.start), 0]
    codes = np.asarray(window.poses[:, 0])
    expected = (codes[:history, None] + 0.01 * np.arange(N)).astype(np.float32)
    np.testing.assert_array_equal(window.heights, expected)
    np.testing.assert_allclose(window.target_heights[:, 0], codes[history:])
    for r, code in enumerate(codes[history:]):
        surface, normals = np.asarray(window.surface_points[r]), np.asarray(window.surface_normals[r])
        assert np.all(surface[:, 0] == code) and np.all(normals[:, 0] == code)
        indices = surface[:, 1].astype(int)
        assert len(set(indices)) == len(indices)  # without replacement
        np.testing.assert_array_equal(normals[:, 1], surface[:, 1])  # normals match their points
        pool = np.asarray(cache.points[int(window.start) + history + r])
        np.testing.assert_array_equal(surface, pool[indices])
        np.testing.assert_allclose(window.box_min[r], pool.min(0) - 0.1, atol=1e-4)
        np.testing.assert_allclose(window.box_max[r], pool.max(0) + 0.1, atol=1e-4)
        for points in (window.perturbed_points[r], window.uniform_points[r]):
            assert np.all(points >= window.box_min[r]) and np.all(points <= window.box_max[r])


def test_sample_window_shapes_and_contents(cache):
    window = sample_window(jax.random.key(0), cache, COUNTS)
    shapes = {
        "poses": (5, 75), "heights": (3, N), "target_heights": (2, N),
        "surface_points": (2, 16, 3), "surface_normals": (2, 16, 3),
        "perturbed_points": (2, 24, 3), "uniform_points": (2, 2048, 3),
        "box_min": (2, 3), "box_max": (2, 3), "start": (),
    }  # fmt: skip
    for name, shape in shapes.items():
        value = getattr(window, name)
        assert value.shape == shape, name
        assert value.dtype == (jnp.int32 if name == "start" else jnp.float32), name
    starts = set()
    for i in range(12):
        window = sample_window(jax.random.key(i), cache, COUNTS)
        check_window(window, cache)
        starts.add(int(window.start))
    assert len(starts) > 3


def test_perturbed_and_uniform_distributions(batch):
    centre = (batch.box_min + batch.box_max) / 2
    extent = batch.box_max - batch.box_min
    uniform = batch.uniform_points
    # The mean of 2048 uniform samples has a standard deviation of 0.6 % of the extent.
    assert np.all(np.abs(uniform.mean(2) - centre) < 0.04 * extent)
    np.testing.assert_allclose(uniform.var(2), extent**2 / 12, rtol=0.2)
    # A perturbed point's y is its pool index plus N(0, 0.1) noise (clipping moves only the
    # points of index 0 and P - 1, and rarely).
    y = np.asarray(batch.perturbed_points[..., 1])
    noise = y - np.rint(y)
    assert abs(noise.mean()) < 0.015 and abs(noise.std() - 0.1) < 0.015


def test_deterministic_and_key_dependent(cache):
    a = sample_window(jax.random.key(7), cache, COUNTS)
    b = sample_window(jax.random.key(7), cache, COUNTS)
    c = sample_window(jax.random.key(8), cache, COUNTS)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)
    assert not np.array_equal(a.uniform_points, c.uniform_points)
    assert not np.array_equal(a.surface_points, c.surface_points)
    # Legacy uint32 keys work the same way.
    check_window(sample_window(jax.random.PRNGKey(7), cache, COUNTS), cache)


def test_traces_once(cache):
    traces = 0

    def step(key, cache):
        nonlocal traces
        traces += 1
        return sample_window(key, cache, COUNTS).uniform_points.sum()

    step = jit_once(step)
    before = sample_window._cache_size()
    for i in range(5):
        step(jax.random.key(100 + i), cache)
        sample_window(jax.random.key(200 + i), cache, COUNTS)
    assert traces == 1
    assert sample_window._cache_size() - before <= 1


def test_no_host_callbacks(cache):
    jaxpr = jax.make_jaxpr(lambda k: sample_window(k, cache, COUNTS))(jax.random.key(0))
    names = set(primitive_names(jaxpr.jaxpr))
    assert "gather" in names  # the walk reached inside the jitted function
    assert not {n for n in names if "callback" in n}


def test_counts_larger_than_pool(cache):
    with pytest.raises(ValueError, match="surface = 10000 exceeds the 64 points"):
        sample_window(jax.random.key(0), cache, PAPER_STAGE1)


def test_sample_batch(batch, cache):
    assert batch.poses.shape == (16, 5, 75) and batch.start.shape == (16,)
    assert batch.heights.shape == (16, 3, N) and batch.target_heights.shape == (16, 2, N)
    assert batch.surface_points.shape == batch.surface_normals.shape == (16, 2, 16, 3)
    assert batch.perturbed_points.shape == (16, 2, 24, 3)
    assert batch.uniform_points.shape == (16, 2, 2048, 3) and batch.box_max.shape == (16, 2, 3)
    for b in range(16):
        check_window(jax.tree_util.tree_map(lambda x: x[b], batch), cache)
    assert len(set(np.asarray(batch.start).tolist())) > 3
    assert not np.array_equal(batch.uniform_points[0], batch.uniform_points[1])
