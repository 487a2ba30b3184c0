import numpy as np

from facepipe.geom.frames import (FLIP_YZ, axis_rotations, head_pose_rotation, model_to_opencv, opencv_to_model,
                                  render_pose_rotation)


def test_elementary_rotations_are_right_handed_quarter_turns():
    Rx, Ry, Rz = axis_rotations(np.pi / 2, np.pi / 2, np.pi / 2)
    assert np.allclose(Rz @ [1, 0, 0], [0, 1, 0])
    assert np.allclose(Rx @ [0, 1, 0], [0, 0, 1])
    assert np.allclose(Ry @ [0, 0, 1], [1, 0, 0])


def test_render_pose_order_and_derivatives():
    r = np.array([0.3, -0.5, 0.2])
    R, dR = render_pose_rotation(r)
    Rx, Ry, Rz = axis_rotations(*r)
    assert np.allclose(R, Rz @ Ry @ Rx)
    assert np.allclose(R @ R.T, np.eye(3)) and np.isclose(np.linalg.det(R), 1.0)
    h = 1e-6
    for j in range(3):
        e = np.eye(3)[j] * h
        num = (render_pose_rotation(r + e)[0] - render_pose_rotation(r - e)[0]) / (2 * h)
        assert np.allclose(dR[j], num, atol=1e-8)


def test_head_pose_order_and_signs():
    yaw, pitch, roll = 0.4, -0.2, 0.1
    Rx, Ry, Rz = axis_rotations(pitch, yaw, roll)
    assert np.allclose(head_pose_rotation(yaw, pitch, roll), Ry @ Rx @ Rz)
    assert head_pose_rotation(0.3, 0, 0)[0] @ [0, 0, 1] > 0                  # yaw turns the face towards +x
    assert (head_pose_rotation(0, 0.3, 0) @ [0, 0, 1])[1] < 0                # pitch turns it down
    assert (head_pose_rotation(0, 0, 0.3) @ [1, 0, 0])[1] > 0                # roll turns +x towards +y


def test_flip_is_its_own_inverse_and_matches_the_matrix():
    p = np.random.default_rng(0).normal(size=(5, 3))
    assert np.array_equal(model_to_opencv(p), p @ FLIP_YZ.T)
    assert np.array_equal(opencv_to_model(model_to_opencv(p)), p)
    assert np.array_equal(model_to_opencv([0.0, 1.0, 2.0]), [0.0, -1.0, -2.0])   # y up -> y down, +z out -> forward
