"""One item of the simulated scan dataset, end to end: subject → closed mesh → range scan.

Items: ``expr00``…``expr34`` are one person (identity drawn once from the seed) with
neutral (``expr00``) and 34 extreme expressions (:data:`EXPRESSIONS`); ``id00``…``id23``
are other people (identity coefficients ~ N(0,1)) with neutral faces. Everything is
drawn from ``numpy.random.default_rng([seed, crc32(key)])``, so an item depends only on
the seed and its id.

Scan frame (the frame of the written PLY and landmarks): the scanner's, with y up and z
towards the scanner (OpenCV camera frame with y and z negated); the head is about
700 mm in front of it. ``x_scan = R @ x_model + t`` with (R, t) in the ground truth.
"""

from __future__ import annotations

import functools
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import igl
import numpy as np

from facepipe.geom.frames import head_pose_rotation, model_to_opencv, opencv_to_model
from facepipe.geom.sampling import bilinear_uv
from facepipe.geom.triangles import orient_towards
from facepipe.io import Mesh
from facepipe.landmarks import CANONICAL_13
from facepipe.synth.albedo import load_albedo, person_texture
from facepipe.synth.closure import KIND_EYE, KIND_MODEL, KIND_MOUTH, Closure
from facepipe.io.ict import IctModel
from facepipe.synth.scanner import RangeScan, ScannerConfig, scan

KIND_TORSO = 3
KIND_NAMES = {KIND_MODEL: "model", KIND_EYE: "eye cap", KIND_MOUTH: "mouth interior", KIND_TORSO: "shoulders"}
LANDMARK_NOISE_MM = 1.5
RANGE_MM = 700.0
PIVOT = np.array([0.0, -110.0, -10.0])   # head rotates about the neck (model frame, mm)

EXPRESSIONS: list[tuple[str, dict[str, float]]] = [
    ("neutral", {}),
    ("jaw_open_wide", {"jawOpen": 1.0}),
    ("o_mouth", {"jawOpen": 0.6, "mouthFunnel": 0.8}),
    ("smile", {"mouthSmile_L": 1.0, "mouthSmile_R": 1.0}),
    ("broad_smile", {"mouthSmile_L": 1.0, "mouthSmile_R": 1.0, "jawOpen": 0.3, "cheekSquint_L": 0.7, "cheekSquint_R": 0.7}),
    ("smile_left", {"mouthSmile_L": 1.0}),
    ("smile_right_squint", {"mouthSmile_R": 1.0, "eyeSquint_R": 0.6}),
    ("pucker", {"mouthPucker": 1.0}),
    ("funnel", {"mouthFunnel": 1.0}),
    ("brows_up", {"browInnerUp_L": 1.0, "browInnerUp_R": 1.0, "browOuterUp_L": 1.0, "browOuterUp_R": 1.0,
                  "eyeWide_L": 0.5, "eyeWide_R": 0.5}),
    ("frown", {"browDown_L": 1.0, "browDown_R": 1.0, "noseSneer_L": 0.5, "noseSneer_R": 0.5}),
    ("eyes_closed", {"eyeBlink_L": 1.0, "eyeBlink_R": 1.0}),
    ("wink_left", {"eyeBlink_L": 1.0, "mouthSmile_L": 0.5}),
    ("wink_right", {"eyeBlink_R": 1.0}),
    ("cheeks_puffed", {"cheekPuff_L": 1.0, "cheekPuff_R": 1.0}),
    ("cheek_puff_left", {"cheekPuff_L": 1.0, "mouthLeft": 0.5}),
    ("mouth_left", {"mouthLeft": 1.0, "jawLeft": 0.6}),
    ("mouth_right", {"mouthRight": 1.0, "jawRight": 0.6}),
    ("sad", {"mouthFrown_L": 1.0, "mouthFrown_R": 1.0, "mouthShrugLower": 0.6, "browInnerUp_L": 0.6, "browInnerUp_R": 0.6}),
    ("grimace", {"mouthStretch_L": 1.0, "mouthStretch_R": 1.0, "jawOpen": 0.3}),
    ("lips_pressed", {"mouthPress_L": 1.0, "mouthPress_R": 1.0, "mouthRollLower": 0.5}),
    ("lips_rolled_in", {"mouthRollUpper": 1.0, "mouthRollLower": 1.0}),
    ("sneer", {"mouthUpperUp_L": 1.0, "mouthUpperUp_R": 1.0, "noseSneer_L": 1.0, "noseSneer_R": 1.0}),
    ("sneer_left", {"noseSneer_L": 1.0, "mouthUpperUp_L": 1.0}),
    ("jaw_forward", {"jawForward": 1.0, "mouthShrugLower": 0.5}),
    ("surprise", {"jawOpen": 1.0, "browInnerUp_L": 1.0, "browInnerUp_R": 1.0, "browOuterUp_L": 1.0,
                  "browOuterUp_R": 1.0, "eyeWide_L": 1.0, "eyeWide_R": 1.0}),
    ("scream", {"jawOpen": 0.5, "mouthStretch_L": 0.8, "mouthStretch_R": 0.8, "browDown_L": 0.8, "browDown_R": 0.8,
                "eyeSquint_L": 0.7, "eyeSquint_R": 0.7}),
    ("dimples", {"mouthDimple_L": 1.0, "mouthDimple_R": 1.0, "mouthSmile_L": 0.4, "mouthSmile_R": 0.4}),
    ("lower_teeth", {"mouthLowerDown_L": 1.0, "mouthLowerDown_R": 1.0, "jawOpen": 0.2}),
    ("squint", {"eyeSquint_L": 1.0, "eyeSquint_R": 1.0, "cheekSquint_L": 1.0, "cheekSquint_R": 1.0}),
    ("brows_asymmetric", {"browOuterUp_L": 1.0, "browDown_R": 1.0}),
    ("jaw_open_left", {"jawOpen": 0.8, "jawLeft": 0.5}),
    ("kiss_left", {"mouthPucker": 0.7, "jawOpen": 0.4, "mouthLeft": 0.4}),
    ("laugh", {"mouthSmile_L": 1.0, "mouthSmile_R": 1.0, "eyeBlink_L": 0.8, "eyeBlink_R": 0.8, "jawOpen": 0.5}),
    ("pout", {"mouthShrugUpper": 1.0, "mouthShrugLower": 1.0, "mouthFrown_L": 0.5, "mouthFrown_R": 0.5}),
]


def items(n_expressions: int = 35, n_identities: int = 24) -> list[str]:
    """Item ids: ``expr00``… (one person, :data:`EXPRESSIONS` in order) then ``id00``… (neutral people)."""
    if not 1 <= n_expressions <= len(EXPRESSIONS):
        raise ValueError(f"n_expressions must be in 1..{len(EXPRESSIONS)}, got {n_expressions}")
    return [f"expr{k:02d}" for k in range(n_expressions)] + [f"id{k:02d}" for k in range(n_identities)]


def rng_for(seed: int, key: str) -> np.random.Generator:
    """A generator that depends only on ``seed`` and the string ``key``."""
    return np.random.default_rng([int(seed), zlib.crc32(key.encode())])


@dataclass
class Subject:
    """Everything drawn for one item (ground truth)."""

    item: str
    expression_name: str
    identity: np.ndarray          # (K,) identity coefficients
    expression: np.ndarray        # (53,) expression weights
    yaw_pitch_roll: np.ndarray    # (3,) radians
    rotation: np.ndarray          # (3,3) model -> scan frame
    translation: np.ndarray       # (3,) mm
    texture: np.ndarray           # (L,) texture coefficients
    light_dir: np.ndarray         # (3,) unit, scan frame, towards the light
    ambient: float
    diffuse: float
    shirt: np.ndarray = field(default_factory=lambda: np.zeros(3))


def draw_subject(model: IctModel, item: str, seed: int, n_texture: int) -> Subject:
    """Draw the subject, expression, pose, albedo and light of ``item`` (see module doc)."""
    person = "expr" if item.startswith("expr") else item
    if item.startswith("expr"):
        name, weights = EXPRESSIONS[int(item[4:])]
    elif item.startswith("id"):
        name, weights = "neutral", {}
    else:
        raise ValueError(f"unknown synthetic scan item {item!r} (expected exprNN or idNN)")
    prng = rng_for(seed, "person:" + person)
    identity = prng.standard_normal(model.identity_modes.shape[0])
    texture = prng.standard_normal(n_texture)
    shirt = prng.uniform(0.15, 0.8, 3)
    rng = rng_for(seed, "scan:" + item)
    expression = np.zeros(len(model.expression_names))
    for k, w in weights.items():
        expression[model.expression_index(k)] = w * rng.uniform(0.9, 1.0)
    ypr = np.radians([rng.uniform(-25, 25), rng.uniform(-15, 15), rng.uniform(-5, 5)])
    R = head_pose_rotation(*ypr)
    t = PIVOT - R @ PIVOT + np.array([rng.uniform(-15, 15), rng.uniform(10, 40), -RANGE_MM + rng.uniform(-30, 30)])
    az, el = rng.uniform(-0.7, 0.7), rng.uniform(-0.2, 0.6)
    light = np.array([np.sin(az) * np.cos(el), np.sin(el), np.cos(az) * np.cos(el)])
    return Subject(item, name, identity, expression, ypr, R, t, texture, light,
                   float(rng.uniform(0.35, 0.5)), float(rng.uniform(0.5, 0.7)), shirt)


def torso(model_vertices: np.ndarray, rows: int = 24, cols: int = 48) -> tuple[np.ndarray, np.ndarray]:
    """Shoulders and chest below the head shell (model frame, not posed with the head).

    A front half elliptic tube from just above the shell's lower rim to 160 mm below it,
    widening from the neck to the shoulders, faces towards +z. Returns (vertices (rows*cols,3) mm, faces (F,3)).
    """
    ymin = model_vertices[:, 1].min()
    h = np.linspace(0.0, 1.0, rows)[:, None]
    th = np.linspace(0.08 * np.pi, 0.92 * np.pi, cols)[None, :]
    widen = np.clip(h / 0.35, 0, 1)
    widen = widen * widen * (3 - 2 * widen)
    a = 95.0 + 120.0 * widen
    b = 80.0 + 40.0 * widen
    x = a * np.cos(th)
    z = -45.0 + b * np.sin(th)
    y = ymin + 40.0 - 200.0 * h - 25 * widen * np.cos(th) ** 2      # shoulders slope down
    V = np.stack([x, y, z], -1).reshape(-1, 3)
    g = np.arange(rows * cols).reshape(rows, cols)
    a_, b_, c_, d_ = g[:-1, :-1], g[:-1, 1:], g[1:, :-1], g[1:, 1:]
    T = np.concatenate([np.stack([a_, b_, d_], -1).reshape(-1, 3), np.stack([a_, d_, c_], -1).reshape(-1, 3)])
    return V, orient_towards(V, T, [0.0, 0.0, 1.0]).astype(np.int32)


@dataclass
class SynthScan:
    """A finished simulated scan (scan frame, mm) with its landmarks and ground truth arrays.

    mesh: vertices (V,3) float64 mm, faces (F,3) int32, colors (V,3) float32 in [0,1]."""

    mesh: Mesh
    landmarks: dict[str, np.ndarray]
    truth: dict[str, np.ndarray]


def make_scan(model: IctModel, closure: Closure, albedo_mean: np.ndarray, albedo_modes: np.ndarray,
              subject: Subject, cfg: ScannerConfig, seed: int) -> SynthScan:
    """Simulate one scan of ``subject``: deform, close, pose, scan, colour, landmark."""
    rng = rng_for(seed, "scanner:" + subject.item)
    shape = model.shape(subject.identity, subject.expression)
    closed = closure.close(shape)
    tv, tt = torso(model.neutral)
    R, t = subject.rotation, subject.translation
    head_scan = closed.vertices @ R.T + t
    torso_scan = tv + np.array([0.0, t[1], t[2]])          # the body does not turn with the head
    verts = np.concatenate([head_scan, torso_scan])
    faces = np.concatenate([closed.faces, tt + len(head_scan)])
    kind = np.concatenate([closed.tri_kind, np.full(len(tt), KIND_TORSO, np.uint8)])
    tex = person_texture(albedo_mean, albedo_modes, subject.texture)
    local_uv = closed.local_uv

    def albedo(tri: np.ndarray, bary: np.ndarray) -> np.ndarray:
        out = np.empty((len(tri), 3))
        k = kind[tri]
        m = k == KIND_MODEL
        uv = np.einsum("pk,pkd->pd", bary[m], model.uv[model.face_uv[tri[m]]])
        out[m] = bilinear_uv(tex, uv)
        for kk in (KIND_EYE, KIND_MOUTH):
            s = k == kk
            local = np.einsum("pk,pkd->pd", bary[s], local_uv[faces[tri[s]]])
            if kk == KIND_EYE:
                r = np.linalg.norm(local, axis=1)[:, None]
                iris = np.array([0.25, 0.16, 0.1]) * (0.6 + 0.4 * subject.shirt[0])
                out[s] = np.where(r < 0.18, 0.03, np.where(r < 0.45, iris, np.array([0.85, 0.82, 0.78])))
            else:
                row = local[:, 1:2]
                teeth = (np.abs(row - 0.25) < 0.12) | (np.abs(row - 0.75) < 0.1)
                out[s] = np.where(teeth, np.array([0.8, 0.76, 0.66]), np.array([0.45, 0.18, 0.17]))
        out[k == KIND_TORSO] = subject.shirt
        return out

    def luminance(tri, bary):
        return albedo(tri, bary) @ np.array([0.3, 0.59, 0.11])

    rs: RangeScan = scan(model_to_opencv(verts), faces, luminance, cfg, rng)
    V = opencv_to_model(rs.vertices)             # back to the scan frame (y up, z towards the scanner)
    # colour camera: albedo x (ambient + diffuse Lambert + a little specular), smooth normals
    vn = igl.per_vertex_normals(verts, faces)
    nrm = np.einsum("pk,pkd->pd", rs.bary, vn[faces[rs.tri_id]])
    nrm /= np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-12)
    L = subject.light_dir
    ndl = np.clip(nrm @ L, 0.0, None)
    view = -V / np.linalg.norm(V, axis=1, keepdims=True)
    h = (L + view) / np.linalg.norm(L + view, axis=1, keepdims=True)
    spec = 0.08 * np.clip((nrm * h).sum(1), 0, None) ** 20
    col = albedo(rs.tri_id, rs.bary) * (subject.ambient + subject.diffuse * ndl)[:, None] + spec[:, None]
    col = np.clip(col + rng.normal(0, 0.01, col.shape), 0.0, 1.0).astype(np.float32)
    # landmarks: true positions on the posed model, annotation noise, snapped to the scan surface
    idx = np.array([int(n) for n in CANONICAL_13])
    true_lm = head_scan[model.landmarks68[idx]]
    noisy = true_lm + rng.normal(0.0, LANDMARK_NOISE_MM / np.sqrt(3), true_lm.shape)
    _, _, snapped = igl.point_mesh_squared_distance(noisy, V, rs.faces)
    landmarks = {n: snapped[i] for i, n in enumerate(CANONICAL_13)}
    vkind = kind[rs.tri_id]
    model_tri = np.where(vkind == KIND_MODEL, rs.tri_id, -1).astype(np.int32)
    truth = {
        "model_tri": model_tri, "bary": rs.bary, "kind": vkind.astype(np.uint8), "outlier": rs.outlier,
        "pixel": rs.pixel, "identity": subject.identity, "expression": subject.expression,
        "expression_names": np.array(model.expression_names), "expression_label": np.array(subject.expression_name),
        "rotation": R, "translation": t, "yaw_pitch_roll": subject.yaw_pitch_roll, "texture": subject.texture,
        "light_dir": L, "ambient": np.float64(subject.ambient), "diffuse": np.float64(subject.diffuse),
        "noise_sigma": np.float64(rs.noise_sigma),
        "camera": np.array([cfg.width, cfg.height, cfg.focal, cfg.focal, cfg.width / 2, cfg.height / 2]),
        "landmark_names": np.array(CANONICAL_13), "landmarks_true": true_lm,
        "kind_names": np.array([KIND_NAMES[k] for k in sorted(KIND_NAMES)]),
    }
    return SynthScan(Mesh(V, rs.faces, col), landmarks, truth)


@functools.lru_cache(maxsize=2)
def _model_cached(path: str, mtime_ns: int) -> tuple[IctModel, Closure]:
    from facepipe.io.ict import load_ict

    model = load_ict(path)
    return model, Closure(model)


@functools.lru_cache(maxsize=2)
def _albedo_cached(path: str, mtime_ns: int) -> tuple[np.ndarray, np.ndarray]:
    return load_albedo(path)


def load_inputs(model_path, albedo_path) -> tuple[IctModel, Closure, np.ndarray, np.ndarray]:
    """(model, closure, albedo mean, albedo modes), cached per process (many items, one model)."""
    mp, ap = Path(model_path), Path(albedo_path)
    model, closure = _model_cached(str(mp), mp.stat().st_mtime_ns)
    mean, modes = _albedo_cached(str(ap), ap.stat().st_mtime_ns)
    return model, closure, mean, modes


def write_scan(result: SynthScan, mesh_path, landmarks_path, truth_path, mesh_name: str | None = None) -> None:
    """Write the scan (binary PLY with colour), its 13 landmarks (``.pp``) and ground truth (``.npz``).

    mesh_name: the file name the ``.pp`` names in ``DataFileName`` — the mesh's final name
    when ``mesh_path`` is a temporary file that is renamed afterwards (default: the name of
    ``mesh_path``)."""
    from facepipe.io import write_landmarks, write_mesh
    from facepipe.synth.npz import save_npz

    write_mesh(mesh_path, result.mesh, binary=True)
    write_landmarks(landmarks_path, result.landmarks, mesh_name=mesh_name or Path(mesh_path).name)
    save_npz(truth_path, **result.truth)


def generate(model_path, albedo_path, item: str, seed: int, cfg: ScannerConfig) -> SynthScan:
    """Simulate dataset item ``item`` (see :func:`items`) from the model and albedo files."""
    model, closure, mean, modes = load_inputs(model_path, albedo_path)
    subject = draw_subject(model, item, seed, modes.shape[0])
    return make_scan(model, closure, mean, modes, subject, cfg, seed)
