"""Camera and parameter vector of the renderer.

Conventions (contract shared with the other stages):

* Model space: millimetres, x right, y up, the face looking along +z (ICT-FaceKit axes).
* Camera frame: OpenCV axes, x right, y down, z forward; a point is visible when z > 0.
* Pinhole: ``u = fx*x/z + cx``, ``v = fy*y/z + cy``; weak perspective: ``u = s*x + cx``,
  ``v = s*y + cy`` (depth = z). Pixel (row i, col j) has its centre at (j + 0.5, i + 0.5).
* Pose (7): ``rx, ry, rz`` Euler angles in radians, ``tx, ty, tz`` in mm, and ``f``
  (pinhole: focal length fx in px, fy follows with the camera's ratio fy/fx; weak
  perspective: the scale s in px/mm). A model point X maps to the camera frame as
  ``Y = Rz(rz) @ Ry(ry) @ Rx(rx) @ F @ X + t`` with ``F = diag(1, -1, -1)`` (model to
  OpenCV axes), so zero rotation is a frontal view of the face; rx nods (pitch about the
  camera x axis), ry turns (yaw about y), rz rolls (about the optical axis).
* Light (7): ``azimuth, elevation`` (radians; the direction towards the light in the
  camera frame is ``L = (sin az cos el, -sin el, -cos az cos el)``, so (0, 0) is a light
  at the camera and positive elevation lights from above), ``ambient, diffuse,
  specular`` intensities, ``shininess`` (Phong exponent) and ``balance`` b, the colour
  balance of the directional light: its RGB colour is ``(1 + b, 1, 1 - b)`` (warm/cool
  light, as in indoor photographs; it has no effect on one-channel images, where its
  Jacobian column is zero). Image model per channel c::

      I_c = (ambient + vis * col_c * (diffuse * max(N.L, 0) + specular * max(R.V, 0)^shininess)) * T_c(s)

  with ``vis`` the self-shadow visibility (0/1), ``T`` the texture at the interpolated
  texture coordinates s, ``R = 2 (N.L) N - L`` and ``V`` the unit vector towards the eye.
* Shape (K) multiplies ``RenderModel.shape_modes``; texture (L) multiplies
  ``RenderModel.texture_modes``.

Flat vector layout (``Params.to_vector``): ``[pose(7), light(7), shape(K), texture(L)]``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from facepipe.errors import InputError

POSE_NAMES = ("rx", "ry", "rz", "tx", "ty", "tz", "f")
LIGHT_NAMES = ("azimuth", "elevation", "ambient", "diffuse", "specular", "shininess", "balance")


@dataclass
class Camera:
    """Intrinsics of a pinhole or weak-perspective camera (pixels).

    For ``model="weak"`` ``fx`` is the scale s in px/mm and ``fy == fx``.
    """

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    model: str = "pinhole"

    def __post_init__(self):
        if self.model not in ("pinhole", "weak"):
            raise InputError(None, f"unknown camera model {self.model!r} (pinhole or weak)", "Camera.model")
        if self.width < 1 or self.height < 1:
            raise InputError(None, f"image size must be positive, got {self.width}x{self.height}", "Camera")
        if not (self.fx > 0 and self.fy > 0):
            raise InputError(None, f"focal lengths must be positive, got {self.fx}, {self.fy}", "Camera")

    @classmethod
    def weak(cls, width: int, height: int, scale: float, cx: float | None = None,
             cy: float | None = None) -> "Camera":
        """Weak perspective with ``scale`` px/mm; principal point defaults to the image centre."""
        return cls(width, height, scale, scale, width / 2 if cx is None else cx,
                   height / 2 if cy is None else cy, "weak")

    @classmethod
    def pinhole_fov(cls, width: int, height: int, fov_deg: float) -> "Camera":
        """Pinhole with square pixels, horizontal field of view ``fov_deg``, centred."""
        f = 0.5 * width / math.tan(math.radians(fov_deg) / 2)
        return cls(width, height, f, f, width / 2, height / 2, "pinhole")

    @property
    def is_weak(self) -> bool:
        return self.model == "weak"

    def with_focal(self, f: float) -> "Camera":
        """The same camera with fx = f (fy scaled by fy/fx)."""
        return Camera(self.width, self.height, f, f * self.fy / self.fx, self.cx, self.cy, self.model)


@dataclass
class Params:
    """All renderer parameters; see the module docstring for units and meaning."""

    pose: np.ndarray
    light: np.ndarray
    shape: np.ndarray = field(default_factory=lambda: np.zeros(0))
    texture: np.ndarray = field(default_factory=lambda: np.zeros(0))

    def __post_init__(self):
        self.pose = np.asarray(self.pose, dtype=np.float64).reshape(-1)
        self.light = np.asarray(self.light, dtype=np.float64).reshape(-1)
        self.shape = np.asarray(self.shape, dtype=np.float64).reshape(-1)
        self.texture = np.asarray(self.texture, dtype=np.float64).reshape(-1)
        if self.pose.size != 7:
            raise InputError(None, f"pose needs 7 values, got {self.pose.size}", "Params.pose")
        if self.light.size != 7:
            raise InputError(None, f"light needs 7 values, got {self.light.size}", "Params.light")

    @classmethod
    def default(cls, camera: Camera, n_shape: int = 0, n_texture: int = 0,
                distance_mm: float = 600.0) -> "Params":
        """Frontal face ``distance_mm`` in front of the camera, light from the upper left."""
        f = camera.fx
        tz = distance_mm
        light = [0.4, 0.3, 0.35, 0.65, 0.15, 12.0, 0.0]
        return cls([0, 0, 0, 0, 0, tz, f], light, np.zeros(n_shape), np.zeros(n_texture))

    @property
    def sizes(self) -> tuple[int, int, int, int]:
        return 7, 7, self.shape.size, self.texture.size

    def to_vector(self) -> np.ndarray:
        """Flat float64 vector ``[pose, light, shape, texture]``."""
        return np.concatenate([self.pose, self.light, self.shape, self.texture])

    def from_vector(self, x: np.ndarray) -> "Params":
        """A new Params with this one's sizes and the values of ``x``."""
        x = np.asarray(x, dtype=np.float64)
        k, l_ = self.shape.size, self.texture.size
        if x.size != 14 + k + l_:
            raise InputError(None, f"vector has {x.size} values, expected {14 + k + l_}", "Params.from_vector")
        return Params(x[:7], x[7:14], x[14:14 + k], x[14 + k:])

    def names(self) -> list[str]:
        """Parameter names in vector order."""
        return (list(POSE_NAMES) + list(LIGHT_NAMES) + [f"shape{i}" for i in range(self.shape.size)]
                + [f"tex{i}" for i in range(self.texture.size)])
