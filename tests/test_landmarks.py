import numpy as np
import pytest

from facepipe.errors import InputError
from facepipe.landmarks import CANONICAL_13, IBUG68_NAMES, MIRROR_PAIRS, check_ibug_names, is_ibug_name, stack


def test_names_and_canonical_set():
    assert len(IBUG68_NAMES) == 68 and IBUG68_NAMES[36] == "right eye outer corner"
    assert len(set(CANONICAL_13)) == 13 and all(is_ibug_name(n) for n in CANONICAL_13)
    assert all(a in CANONICAL_13 and b in CANONICAL_13 for a, b in MIRROR_PAIRS)
    assert not is_ibug_name("p36") and not is_ibug_name("68") and not is_ibug_name("036")


def test_stack_orders_and_names_missing_points():
    lm = {"8": np.array([0, -60.0, 0]), "30": np.array([0, 0, 20.0])}
    assert np.array_equal(stack(lm, ["30", "8"]), [[0, 0, 20], [0, -60, 0]])
    with pytest.raises(InputError) as e:
        stack(lm, ["30", "36", "45"], path="a.pp")
    msg = str(e.value)
    assert msg.startswith("a.pp") and "36 (right eye outer corner)" in msg and "45" in msg and "'30'" not in msg


def test_check_ibug_names():
    check_ibug_names(["0", "67"])
    with pytest.raises(InputError, match="'p36'"):
        check_ibug_names(["36", "p36"], "x.pp")
