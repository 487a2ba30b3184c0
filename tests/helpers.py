"""Assertions and fixtures shared by the tests."""

from __future__ import annotations

import numpy as np
import pytest

from facepipe import DATA_DIR
from facepipe.errors import InputError
from facepipe.io.ict import load_ict

PROTO = np.load(DATA_DIR / "prototype" / "prototype.npz")


def expect_input_error(read, path, *words) -> str:
    """``read(path)`` must raise InputError whose message names ``path`` and holds each of ``words``."""
    with pytest.raises(InputError) as e:
        read(path)
    msg = str(e.value)
    assert str(path) in msg, msg
    for w in words:
        assert w in msg, msg
    return msg


@pytest.fixture(scope="module")
def ict():
    """The ICT-FaceKit lite model (import this fixture into a test module to use it)."""
    return load_ict(DATA_DIR / "ict-face" / "ict_face_lite.npz")


def proto_shape(ict, identity=None, expression=None):
    """Prototype-topology shape (N,3) mm of an ICT face (eye caps: the prototype's, moved rigidly)."""
    v = ict.shape(identity, expression)
    tri, bary = PROTO["ict_tri"], PROTO["ict_bary"].astype(float)
    on = tri >= 0
    x = PROTO["vertices"].copy()
    x[on] = np.einsum("nk,nkd->nd", bary[on], v[ict.faces[tri[on]]])
    return x
