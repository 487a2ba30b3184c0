"""Assertions shared by the tests."""

from __future__ import annotations

import pytest

from facepipe.errors import InputError


def expect_input_error(read, path, *words) -> str:
    """``read(path)`` must raise InputError whose message names ``path`` and holds each of ``words``."""
    with pytest.raises(InputError) as e:
        read(path)
    msg = str(e.value)
    assert str(path) in msg, msg
    for w in words:
        assert w in msg, msg
    return msg
