import numpy as np
import pytest

from facepipe.geom.align import apply_similarity, similarity
from facepipe.geom.frames import render_pose_rotation


def test_recovers_a_known_similarity_exactly():
    rng = np.random.default_rng(3)
    src = rng.normal(size=(20, 3)) * 50
    R = render_pose_rotation([0.3, -1.1, 2.0])[0]
    dst = apply_similarity(src, 1.7, R, [10.0, -5.0, 300.0])
    s, R2, t = similarity(src, dst)
    assert np.isclose(s, 1.7) and np.allclose(R2, R) and np.allclose(t, [10, -5, 300])


def test_no_reflection_for_mirrored_points():
    src = np.random.default_rng(4).normal(size=(10, 3))
    s, R, t = similarity(src, src * [-1, 1, 1])
    assert np.isclose(np.linalg.det(R), 1.0)


def test_rigid_keeps_scale_one_and_weights_ignore_zero_weight_outlier():
    rng = np.random.default_rng(5)
    src = rng.normal(size=(12, 3))
    dst = 2.0 * src + 1.0
    assert similarity(src, dst, scale=False)[0] == 1.0
    bad = dst.copy()
    bad[0] += 100.0
    w = np.ones(12)
    w[0] = 0.0
    s, R, t = similarity(src, bad, weights=w)
    assert np.isclose(s, 2.0) and np.allclose(R, np.eye(3)) and np.allclose(t, 1.0)
    with pytest.raises(ValueError):
        similarity(src, bad, weights=np.zeros(12))


def test_two_dimensional():
    src = np.array([[0, 0], [1, 0], [0, 1]], float)
    c, s_ = np.cos(0.5), np.sin(0.5)
    R = np.array([[c, -s_], [s_, c]])
    s, R2, t = similarity(src, apply_similarity(src, 3.0, R, [1.0, 2.0]))
    assert np.isclose(s, 3.0) and np.allclose(R2, R) and np.allclose(t, [1, 2])
