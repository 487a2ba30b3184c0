"""PLY/OBJ reading and writing: real scans against libigl, our PLY in pymeshlab, round trips, bad input."""

from __future__ import annotations

import igl
import numpy as np
import pymeshlab
import pytest

from facepipe import DATA_DIR
from facepipe.errors import InputError
from facepipe.io import Mesh, read_image, read_mesh, write_mesh
from tests.helpers import expect_input_error

JAMES = DATA_DIR / "scans/james/james.obj"
DEMOFACE = DATA_DIR / "scans/meshmonk-demoface/DemoFace_10K.obj"


def _meshlab(path):
    """(vertices, faces, vertex colours RGBA) as MeshLab loads them."""
    ms = pymeshlab.MeshSet()
    ms.load_new_mesh(str(path))
    mesh = ms.current_mesh()
    return mesh.vertex_matrix(), mesh.face_matrix(), mesh.vertex_color_matrix()


def _random_mesh(rng, n=50, colors=True, uv="vertex"):
    """Random vertices joined by a triangle strip (every vertex used, no degenerate faces)."""
    v = rng.normal(size=(n, 3)) * 100.0
    f = (np.arange(n - 2)[:, None] + np.arange(3)).astype(np.int32)
    m = len(f)
    mesh = Mesh(v, f)
    if colors:
        mesh.colors = (rng.integers(0, 256, size=(n, 3)) / 255.0).astype(np.float32)
    if uv == "vertex":
        mesh.uv = rng.random((n, 2))
    elif uv == "corner":
        mesh.uv = rng.random((2 * n, 2))
        mesh.face_uv = rng.integers(0, 2 * n, size=(m, 3)).astype(np.int32)
    return mesh


def test_james_obj_matches_libigl_and_has_texture():
    mesh = read_mesh(JAMES)
    v, tc, _, f, ftc, _ = igl.readOBJ(str(JAMES))
    assert mesh.vertices.shape == (6393, 3) and mesh.faces.shape == (12228, 3)
    assert mesh.vertices.dtype == np.float64 and mesh.faces.dtype == np.int32
    np.testing.assert_array_equal(mesh.vertices, v)
    np.testing.assert_array_equal(mesh.faces, f)
    np.testing.assert_array_equal(mesh.uv, tc)
    np.testing.assert_array_equal(mesh.face_uv, ftc)
    assert mesh.uv.shape == (6680, 2) and (mesh.uv >= 0).all() and (mesh.uv <= 1).all()
    assert mesh.texture_path.name == "james.jpg"
    assert mesh.texture.shape == read_image(mesh.texture_path).shape == (1600, 2400, 3)


def test_demoface_obj_matches_libigl():
    mesh = read_mesh(DEMOFACE)
    v, _, _, f, _, _ = igl.readOBJ(str(DEMOFACE))
    assert mesh.vertices.shape == (10000, 3) and mesh.faces.shape == (18324, 3)
    np.testing.assert_array_equal(mesh.vertices, v)
    np.testing.assert_array_equal(mesh.faces, f)
    assert mesh.uv is None and mesh.texture is None


@pytest.mark.parametrize("binary", [True, False])
@pytest.mark.parametrize("uv", ["vertex", "corner"])
def test_ply_round_trip(tmp_path, binary, uv):
    rng = np.random.default_rng(1)
    mesh = _random_mesh(rng, uv=uv)
    write_mesh(tmp_path / "m.ply", mesh, binary=binary)
    back = read_mesh(tmp_path / "m.ply")
    np.testing.assert_array_equal(back.vertices, mesh.vertices)  # doubles (ASCII: 17 digits)
    np.testing.assert_array_equal(back.faces, mesh.faces)
    np.testing.assert_array_equal(back.colors, mesh.colors)  # colours are k/255: exact in uchar
    # uv are stored as float32: relative error 2^-24 on values in [0, 1]
    np.testing.assert_allclose(back.corner_uv(), mesh.corner_uv(), atol=1e-7)


def test_ply_written_is_read_by_meshlab(tmp_path):
    mesh = _random_mesh(np.random.default_rng(2), uv=None)
    write_mesh(tmp_path / "m.ply", mesh)
    v, f, c = _meshlab(tmp_path / "m.ply")
    np.testing.assert_allclose(v, mesh.vertices, rtol=1e-12)
    np.testing.assert_array_equal(f, mesh.faces)
    np.testing.assert_allclose(c[:, :3], mesh.colors, atol=1e-6)


@pytest.mark.parametrize("ext", [".obj", ".ply"])
def test_round_trip_with_texture(tmp_path, ext):
    rng = np.random.default_rng(3)
    mesh = _random_mesh(rng, colors=False, uv="corner")
    mesh.texture = (rng.integers(0, 256, size=(16, 24, 3)) / 255.0).astype(np.float32)
    write_mesh(tmp_path / f"tex{ext}", mesh)
    assert (tmp_path / "tex.png").is_file() and (tmp_path / "tex.mtl").is_file() == (ext == ".obj")
    back = read_mesh(tmp_path / f"tex{ext}")
    np.testing.assert_array_equal(back.vertices, mesh.vertices)
    np.testing.assert_array_equal(back.faces, mesh.faces)
    # OBJ: 17 significant digits; PLY: float32 texcoord
    np.testing.assert_allclose(back.corner_uv(), mesh.corner_uv(), rtol=0, atol=0 if ext == ".obj" else 1e-7)
    ms = pymeshlab.MeshSet()  # MeshLab finds the texture and the per-corner uv too
    ms.load_new_mesh(str(tmp_path / f"tex{ext}"))
    assert ms.current_mesh().texture_number() == 1
    np.testing.assert_allclose(ms.current_mesh().wedge_tex_coord_matrix().reshape(-1, 3, 2), mesh.corner_uv(), atol=1e-7)
    np.testing.assert_array_equal(back.texture, mesh.texture)  # k/255 survives 8-bit PNG
    assert back.texture_path == tmp_path / "tex.png"
    assert not list(tmp_path.glob(".tmp-*"))


def test_obj_vertex_colors_and_index_forms(tmp_path):
    p = tmp_path / "forms.obj"
    p.write_text(
        "v 0 0 0 1 0 0\nv 1 0 0 0 1 0\nv 1 1 0 0 0 1\nv 0 1 0 1 1 1\n"
        "vt 0 0\nvt 1 0\nvt 1 1\nvt 0 1\nvn 0 0 1\n"
        "f 1/1/1 2/2/1 3/3/1 4/4/1\n"  # quad, v/vt/vn
        "f -4/-4 -2/-2 -1/-1\n"  # negative indices, v/vt
    )
    m = read_mesh(p)
    np.testing.assert_array_equal(m.faces, [[0, 1, 2], [0, 2, 3], [0, 2, 3]])
    np.testing.assert_array_equal(m.face_uv, m.faces)
    np.testing.assert_array_equal(m.colors[3], [1, 1, 1])
    p.write_text("v 0 0 0\nv 1 0 0\nv 1 1 0\nf 1//1 2//1 3//1\n")  # v//vn: no uv
    assert read_mesh(p).uv is None


def test_ply_polygons_big_endian_and_extra_properties(tmp_path):
    """Big endian, an extra vertex property and element, and mixed tri/quad/pentagon faces
    (the row-by-row path); fans (0,j,j+1)."""
    v = np.zeros(5, [("x", ">f4"), ("y", ">f4"), ("z", ">f4"), ("quality", ">f8")])
    v["x"] = np.arange(5)
    v["y"] = np.arange(5) ** 2
    faces = [[0, 1, 2], [0, 1, 2, 3], [0, 1, 2, 3, 4]]
    body = v.tobytes() + b"".join(np.uint8(len(f)).tobytes() + np.array(f, ">i4").tobytes() for f in faces)
    body += np.array([7, 8], ">i2").tobytes()
    head = ("ply\nformat binary_big_endian 1.0\nelement vertex 5\nproperty float x\nproperty float y\n"
            "property float z\nproperty double quality\nelement face 3\nproperty list uchar int vertex_indices\n"
            "element edge 1\nproperty short a\nproperty short b\nend_header\n")
    (tmp_path / "be.ply").write_bytes(head.encode() + body)
    m = read_mesh(tmp_path / "be.ply")
    np.testing.assert_array_equal(m.vertices[:, 1], np.arange(5) ** 2)
    np.testing.assert_array_equal(m.faces, [[0, 1, 2], [0, 1, 2], [0, 2, 3], [0, 1, 2], [0, 2, 3], [0, 3, 4]])


def test_ascii_ply_polygons(tmp_path):
    head = ("ply\nformat ascii 1.0\nelement vertex 4\nproperty float x\nproperty float y\nproperty float z\n"
            "element face {}\nproperty list uchar int vertex_index\nend_header\n0 0 0\n1 0 0\n1 1 0\n0 1 0\n")
    p = tmp_path / "q.ply"
    p.write_text(head.format(1) + "4 0 1 2 3\n")  # uniform rows: the table path
    np.testing.assert_array_equal(read_mesh(p).faces, [[0, 1, 2], [0, 2, 3]])
    p.write_text(head.format(2) + "3 3 2 1\n4 0 1 2 3\n")  # ragged rows: the line-by-line path
    np.testing.assert_array_equal(read_mesh(p).faces, [[3, 2, 1], [0, 1, 2], [0, 2, 3]])
    p.write_text(head.format(2) + "3 3 2 1\n4 0 1 2 3 9\n")
    _expect(p, "values more than the header declares")


def _expect(path, *words):
    return expect_input_error(read_mesh, path, *words)


def test_bad_meshes(tmp_path):
    for name in ("empty.ply", "empty.obj"):
        (tmp_path / name).write_bytes(b"")
        _expect(tmp_path / name, "empty file")

    good = tmp_path / "good.ply"
    write_mesh(good, _random_mesh(np.random.default_rng(4)))
    data = good.read_bytes()
    (tmp_path / "trunc.ply").write_bytes(data[: len(data) - 7])
    _expect(tmp_path / "trunc.ply", "truncated", "face")
    (tmp_path / "trunc_v.ply").write_bytes(data[: data.index(b"end_header") + 200])
    _expect(tmp_path / "trunc_v.ply", "truncated", "vertex")

    head = ("ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\n"
            "element face 1\nproperty list uchar int vertex_indices\nend_header\n")
    (tmp_path / "nan.ply").write_text(head + "0 0 0\n1 nan 0\n0 1 0\n3 0 1 2\n")
    _expect(tmp_path / "nan.ply", "non-finite", "vertex 1")
    (tmp_path / "range.ply").write_text(head + "0 0 0\n1 0 0\n0 1 0\n3 0 1 3\n")
    _expect(tmp_path / "range.ply", "out of range", "face 0")

    (tmp_path / "range.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 4\n")
    _expect(tmp_path / "range.obj", "out of range", "face 0")
    (tmp_path / "badf.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 x\n")
    _expect(tmp_path / "badf.obj", "line 4", "'f'")
    (tmp_path / "short.obj").write_text("v 0 0 0\nv 1 0 0\nf 1 2\n")
    _expect(tmp_path / "short.obj", "line 3", "at least 3")
    (tmp_path / "zero.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 0 1 2\n")
    _expect(tmp_path / "zero.obj", "line 4", "index 0")
    (tmp_path / "notex.obj").write_text("mtllib notex.mtl\nv 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    (tmp_path / "notex.mtl").write_text("newmtl a\nmap_Kd missing.png\n")
    _expect(tmp_path / "notex.obj", "missing.png", "does not exist")


def test_malformed_ply_headers_are_input_errors(tmp_path):
    """Negative element counts, negative or huge list lengths and non-integer ASCII indices
    are clear errors naming the file, not tracebacks or silent truncation."""
    import struct

    def binary(vertex_count="3", face_count="1", list_type="char", list_len=3):
        head = (f"ply\nformat binary_little_endian 1.0\nelement vertex {vertex_count}\nproperty float x\n"
                f"property float y\nproperty float z\nelement face {face_count}\n"
                f"property list {list_type} int vertex_indices\nend_header\n").encode()
        verts = np.zeros((3, 3), "<f4").tobytes()
        fmt = {"char": "<b", "uchar": "<B", "int": "<i", "uint": "<I"}[list_type]
        return head + verts + struct.pack(fmt, list_len) + np.arange(3, dtype="<i4").tobytes()

    cases = {
        "neg_vertices.ply": (binary(vertex_count="-3"), ("element 'vertex'", "count -3")),
        "neg_faces.ply": (binary(face_count="-1"), ("element 'face'", "count -1")),
        "huge_faces.ply": (binary(face_count="4000000000"), ("element 'face'", "4000000000")),
        "neg_list.ply": (binary(list_len=-2), ("list length -2", "face")),
        "huge_list.ply": (binary(list_type="uint", list_len=3_000_000_000), ("list length 3000000000", "face")),
    }
    for name, (data, words) in cases.items():
        (tmp_path / name).write_bytes(data)
        _expect(tmp_path / name, *words)

    head = ("ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\n"
            "element face 1\nproperty list uchar int vertex_indices\nend_header\n0 0 0\n1 0 0\n0 1 0\n")
    (tmp_path / "frac.ply").write_text(head + "3 0 1.7 2\n")
    _expect(tmp_path / "frac.ply", "not an integer", "1.7", "face")
    (tmp_path / "frac_len.ply").write_text(head + "3.5 0 1 2\n")
    _expect(tmp_path / "frac_len.ply", "not an integer", "face")
    (tmp_path / "neg_ascii.ply").write_text(head.replace("element face 1", "element face -1"))
    _expect(tmp_path / "neg_ascii.ply", "count -1")


@pytest.mark.parametrize("binary", [True, False])
def test_ply_normals_and_vertex_data_round_trip(tmp_path, binary):
    """Per-vertex normals and extra scalars (e.g. a registration's confidence) survive a PLY
    round trip and are read by MeshLab; a mesh without them writes the same bytes as before."""
    rng = np.random.default_rng(11)
    mesh = _random_mesh(rng, colors=True, uv="vertex")
    plain = tmp_path / "plain.ply"
    write_mesh(plain, mesh, binary=binary)
    assert b"nx" not in plain.read_bytes()[:400]
    mesh.normals = rng.normal(size=(len(mesh.vertices), 3)).astype(np.float32)
    mesh.vertex_data = {"confidence": rng.random(len(mesh.vertices)).astype(np.float32)}
    p = tmp_path / "extra.ply"
    write_mesh(p, mesh, binary=binary)
    back = read_mesh(p)
    np.testing.assert_array_equal(back.normals, mesh.normals)
    assert set(back.vertex_data) == {"confidence"}
    np.testing.assert_allclose(back.vertex_data["confidence"], mesh.vertex_data["confidence"], rtol=1e-6)
    np.testing.assert_array_equal(back.vertices, mesh.vertices)
    assert read_mesh(plain).normals is None and read_mesh(plain).vertex_data is None
    v, f, _ = _meshlab(p)
    np.testing.assert_allclose(v, mesh.vertices)
    mesh.vertex_data = {"bad name": np.zeros(len(mesh.vertices))}
    with pytest.raises(InputError, match="bad name"):
        write_mesh(tmp_path / "bad.ply", mesh)
