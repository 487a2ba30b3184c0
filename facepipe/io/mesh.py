"""Triangle meshes: PLY (ASCII, binary little/big endian) and Wavefront OBJ (+ .mtl texture).

Coordinates are kept in the file's units (see ``facepipe.io.units`` for conversion to mm).
Polygons are triangulated as fans ``(0, j, j+1)``. PLY vertex normals (nx, ny, nz) and any
other scalar vertex property (e.g. a registration's per-vertex confidence) are kept; OBJ
normals and groups are ignored.
"""

from __future__ import annotations

import dataclasses
import io
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from facepipe.atomic import atomic_path, write_text
from facepipe.errors import InputError
from facepipe.io.image import read_image, write_image


@dataclass
class Mesh:
    """A triangle mesh with optional per-vertex colour, texture coordinates and texture.

    vertices: (N,3) float64; faces: (M,3) int32 indices into vertices.
    colors: (N,3) float32 in [0,1]. uv: (N,2) per vertex, or (T,2) with face_uv (M,3) int32
    giving each triangle corner's index into uv (OBJ-style, allows seams). uv origin is the
    bottom-left of the texture (OBJ/PLY convention). texture: (H,W,C) float32 in [0,1].
    normals: (N,3) float32 per-vertex normals. vertex_data: extra per-vertex scalars,
    name -> (N,) float32 (PLY ``property float NAME``; names are PLY identifiers).
    """

    vertices: np.ndarray
    faces: np.ndarray
    colors: np.ndarray | None = None
    uv: np.ndarray | None = None
    face_uv: np.ndarray | None = None
    texture: np.ndarray | None = None
    texture_path: Path | None = None
    normals: np.ndarray | None = None
    vertex_data: dict[str, np.ndarray] | None = None

    def corner_uv(self) -> np.ndarray | None:
        """Texture coordinates per triangle corner, (M,3,2) float64, or None without uv."""
        if self.uv is None:
            return None
        idx = self.faces if self.face_uv is None else self.face_uv
        return np.asarray(self.uv, np.float64)[idx]


def read_mesh(path: str | Path) -> Mesh:
    """Read a ``.ply`` or ``.obj`` mesh; raises InputError naming the file on bad input."""
    path = Path(path)
    ext = path.suffix.lower()
    if ext not in (".ply", ".obj"):
        raise InputError(path, f"unknown mesh format {ext!r} (expected .ply or .obj)")
    try:
        data = path.read_bytes()
    except OSError as e:
        raise InputError(path, f"cannot read: {e.strerror or e}") from e
    if not data.strip():
        raise InputError(path, "empty file")
    mesh = _read_ply(path, data) if ext == ".ply" else _read_obj(path, data)
    _validate(mesh, path)
    return mesh


def write_mesh(path: str | Path, mesh: Mesh, binary: bool = True) -> None:
    """Write ``mesh`` as ``.ply`` (binary little endian or ASCII) or ``.obj``.

    PLY: double x,y,z; uchar red,green,blue; float s,t for per-vertex uv, or a face
    ``list uchar float texcoord`` (MeshLab's layout) for per-corner uv. A texture is written
    beside as ``<stem>.png`` (PLY: ``comment TextureFile``; OBJ: ``<stem>.mtl`` + ``map_Kd``).
    """
    path = Path(path)
    mesh = dataclasses.replace(mesh)  # _validate normalises dtypes on a copy, not the caller's
    ext = path.suffix.lower()
    if ext not in (".ply", ".obj"):
        raise InputError(path, f"unknown mesh format {ext!r} (expected .ply or .obj)")
    _validate(mesh, path)
    texname = None
    if mesh.texture is not None:
        texname = path.stem + ".png"
        write_image(path.with_name(texname), mesh.texture, bits=8)
    if ext == ".ply":
        data = _ply_bytes(mesh, binary, texname)
        with atomic_path(path) as tmp:
            tmp.write_bytes(data)
    else:
        mtlname = None
        if texname is not None:
            mtlname = path.stem + ".mtl"
            write_text(path.with_name(mtlname), f"newmtl material_0\nKd 1 1 1\nmap_Kd {texname}\n")
        with atomic_path(path) as tmp:
            tmp.write_text(_obj_text(mesh, mtlname), encoding="utf-8")


# ----------------------------------------------------------------------------- checks


def _validate(mesh: Mesh, path: Path) -> None:
    """Normalise dtypes in place and reject empty meshes, non-finite values, bad indices."""
    v = np.asarray(mesh.vertices, dtype=np.float64)
    f = np.asarray(mesh.faces)
    if v.ndim != 2 or v.shape[1] != 3 or len(v) == 0:
        raise InputError(path, f"no vertices (vertex array has shape {v.shape})")
    if f.ndim != 2 or f.shape[1] != 3 or len(f) == 0:
        raise InputError(path, f"no triangles (face array has shape {f.shape})")
    bad = ~np.isfinite(v).all(axis=1)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise InputError(path, f"non-finite coordinate {v[i].tolist()} ({bad.sum()} such vertices)", f"vertex {i}")
    _check_index(path, f, len(v), "face", "vertex")
    mesh.vertices, mesh.faces = v, f.astype(np.int32)
    if mesh.colors is not None:
        c = np.asarray(mesh.colors, dtype=np.float32)
        if c.shape != (len(v), 3) or not np.isfinite(c).all():
            raise InputError(path, f"colours must be finite with shape {(len(v), 3)}, got {c.shape}")
        mesh.colors = c
    if mesh.uv is not None:
        uv = np.asarray(mesh.uv, dtype=np.float64)
        if uv.ndim != 2 or uv.shape[1] != 2 or not np.isfinite(uv).all():
            raise InputError(path, f"texture coordinates must be finite (T,2), got shape {uv.shape}")
        if mesh.face_uv is None:
            if len(uv) != len(v):
                raise InputError(path, f"per-vertex uv has {len(uv)} rows for {len(v)} vertices")
        else:
            fuv = np.asarray(mesh.face_uv)
            if fuv.shape != f.shape:
                raise InputError(path, f"face_uv shape {fuv.shape} differs from faces {f.shape}")
            _check_index(path, fuv, len(uv), "face", "texture coordinate")
            mesh.face_uv = fuv.astype(np.int32)
        mesh.uv = uv
    elif mesh.face_uv is not None:
        raise InputError(path, "face_uv given without uv")
    if mesh.normals is not None:
        nrm = np.asarray(mesh.normals, dtype=np.float32)
        if nrm.shape != (len(v), 3) or not np.isfinite(nrm).all():
            raise InputError(path, f"normals must be finite with shape {(len(v), 3)}, got {nrm.shape}")
        mesh.normals = nrm
    if mesh.vertex_data:
        data = {}
        for name, values in mesh.vertex_data.items():
            a = np.asarray(values, dtype=np.float32)
            if not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", name) or a.shape != (len(v),):
                raise InputError(path, f"vertex data {name!r}: need an identifier and shape {(len(v),)}, got {a.shape}")
            data[name] = a
        mesh.vertex_data = data


def _check_index(path: Path, idx: np.ndarray, n: int, row: str, what: str) -> None:
    bad = (idx < 0) | (idx >= n)
    if bad.any():
        i = int(np.flatnonzero(bad.any(axis=1))[0])
        raise InputError(path, f"{what} index out of range 0..{n - 1}: {idx[i].tolist()}", f"{row} {i}")


def _fan(counts: np.ndarray, path: Path) -> np.ndarray:
    """Fan triangulation (0, j, j+1) of polygons with ``counts`` corners stored back to back:
    (T,3) positions into the flat corner array."""
    counts = np.asarray(counts, dtype=np.int64)
    if (counts < 3).any():
        i = int(np.flatnonzero(counts < 3)[0])
        raise InputError(path, f"polygon with {counts[i]} corners (need at least 3)", f"face {i}")
    start = np.concatenate([[0], np.cumsum(counts)[:-1]])
    ntri = counts - 2
    poly = np.repeat(np.arange(len(counts)), ntri)
    j = np.arange(len(poly)) - np.repeat(np.cumsum(ntri) - ntri, ntri) + 1
    s = start[poly]
    return np.stack([s, s + j, s + j + 1], axis=1)


# ----------------------------------------------------------------------------- PLY

_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}
_COLOR_NAMES = [("red", "green", "blue"), ("diffuse_red", "diffuse_green", "diffuse_blue"), ("r", "g", "b")]
_UV_NAMES = [("s", "t"), ("u", "v"), ("texture_u", "texture_v"), ("texture_s", "texture_t")]


def _parse_ply_header(path: Path, data: bytes):
    end = re.search(rb"end_header[ \t]*\r?\n", data)
    if not data.startswith(b"ply") or end is None:
        raise InputError(path, "not a PLY file (missing 'ply' magic or 'end_header')")
    fmt, elements, comments = None, [], []
    for n, raw in enumerate(data[: end.start()].decode("latin-1").splitlines()[1:], start=2):
        tok = raw.split()
        if not tok or tok[0] in ("obj_info",):
            continue
        try:
            if tok[0] == "format":
                fmt = tok[1]
            elif tok[0] == "comment":
                comments.append(raw.strip()[len("comment"):].strip())
            elif tok[0] == "element":
                count = int(tok[2])
                if count < 0:
                    raise ValueError(f"element {tok[1]!r} has count {count}")
                elements.append({"name": tok[1], "count": count, "props": []})
            elif tok[0] == "property":
                if tok[1] == "list":
                    elements[-1]["props"].append((tok[4], _PLY_TYPES[tok[2]], _PLY_TYPES[tok[3]]))
                else:
                    elements[-1]["props"].append((tok[2], None, _PLY_TYPES[tok[1]]))
            else:
                raise ValueError(f"unknown keyword {tok[0]!r}")
        except (IndexError, KeyError, ValueError) as e:
            raise InputError(path, f"bad PLY header line {raw.strip()!r} ({e})", f"line {n}") from e
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise InputError(path, f"unknown PLY format {fmt!r}")
    return fmt, elements, comments, end.end()


def _read_ply(path: Path, data: bytes) -> Mesh:
    fmt, elements, comments, offset = _parse_ply_header(path, data)
    if fmt == "ascii":
        tables = _ply_ascii_elements(path, data[offset:], elements)
    else:
        endian = "<" if fmt == "binary_little_endian" else ">"
        tables = _ply_binary_elements(path, data, offset, elements, endian)
    if "vertex" not in tables:
        raise InputError(path, "no 'vertex' element")
    vert = tables["vertex"]
    for k in "xyz":
        if k not in vert:
            raise InputError(path, f"vertex element lacks property {k!r}")
    vertices = np.stack([np.asarray(vert[k], np.float64) for k in "xyz"], axis=1)
    colors = uv = face_uv = None
    used = {"x", "y", "z"}
    for names in _COLOR_NAMES:
        if all(k in vert for k in names):
            c = np.stack([np.asarray(vert[k]) for k in names], axis=1)
            colors = (c / 255.0 if np.issubdtype(c.dtype, np.integer) else c).astype(np.float32)
            used.update(names)
            break
    for names in _UV_NAMES:
        if all(k in vert for k in names):
            uv = np.stack([np.asarray(vert[k], np.float64) for k in names], axis=1)
            used.update(names)
            break
    normals = None
    if all(k in vert for k in ("nx", "ny", "nz")):
        normals = np.stack([np.asarray(vert[k], np.float32) for k in ("nx", "ny", "nz")], axis=1)
        used.update(("nx", "ny", "nz"))
    extra = {k: np.asarray(a, np.float32) for k, a in vert.items() if k not in used and not isinstance(a, tuple)}
    face = tables.get("face", {})
    key = "vertex_indices" if "vertex_indices" in face else "vertex_index"
    if key not in face:
        raise InputError(path, "no faces ('face' element with 'vertex_indices')")
    flat, counts = face[key]
    tri = _fan(counts, path)
    faces = np.asarray(flat, np.int64)[tri]
    if "texcoord" in face and uv is None:
        tflat, tcounts = face["texcoord"]
        if not np.array_equal(np.asarray(tcounts), 2 * np.asarray(counts)):
            raise InputError(path, "face texcoord lists do not have 2 values per corner")
        uv = np.asarray(tflat, np.float64).reshape(-1, 2)
        face_uv = tri
    texture = texture_path = None
    for c in comments:
        if c.lower().startswith("texturefile"):
            texture_path = path.parent / c.split(None, 1)[1]
            texture = _load_texture(path, texture_path)
            break
    return Mesh(vertices, faces, colors, uv, face_uv, texture, texture_path, normals, extra or None)


def _row_dtype(props, counts, endian) -> np.dtype:
    fields = []
    for (name, ctype, vtype), k in zip(props, counts):
        if ctype is None:
            fields.append((name, endian + vtype))
        else:
            fields.append((name + "#n", endian + ctype))
            fields.append((name, endian + vtype, (k,)))
    return np.dtype(fields)


def _ply_binary_elements(path, data, offset, elements, endian):
    """Decode binary elements: a structured dtype per element when all list lengths agree
    (the common case: all triangles), else a row-by-row walk."""
    out = {}
    for el in elements:
        props, n = el["props"], el["count"]
        lists = [p for p in props if p[1] is not None]
        min_row = sum(np.dtype(v if c is None else c).itemsize for _, c, v in props)
        if n * min_row > len(data) - offset:
            raise InputError(path, f"element {el['name']!r} declares {n} rows, at least {n * min_row} bytes, "
                                   f"but the file has {len(data) - offset} bytes left at byte {offset} (truncated or corrupt)")
        if lists and n:
            counts = []
            pos = offset
            for name, ctype, vtype in props:  # lengths from the first row
                if ctype is None:
                    pos += np.dtype(vtype).itemsize
                else:
                    if pos + np.dtype(ctype).itemsize > len(data):
                        raise InputError(path, f"truncated in element {el['name']!r} (file ends at byte {len(data)})")
                    k = int(np.frombuffer(data, endian + ctype, 1, pos)[0])
                    pos += np.dtype(ctype).itemsize
                    _check_list_length(path, el["name"], name, k, k * np.dtype(vtype).itemsize, len(data) - pos)
                    counts.append(k)
                    pos += k * np.dtype(vtype).itemsize
            it = iter(counts)
            ks = [next(it) if p[1] is not None else 0 for p in props]
        else:
            ks = [0] * len(props)
        dt = _row_dtype(props, ks, endian)
        need = dt.itemsize * n
        if offset + need > len(data) and not lists:
            raise InputError(path, f"truncated: element {el['name']!r} needs {need} bytes at byte {offset}, file has {len(data) - offset}")
        rows = None
        if offset + need <= len(data):
            rows = np.frombuffer(data, dt, n, offset)
            if any((rows[p[0] + "#n"] != k).any() for p, k in zip(props, ks) if p[1] is not None):
                rows = None
        if rows is not None:
            table = {}
            for p, k in zip(props, ks):
                if p[1] is None:
                    table[p[0]] = rows[p[0]]
                else:
                    table[p[0]] = (rows[p[0]].reshape(-1), np.full(n, k))
            offset += need
        else:
            table, offset = _ply_binary_walk(path, data, offset, el, endian)
        out[el["name"]] = table
    return out


def _check_list_length(path: Path, element: str, prop: str, k: int, nbytes: int, left: int) -> None:
    """A binary list length must be non-negative and its values must fit in the file."""
    if k < 0 or nbytes > left:
        why = "negative" if k < 0 else f"truncated or corrupt: needs {nbytes} bytes, the file has {left} left"
        raise InputError(path, f"list length {k} of property {prop!r} in element {element!r} ({why})")


def _ply_binary_walk(path, data, offset, el, endian):
    """Row-by-row decode of an element with lists of varying length."""
    cols = {p[0]: [] for p in el["props"]}
    cnts = {p[0]: [] for p in el["props"] if p[1] is not None}
    try:
        for _ in range(el["count"]):
            for name, ctype, vtype in el["props"]:
                if ctype is None:
                    cols[name].append(np.frombuffer(data, endian + vtype, 1, offset))
                    offset += np.dtype(vtype).itemsize
                else:
                    k = int(np.frombuffer(data, endian + ctype, 1, offset)[0])
                    offset += np.dtype(ctype).itemsize
                    _check_list_length(path, el["name"], name, k, k * np.dtype(vtype).itemsize, len(data) - offset)
                    cols[name].append(np.frombuffer(data, endian + vtype, k, offset))
                    cnts[name].append(k)
                    offset += k * np.dtype(vtype).itemsize
    except ValueError as e:
        raise InputError(path, f"truncated in element {el['name']!r} (file ends at byte {len(data)})") from e
    table = {}
    for name, ctype, _ in el["props"]:
        arr = np.concatenate(cols[name]) if cols[name] else np.zeros(0)
        table[name] = arr if ctype is None else (arr, np.array(cnts[name], np.int64))
    return table, offset


def _ply_ascii_elements(path, body: bytes, elements):
    """Decode ASCII elements: one np.loadtxt table per element when every row has the
    same layout (all list lengths equal), else a line-by-line parse."""
    lines = [ln for ln in body.decode("latin-1").splitlines() if ln.strip()]
    out, row = {}, 0
    for el in elements:
        n, props = el["count"], el["props"]
        chunk = lines[row : row + n]
        if len(chunk) < n:
            raise InputError(path, f"truncated: element {el['name']!r} has {len(chunk)} of {n} lines")
        try:
            out[el["name"]] = _ply_ascii_table(chunk, props) if n else {p[0]: np.zeros(0) for p in props}
        except ValueError as e:
            raise InputError(path, f"bad values in element {el['name']!r}: {e}", f"lines after header {row + 1}..{row + n}") from e
        row += n
    return out


def _ply_ascii_table(chunk, props):
    first, ks, i = chunk[0].split(), [], 0
    for _, ctype, _ in props:  # list lengths from the first row
        k = 0 if ctype is None else _as_int(first[i])
        ks.append(k)
        i += 1 if ctype is None else 1 + k
    has_lists = any(p[1] is not None for p in props)
    try:
        vals = np.loadtxt(chunk, dtype=np.float64, ndmin=2, comments=None)
    except ValueError:
        if not has_lists:
            raise
        vals = None  # ragged rows: lists of different lengths
    if vals is not None and vals.shape[1] != i:
        if not has_lists:
            raise ValueError(f"expected {len(props)} values per line, got {vals.shape[1]}")
        vals = None
    table, col = {}, 0
    for (name, ctype, vtype), k in zip(props, ks):
        if vals is None:
            break
        if ctype is None:
            table[name] = vals[:, col]
            col += 1
        elif (vals[:, col] != k).any():
            vals = None
        else:
            table[name] = (vals[:, col + 1 : col + 1 + k].reshape(-1), np.full(len(vals), k))
            col += 1 + k
    if vals is None:
        return _ply_ascii_lists(chunk, props)
    for name, ctype, vtype in props:
        if vtype[0] in "iu":
            v = table[name] if ctype is None else table[name][0]
            table[name] = _integral(v, name) if ctype is None else (_integral(v, name), table[name][1])
    return table


def _as_int(token: str) -> int:
    """An ASCII PLY integer (list length or index); '1.7' is an error, not 1."""
    try:
        return int(token)
    except ValueError:
        raise ValueError(f"value {token!r} is not an integer") from None


def _integral(values: np.ndarray, prop: str) -> np.ndarray:
    """Values of an integer property read as float64, as int64; non-integers are an error."""
    frac = values != np.round(values)
    if frac.any():
        raise ValueError(f"property {prop!r}: value {values[np.flatnonzero(frac)[0]]!r} is not an integer")
    return values.astype(np.int64)


def _ply_ascii_lists(chunk, props):
    cols = {p[0]: [] for p in props}
    cnts = {p[0]: [] for p in props if p[1] is not None}
    for line in chunk:
        tok, i = line.split(), 0
        for name, ctype, vtype in props:
            if ctype is None:
                cols[name].append(float(tok[i]))
                i += 1
            else:
                k = _as_int(tok[i])
                if i + 1 + k > len(tok):
                    raise ValueError(f"line {line!r} is shorter than its list length {k}")
                cols[name].extend(float(t) for t in tok[i + 1 : i + 1 + k])
                cnts[name].append(k)
                i += 1 + k
        if i != len(tok):
            raise ValueError(f"line {line!r} has {len(tok) - i} values more than the header declares")
    table = {}
    for name, ctype, vtype in props:
        arr = np.array(cols[name], np.float64)
        if vtype[0] in "iu":
            arr = _integral(arr, name)
        table[name] = arr if ctype is None else (arr, np.array(cnts[name], np.int64))
    return table


def _ply_bytes(mesh: Mesh, binary: bool, texname: str | None) -> bytes:
    n, m = len(mesh.vertices), len(mesh.faces)
    vfields = [("x", "<f8"), ("y", "<f8"), ("z", "<f8")]
    if mesh.colors is not None:
        vfields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    per_vertex_uv = mesh.uv is not None and mesh.face_uv is None
    if per_vertex_uv:
        vfields += [("s", "<f4"), ("t", "<f4")]
    if mesh.normals is not None:
        vfields += [("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4")]
    extra = mesh.vertex_data or {}
    vfields += [(name, "<f4") for name in extra]
    ffields = [("n", "u1"), ("vertex_indices", "<i4", (3,))]
    if mesh.uv is not None and not per_vertex_uv:
        ffields += [("nt", "u1"), ("texcoord", "<f4", (6,))]
    vert = np.zeros(n, vfields)
    for i, k in enumerate("xyz"):
        vert[k] = mesh.vertices[:, i]
    if mesh.colors is not None:
        c = np.clip(np.round(mesh.colors * 255.0), 0, 255).astype(np.uint8)
        vert["red"], vert["green"], vert["blue"] = c.T
    if per_vertex_uv:
        vert["s"], vert["t"] = mesh.uv.T
    if mesh.normals is not None:
        vert["nx"], vert["ny"], vert["nz"] = mesh.normals.T
    for name, values in extra.items():
        vert[name] = values
    face = np.zeros(m, ffields)
    face["n"], face["vertex_indices"] = 3, mesh.faces
    if "texcoord" in face.dtype.names:
        face["nt"], face["texcoord"] = 6, mesh.corner_uv().reshape(m, 6)
    names = {"<f8": "double", "u1": "uchar", "<f4": "float"}
    head = ["ply", f"format {'binary_little_endian' if binary else 'ascii'} 1.0", "comment written by facepipe"]
    if texname:
        head.append(f"comment TextureFile {texname}")
    head.append(f"element vertex {n}")
    head += [f"property {names[t]} {k}" for k, t in vfields]
    head += [f"element face {m}", "property list uchar int vertex_indices"]
    if "texcoord" in face.dtype.names:
        head.append("property list uchar float texcoord")
    head.append("end_header\n")
    header = "\n".join(head).encode("ascii")
    if binary:
        return header + vert.tobytes() + face.tobytes()
    buf = io.StringIO()
    vfmt = [{"<f8": "%.17g", "u1": "%d", "<f4": "%.9g"}[t] for _, t in vfields]
    vcols = [vert[k].astype(np.float64) for k, _ in vfields]
    np.savetxt(buf, np.stack(vcols, axis=1), fmt=vfmt)
    fcols = np.concatenate([np.full((m, 1), 3), mesh.faces], axis=1)
    if "texcoord" in face.dtype.names:
        fcols = np.concatenate([fcols, np.full((m, 1), 6), face["texcoord"].astype(np.float64)], axis=1)
        np.savetxt(buf, fcols, fmt=["%d"] * 5 + ["%.9g"] * 6)
    else:
        np.savetxt(buf, fcols, fmt="%d")
    return header + buf.getvalue().encode("ascii")


# ----------------------------------------------------------------------------- OBJ


def _read_obj(path: Path, data: bytes) -> Mesh:
    verts, vts, fv, ft, counts = [], [], [], [], []
    mtllibs, usemtl = [], []
    for n, line in enumerate(data.decode("utf-8", "replace").splitlines(), start=1):
        tok = line.split()
        if not tok:
            continue
        key = tok[0]
        try:
            if key == "v":
                verts.append([float(t) for t in tok[1:7]])
            elif key == "vt":
                vts.append([float(tok[1]), float(tok[2]) if len(tok) > 2 else 0.0])
            elif key == "f":
                corners = tok[1:]
                if len(corners) < 3:
                    raise ValueError(f"face with {len(corners)} corners (need at least 3)")
                for c in corners:
                    parts = c.split("/")
                    vi = int(parts[0])
                    fv.append(vi - 1 if vi > 0 else len(verts) + vi if vi < 0 else _zero_index())
                    if len(parts) > 1 and parts[1]:
                        ti = int(parts[1])
                        ft.append(ti - 1 if ti > 0 else len(vts) + ti if ti < 0 else _zero_index())
                counts.append(len(corners))
                if len(ft) not in (0, len(fv)):
                    raise ValueError("face mixes corners with and without texture coordinates")
            elif key == "mtllib":
                mtllibs.append(line.split(None, 1)[1].strip())
            elif key == "usemtl":
                usemtl.append(tok[1])
        except (ValueError, IndexError) as e:
            raise InputError(path, f"bad {key!r} statement {line.strip()!r}: {e}", f"line {n}") from e
    if not verts:
        raise InputError(path, "no vertices ('v' lines)")
    lens = {len(v) for v in verts}
    if not lens <= {3, 4, 6} or len(lens) != 1:
        raise InputError(path, f"vertex lines must all have 3 (x y z), 4 (x y z w) or 6 (x y z r g b) values, found {sorted(lens)}")
    v = np.array(verts, np.float64)
    colors = v[:, 3:6].astype(np.float32) if v.shape[1] == 6 else None
    if not counts:
        raise InputError(path, "no faces ('f' lines)")
    tri = _fan(np.array(counts), path)
    faces = np.array(fv, np.int64)[tri]
    uv = face_uv = None
    if ft:
        uv, face_uv = np.array(vts, np.float64).reshape(-1, 2), np.array(ft, np.int64)[tri]
    texture = texture_path = None
    if mtllibs:
        texture_path = _obj_texture_path(path, mtllibs, usemtl)
        if texture_path is not None:
            texture = _load_texture(path, texture_path)
    return Mesh(v[:, :3], faces, colors, uv, face_uv, texture, texture_path)


def _zero_index() -> int:
    raise ValueError("index 0 (OBJ indices start at 1)")


def _obj_texture_path(path: Path, mtllibs: list[str], usemtl: list[str]) -> Path | None:
    """The diffuse texture (map_Kd) of the material(s) the faces use, resolved beside the .mtl."""
    maps: dict[str, Path] = {}
    for lib in mtllibs:
        mtl = path.parent / lib
        try:
            text = mtl.read_text(encoding="utf-8", errors="replace")
        except OSError as e:
            raise InputError(path, f"cannot read material library {str(mtl)!r}: {e.strerror or e}", "mtllib") from e
        name = None
        for line in text.splitlines():
            tok = line.split()
            if tok and tok[0] == "newmtl":
                name = tok[1] if len(tok) > 1 else ""
            elif tok and tok[0] == "map_Kd" and len(tok) > 1:
                maps[name] = mtl.parent / tok[-1]
    used = {maps[m] for m in (usemtl or list(maps)) if m in maps}
    if len(used) > 1:
        raise InputError(path, f"faces use {len(used)} different textures {sorted(map(str, used))}; one texture per mesh is supported")
    return used.pop() if used else None


def _load_texture(path: Path, texture_path: Path) -> np.ndarray:
    if not texture_path.is_file():
        raise InputError(path, f"texture image {str(texture_path)!r} does not exist", "texture")
    return read_image(texture_path)


def _obj_text(mesh: Mesh, mtlname: str | None) -> str:
    buf = io.StringIO()
    buf.write("# written by facepipe\n")
    if mtlname:
        buf.write(f"mtllib {mtlname}\n")
    if mesh.colors is not None:
        np.savetxt(buf, np.concatenate([mesh.vertices, mesh.colors], axis=1), fmt="v %.17g %.17g %.17g %.6g %.6g %.6g")
    else:
        np.savetxt(buf, mesh.vertices, fmt="v %.17g %.17g %.17g")
    f = mesh.faces + 1
    if mesh.uv is not None:
        np.savetxt(buf, mesh.uv, fmt="vt %.17g %.17g")
        if mtlname:
            buf.write("usemtl material_0\n")
        t = (mesh.faces if mesh.face_uv is None else mesh.face_uv) + 1
        np.savetxt(buf, np.stack([f, t], axis=2).reshape(-1, 6), fmt="f %d/%d %d/%d %d/%d")
    else:
        if mtlname:
            buf.write("usemtl material_0\n")
        np.savetxt(buf, f, fmt="f %d %d %d")
    return buf.getvalue()

