"""OpenCL renderer of the face model: visibility buffer, Phong shading with self-shadowing,
analytic Jacobian and Gauss-Newton reductions, image pyramid and colour bands.

Conventions (axes, parameters, units) are documented in ``facepipe.render.camera``.
``depth_and_ids`` (module level) uses a cached default ``Renderer()`` without a model.
"""

from facepipe.render.camera import LIGHT_NAMES, POSE_NAMES, Camera, Params
from facepipe.render.exr import save_jacobian_exr
from facepipe.render.model import RenderModel, face_model_from_ict, procedural_texture
from facepipe.render.renderer import Renderer, depth_and_ids
from facepipe.render.results import DepthIds, NormalEquations, RenderResult

__all__ = [
    "Camera", "Params", "POSE_NAMES", "LIGHT_NAMES", "RenderModel", "face_model_from_ict",
    "procedural_texture", "Renderer", "RenderResult", "DepthIds", "NormalEquations", "depth_and_ids",
    "save_jacobian_exr",
]
