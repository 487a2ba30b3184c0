"""The model file: ``.npz`` (ours) and the statismo / scalismo-faces HDF5 layout (``.h5``).

HDF5 layout (statismo 0.9 as written by scalismo-faces' ``MoMoIO``; the Basel Face Model
2017 files look the same), for each of the groups ``/shape`` (identity), ``/expression``
and ``/color`` (per-vertex RGB):

```
GROUP/model/mean            float32 (3N,)    vertex-major x0 y0 z0 x1 … (colour: r0 g0 b0 …)
GROUP/model/pcaBasis        float32 (3N, K)  ORTHONORMAL columns (statismo ≥ 0.9; 0.8 stored U·√λ)
GROUP/model/pcaVariance     float32 (K,)     eigenvalues (mm² / colour²)
GROUP/model/noiseVariance   float32 (1,)     PPCA noise: mean of the dropped eigenvalues per coordinate
GROUP/representer           attributes name ("gravis::Mesh{Shape,Expression,Color}Representer"),
                            datasetType = "POLYGON_MESH"
GROUP/representer/points    float32 (3, N)   the reference mesh (the identity mean), row = x, y, z
GROUP/representer/cells     int32   (3, T)   triangles, one per column
GROUP/representer/colorspace string "RGB"    (colour group only)
GROUP/modelinfo/build-time  string "YYYY-MM-DD HH:MM:SS" (UTC): $SOURCE_DATE_EPOCH when set (the
                            reproducible-builds convention), else the fixed 1970-01-01 00:00:00 —
                            not the wall clock, so identical inputs give a byte-identical file
GROUP/version/majorVersion = 0, minorVersion = 9 (int32)
/version/majorVersion = 0, /version/minorVersion = 9
/catalog/MorphableModel{,.shape,.color,.expression}/{modelType,modelPath}
/metadata/landmarks/json    scalismo landmark JSON (the 68 iBUG points on the mean)
```

The expression group's mean is the zero offset (its PCA is about the neutral). What the
layout has no place for — the UVs, the texture-map PCA, provenance — goes under
``/facepipe`` (ignored by statismo readers). :func:`load_model` reads either file and
refuses an HDF5 file of another layout with an InputError naming the missing dataset.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import numpy as np

from facepipe.atomic import atomic_path
from facepipe.errors import InputError
from facepipe.pdm.model import FaceModel
from facepipe.pdm.pca import PCAModel
from facepipe.pdm.texture import TexturePCA

GROUPS = {"shape": "identity", "expression": "expression", "color": "color"}
REPRESENTER = {"shape": "gravis::MeshShapeRepresenter", "expression": "gravis::MeshExpressionRepresenter",
               "color": "gravis::MeshColorRepresenter"}
MODEL_TYPE = {"shape": "POLYGON_MESH_MODEL", "expression": "POLYGON_MESH_DATA_MODEL",
              "color": "POLYGON_MESH_DATA_MODEL"}


def build_time() -> str:
    """The ``modelinfo/build-time`` string: ``$SOURCE_DATE_EPOCH`` (seconds since 1970, UTC)
    when set, else the epoch itself; never the wall clock (a rebuild from identical inputs
    must give identical bytes). InputError for a SOURCE_DATE_EPOCH that is not an integer."""
    raw = os.environ.get("SOURCE_DATE_EPOCH", "0").strip() or "0"
    try:
        epoch = int(raw)
    except ValueError:
        raise InputError(None, f"SOURCE_DATE_EPOCH must be an integer (seconds), got {raw!r}", "model file") from None
    return time.strftime("%Y-%m-%d %H:%M:%S", time.gmtime(epoch))


def noise_variance(pca: PCAModel) -> float:
    """PPCA noise variance per coordinate: the variance the kept modes leave, over the dropped dimensions."""
    rest = max(pca.total_variance - float(pca.variance.sum()), 0.0)
    dropped = pca.dim - pca.n_modes
    return rest / dropped if dropped > 0 else 0.0


# ----------------------------------------------------------------- npz


def _pca_arrays(prefix: str, pca: PCAModel) -> dict:
    return {f"{prefix}_mean": pca.mean, f"{prefix}_basis": pca.basis, f"{prefix}_variance": pca.variance,
            f"{prefix}_total_variance": np.float64(pca.total_variance), f"{prefix}_n_samples": np.int64(pca.n_samples)}


def _pca_from(d, prefix: str, path: Path) -> PCAModel:
    try:
        return PCAModel(d[f"{prefix}_mean"].astype(np.float64), d[f"{prefix}_basis"].astype(np.float64),
                        d[f"{prefix}_variance"].astype(np.float64), float(d[f"{prefix}_total_variance"]),
                        int(d[f"{prefix}_n_samples"]))
    except KeyError as e:
        raise InputError(path, f"not a facepipe model file: missing array {e.args[0]}") from None


def save_npz(path: str | Path, model: FaceModel) -> None:
    """Write ``model`` as one ``.npz`` (atomic)."""
    arrays = {"faces": model.faces, "uv": model.uv, "landmarks68": model.landmarks68,
              "info": np.array(json.dumps(model.info)), "format": np.array("facepipe-model-1")}
    arrays |= _pca_arrays("identity", model.identity) | _pca_arrays("expression", model.expression)
    if model.color is not None:
        arrays |= _pca_arrays("color", model.color)
    if model.texture is not None:
        arrays |= _pca_arrays("texture", model.texture.model)
        arrays |= {"texture_size": np.int64(model.texture.size), "texture_inside": model.texture.inside}
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            np.savez_compressed(f, **arrays)


def _load_npz(path: Path) -> FaceModel:
    try:
        d = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as e:
        raise InputError(path, f"cannot read model file: {e}") from None
    if "format" not in d.files or str(d["format"]) != "facepipe-model-1":
        raise InputError(path, "not a facepipe model file (no format 'facepipe-model-1')")
    color = _pca_from(d, "color", path) if "color_mean" in d.files else None
    texture = None
    if "texture_mean" in d.files:
        texture = TexturePCA(_pca_from(d, "texture", path), int(d["texture_size"]), d["texture_inside"].astype(bool))
    m = FaceModel(d["faces"].astype(np.int32), d["uv"].astype(np.float64), d["landmarks68"].astype(np.int32),
                  _pca_from(d, "identity", path), _pca_from(d, "expression", path), color, texture,
                  json.loads(str(d["info"])))
    _check(m, path)
    return m


# ----------------------------------------------------------------- HDF5 (statismo)


def _write_group(h5, name: str, pca: PCAModel, points: np.ndarray, faces: np.ndarray) -> None:
    g = h5.create_group(name)
    m = g.create_group("model")
    m.create_dataset("mean", data=pca.mean.astype(np.float32))
    m.create_dataset("pcaBasis", data=pca.basis.astype(np.float32))
    m.create_dataset("pcaVariance", data=pca.variance.astype(np.float32))
    m.create_dataset("noiseVariance", data=np.array([noise_variance(pca)], np.float32))
    r = g.create_group("representer")
    r.attrs["name"] = REPRESENTER[name]
    r.attrs["datasetType"] = "POLYGON_MESH"
    r.create_dataset("points", data=points.T.astype(np.float32))
    r.create_dataset("cells", data=faces.T.astype(np.int32))
    if name == "color":
        r.create_dataset("colorspace", data="RGB")
    info = g.create_group("modelinfo")
    info.create_dataset("build-time", data=build_time())
    info.create_dataset("scores", data=np.zeros((1, 1), np.float32))
    v = g.create_group("version")
    v.create_dataset("majorVersion", data=np.int32(0))
    v.create_dataset("minorVersion", data=np.int32(9))


def save_h5(path: str | Path, model: FaceModel) -> None:
    """Write ``model`` in the statismo / scalismo-faces layout (module docstring), atomically."""
    import h5py

    N = model.n_vertices
    points = model.identity.mean.reshape(N, 3)
    with atomic_path(path) as tmp:
        with h5py.File(tmp, "w") as h5:
            v = h5.create_group("version")
            v.create_dataset("majorVersion", data=np.int32(0))
            v.create_dataset("minorVersion", data=np.int32(9))
            groups = {"shape": model.identity, "expression": model.expression}
            if model.color is not None:
                groups["color"] = model.color
            cat = h5.create_group("catalog")
            e = cat.create_group("MorphableModel")
            e.create_dataset("modelType", data="CUSTOM_MODEL")
            e.create_dataset("modelPath", data="/")
            for name, pca in groups.items():
                _write_group(h5, name, pca, points, model.faces)
                e = cat.create_group(f"MorphableModel.{name}")
                e.create_dataset("modelType", data=MODEL_TYPE[name])
                e.create_dataset("modelPath", data=f"/{name}")
            lms = [{"id": str(i), "coordinates": points[v].tolist()} for i, v in enumerate(model.landmarks68)]
            h5.create_group("metadata").create_group("landmarks").create_dataset("json", data=json.dumps(lms))
            fp = h5.create_group("facepipe")
            fp.create_dataset("uv", data=model.uv)
            fp.create_dataset("landmarks68", data=model.landmarks68.astype(np.int32))
            fp.create_dataset("info", data=json.dumps(model.info))
            for name, pca in (("identity", model.identity), ("expression", model.expression)):
                fp.create_dataset(f"{name}_total_variance", data=np.float64(pca.total_variance))
                fp.create_dataset(f"{name}_n_samples", data=np.int64(pca.n_samples))
            if model.color is not None:
                fp.create_dataset("color_total_variance", data=np.float64(model.color.total_variance))
                fp.create_dataset("color_n_samples", data=np.int64(model.color.n_samples))
            if model.texture is not None:
                t = fp.create_group("texture")
                tm = model.texture.model
                t.create_dataset("mean", data=tm.mean.astype(np.float32), compression="gzip")
                t.create_dataset("pcaBasis", data=tm.basis.astype(np.float32), compression="gzip")
                t.create_dataset("pcaVariance", data=tm.variance.astype(np.float32))
                t.create_dataset("total_variance", data=np.float64(tm.total_variance))
                t.create_dataset("n_samples", data=np.int64(tm.n_samples))
                t.create_dataset("size", data=np.int64(model.texture.size))
                t.create_dataset("inside", data=model.texture.inside)


def _need(h5, key: str, path: Path):
    if key not in h5:
        raise InputError(path, f"not a statismo face model: no dataset /{key}")
    return h5[key]


def _str(ds) -> str:
    v = ds[()]
    return v.decode() if isinstance(v, bytes) else str(v)


def _read_group(h5, name: str, path: Path, extra, ours: str) -> tuple[PCAModel, np.ndarray, np.ndarray]:
    """One statismo model group; ``extra``/``ours``: our /facepipe group and this model's name there."""
    mean = np.asarray(_need(h5, f"{name}/model/mean", path), np.float64).ravel()
    basis = np.asarray(_need(h5, f"{name}/model/pcaBasis", path), np.float64)
    var = np.asarray(_need(h5, f"{name}/model/pcaVariance", path), np.float64).ravel()
    points = np.asarray(_need(h5, f"{name}/representer/points", path), np.float64)
    cells = np.asarray(_need(h5, f"{name}/representer/cells", path), np.int64)
    if points.ndim != 2 or points.shape[0] != 3:
        raise InputError(path, f"/{name}/representer/points must be (3, N), got {points.shape}")
    if cells.ndim != 2 or cells.shape[0] != 3:
        raise InputError(path, f"/{name}/representer/cells must be (3, T), got {cells.shape}")
    n = points.shape[1]
    if basis.ndim != 2 or basis.shape[0] != 3 * n or mean.shape != (3 * n,) or var.shape != (basis.shape[1],):
        raise InputError(path, f"/{name}: mean {mean.shape}, pcaBasis {basis.shape}, pcaVariance {var.shape} "
                         f"do not fit {n} points")
    vg = f"{name}/version" if f"{name}/version/majorVersion" in h5 else "version"
    major = int(h5[f"{vg}/majorVersion"][()]) if f"{vg}/majorVersion" in h5 else 0
    minor = int(h5[f"{vg}/minorVersion"][()]) if f"{vg}/minorVersion" in h5 else 8
    if (major, minor) == (0, 8):       # old statismo: the basis holds U·√λ
        basis = basis / np.maximum(np.linalg.norm(basis, axis=0), 1e-12)
    noise = np.asarray(_need(h5, f"{name}/model/noiseVariance", path), np.float64).ravel()
    tv = float(extra[f"{ours}_total_variance"][()]) if f"{ours}_total_variance" in extra else \
        float(var.sum() + (noise[0] if noise.size else 0.0) * (3 * n - len(var)))
    ns = int(extra[f"{ours}_n_samples"][()]) if f"{ours}_n_samples" in extra else 0
    return PCAModel(mean, basis, var, tv, ns), points.T, cells.T


def _load_h5(path: Path) -> FaceModel:
    import h5py

    try:
        h5 = h5py.File(path, "r")
    except OSError as e:
        raise InputError(path, f"cannot read HDF5 file: {e}") from None
    with h5:
        fp = h5["facepipe"] if "facepipe" in h5 else {}
        identity, points, cells = _read_group(h5, "shape", path, fp, "identity")
        if "expression" in h5:
            expression, p2, _ = _read_group(h5, "expression", path, fp, "expression")
            if p2.shape != points.shape:
                raise InputError(path, "/expression has another number of points than /shape")
        else:
            expression = PCAModel.empty(identity.dim)
        color = _read_group(h5, "color", path, fp, "color")[0] if "color" in h5 else None
        if "uv" in fp:
            uv = np.asarray(fp["uv"], np.float64)
            lm = np.asarray(fp["landmarks68"], np.int32)
            info = json.loads(_str(fp["info"]))
        else:   # a statismo file not written by us: no UVs, no landmark vertices
            uv = np.zeros((len(points), 2))
            lm = np.zeros(0, np.int32)
            info = {"source": str(path)}
        texture = None
        if "texture" in fp:
            t = fp["texture"]
            tm = PCAModel(np.asarray(t["mean"], np.float64), np.asarray(t["pcaBasis"], np.float64),
                          np.asarray(t["pcaVariance"], np.float64), float(np.asarray(t["total_variance"])),
                          int(np.asarray(t["n_samples"])))
            texture = TexturePCA(tm, int(np.asarray(t["size"])), np.asarray(t["inside"], bool))
    m = FaceModel(cells.astype(np.int32), uv, lm, identity, expression, color, texture, info)
    _check(m, path)
    return m


def _check(m: FaceModel, path: Path) -> None:
    n = m.n_vertices
    for name, pca in (("identity", m.identity), ("expression", m.expression), ("color", m.color)):
        if pca is not None and pca.dim != 3 * n:
            raise InputError(path, f"{name} model has {pca.dim} values per sample, expected {3 * n}")
        if pca is not None and not (np.isfinite(pca.mean).all() and np.isfinite(pca.basis).all()):
            raise InputError(path, f"{name} model holds non-finite values")
    if m.faces.size and (m.faces.min() < 0 or m.faces.max() >= n):
        raise InputError(path, f"triangle indices outside [0, {n})")


def load_model(path: str | Path) -> FaceModel:
    """Read a model written by :func:`save_npz` (``.npz``) or :func:`save_h5` (``.h5``/``.hdf5``),
    or a statismo shape model of the same layout (then without UVs and texture)."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "model file not found")
    if path.suffix in (".h5", ".hdf5"):
        return _load_h5(path)
    if path.suffix == ".npz":
        return _load_npz(path)
    raise InputError(path, f"unknown model file type {path.suffix!r} (.npz, .h5 or .hdf5)")
