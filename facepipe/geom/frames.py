"""Axis conventions and rotations — the one place where axes are flipped or angles turned.

Frames used in facepipe:

* **Model frame** (ICT-FaceKit, the registered shapes, the PDM): mm, x right (the
  subject's left), y up, the face looking along +z.
* **Scan frame** (simulated and imported scans): the scanner's, with the same
  handedness and axes as the model frame (y up, z towards the scanner); the head is in
  front of the scanner at z < 0.
* **OpenCV camera frame** (renderer, range-image camera): x right, y down, z forward
  (into the scene). Model/scan frame and OpenCV frame differ by ``FLIP_YZ``
  = diag(1, -1, -1), its own inverse (:func:`model_to_opencv` = :func:`opencv_to_model`).

Two named rotation conventions, both of the elementary rotations of
:func:`axis_rotations` (right-handed, angles in radians):

* **Render pose** (:func:`render_pose_rotation`): angles ``(rx, ry, rz)``,
  ``R = Rz(rz) @ Ry(ry) @ Rx(rx)``, applied in the OpenCV camera frame after ``FLIP_YZ``:
  ``Y = R @ FLIP_YZ @ X + t`` (``facepipe.render.camera`` documents the pose vector).
* **Head pose** (:func:`head_pose_rotation`): ``(yaw, pitch, roll)``,
  ``R = Ry(yaw) @ Rx(pitch) @ Rz(roll)`` in the model/scan frame: yaw turns the head
  about the vertical axis, pitch nods it, roll tilts it (the scanner's head pose and the
  gallery's view).
"""

from __future__ import annotations

import numpy as np

FLIP_YZ = np.diag([1.0, -1.0, -1.0])
"""(3,3) model/scan frame (y up, facing +z) <-> OpenCV camera frame (y down, z forward)."""

_FLIP_YZ_DIAG = np.array([1.0, -1.0, -1.0])


def model_to_opencv(points: np.ndarray) -> np.ndarray:
    """Points (..., 3) from the model/scan frame to OpenCV camera axes (y and z negated).

    Exact (a sign change per coordinate); the same function maps back
    (:func:`opencv_to_model`)."""
    return np.asarray(points) * _FLIP_YZ_DIAG


opencv_to_model = model_to_opencv


def axis_rotations(rx: float, ry: float, rz: float):
    """The elementary rotations (Rx, Ry, Rz), each (3,3), by angles in radians.

    Right-handed: ``Rz(a) @ (1,0,0) = (cos a, sin a, 0)``."""
    cx, cy, cz = np.cos([rx, ry, rz])
    sx, sy, sz = np.sin([rx, ry, rz])
    return (np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]]),
            np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]]),
            np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]]))


def render_pose_rotation(r):
    """Render pose: ``R = Rz(rz) Ry(ry) Rx(rx)`` for ``r = (rx, ry, rz)`` radians, and its
    derivatives ``dR`` (3,3,3) with ``dR[j] = dR/dr_j``."""
    cx, cy, cz = np.cos(r)
    sx, sy, sz = np.sin(r)
    rx, ry, rz = axis_rotations(*r)
    drx = np.array([[0, 0, 0], [0, -sx, -cx], [0, cx, -sx]])
    dry = np.array([[-sy, 0, cy], [0, 0, 0], [-cy, 0, -sy]])
    drz = np.array([[-sz, -cz, 0], [cz, -sz, 0], [0, 0, 0]])
    return rz @ ry @ rx, np.stack([rz @ ry @ drx, rz @ dry @ rx, drz @ ry @ rx])


def head_pose_rotation(yaw: float, pitch: float, roll: float) -> np.ndarray:
    """Head pose: ``R = Ry(yaw) Rx(pitch) Rz(roll)`` (3,3), radians, model/scan frame
    applied as ``x' = R @ x``. Positive yaw turns the face direction (+z) towards +x,
    positive pitch turns it down (towards -y), positive roll turns +x towards +y."""
    Rx, Ry, Rz = axis_rotations(pitch, yaw, roll)
    return Ry @ Rx @ Rz
