import numpy as np
import pytest
from scipy.spatial import cKDTree

from autoavatar_jax.body.model import SMPL_JOINT_NAMES, SMPL_PARENTS
from autoavatar_jax.body.observers import (
    extremity_mask,
    farthest_point_observers,
    joint_association,
    observer_count,
)


def test_observer_count_follows_smpl_ratio():
    assert observer_count(6890) == 3928
    assert observer_count(7000) == round(7000 * 3928 / 6890)


def test_farthest_point_observers_are_well_spread(synthetic):
    model, _ = synthetic
    v = np.asarray(model.v_template)
    ids = farthest_point_observers(v)
    assert len(ids) == observer_count(len(v)) == len(np.unique(ids))
    spacing, _ = cKDTree(v[ids]).query(v[ids], k=2)
    cover, _ = cKDTree(v[ids]).query(v, k=1)
    # Blue noise: no two observers are closer than the largest gap they leave uncovered.
    assert spacing[:, 1].min() >= 0.99 * cover.max()
    np.testing.assert_array_equal(ids, farthest_point_observers(v))


def test_farthest_point_on_a_line_is_exact():
    line = np.stack([np.arange(9.0), np.zeros(9), np.zeros(9)], axis=1)
    np.testing.assert_array_equal(farthest_point_observers(line, 3), [0, 4, 8])
    with pytest.raises(ValueError, match="count must be in"):
        farthest_point_observers(line, 10)


def test_joint_association_is_the_one_ring():
    w = joint_association(SMPL_PARENTS)
    assert w.shape == (24, 23)
    for column in range(23):
        joint = column + 1
        assert set(np.nonzero(w[:, column])[0]) == {joint, SMPL_PARENTS[joint]}
    weights = np.eye(24)[[SMPL_JOINT_NAMES.index("left_elbow")]]
    localised = weights @ w
    # A vertex skinned only to the elbow sees the elbow's and the wrist's rotations.
    seen = {SMPL_JOINT_NAMES[c + 1] for c in np.nonzero(localised[0])[0]}
    assert seen == {"left_elbow", "left_wrist"}


def test_extremity_mask(synthetic):
    model, _ = synthetic
    weights = np.asarray(model.lbs_weights)
    mask = extremity_mask(weights)
    v = np.asarray(model.v_template)
    hand = np.argmax(v[:, 0])
    crown = np.argmax(v[:, 1])
    belly = np.argmax(v[:, 2] * (np.abs(v[:, 1] + 0.12) < 0.03))
    assert mask[hand] == 1 and mask[crown] == 1 and mask[belly] == 0
    manual = np.zeros((3, 24))
    manual[0, SMPL_JOINT_NAMES.index("left_wrist")] = 0.01
    manual[1, SMPL_JOINT_NAMES.index("head")] = 0.05
    manual[2, SMPL_JOINT_NAMES.index("left_foot")] = 0.5
    np.testing.assert_allclose(extremity_mask(manual), [0.0, 0.5, 1.0])
