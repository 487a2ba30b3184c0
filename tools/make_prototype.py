"""Remake ``data/prototype/`` (the default registration prototype) from the vendored ICT model.

Usage: ``python tools/make_prototype.py [OUT_DIR]`` (default ``data/prototype``).
Deterministic: the same model gives the same geometry (see ``facepipe.synth.prototype``).
Writes ``prototype.ply`` (mesh, mm, ICT axes: y up, face towards +z), ``prototype.npz``
(vertices, faces, landmarks68, ict_vertex, ict_tri, ict_bary, kind) and ``prototype.pp``
(the 13 canonical landmarks, MeshLab format).
"""

import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from facepipe.io import CANONICAL_13, Mesh, write_landmarks, write_mesh  # noqa: E402
from facepipe.io.ict import load_ict  # noqa: E402
from facepipe.synth.npz import save_npz  # noqa: E402
from facepipe.synth.prototype import make_prototype  # noqa: E402


def main(out: Path) -> None:
    model = load_ict(ROOT / "data" / "ict-face" / "ict_face_lite.npz")
    p = make_prototype(model)
    out.mkdir(parents=True, exist_ok=True)
    write_mesh(out / "prototype.ply", Mesh(p.vertices, p.faces), binary=True)
    save_npz(out / "prototype.npz", vertices=p.vertices, faces=p.faces, landmarks68=p.landmarks68,
             ict_vertex=p.ict_vertex, ict_tri=p.ict_tri, ict_bary=p.ict_bary, kind=p.kind)
    write_landmarks(out / "prototype.pp", {n: p.vertices[p.landmarks68[int(n)]] for n in CANONICAL_13},
                    mesh_name="prototype.ply")
    print(f"{out}: {len(p.vertices)} vertices, {len(p.faces)} triangles")


if __name__ == "__main__":
    main(Path(sys.argv[1]) if len(sys.argv) > 1 else ROOT / "data" / "prototype")
