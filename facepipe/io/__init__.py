"""File formats: meshes (PLY/OBJ), landmarks (.pp/.ljson/.csv/.pts), images (PNG/JPEG/PPM,
OpenEXR), unit detection and per-item side files. Every writer is atomic."""

from facepipe.io.image import read_exr, read_image, write_exr, write_image
from facepipe.io.landmarks import CANONICAL_13, IBUG68_NAMES, read_landmarks, write_landmarks
from facepipe.io.mesh import Mesh, read_mesh, write_mesh
from facepipe.io.sidefiles import SidePaths, read_json, side_paths, write_json
from facepipe.io.units import detect_unit_scale

__all__ = [
    "Mesh", "read_mesh", "write_mesh", "read_landmarks", "write_landmarks", "CANONICAL_13",
    "IBUG68_NAMES", "read_image", "write_image", "read_exr", "write_exr", "detect_unit_scale",
    "side_paths", "SidePaths", "write_json", "read_json",
]
