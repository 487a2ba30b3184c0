import numpy as np
import pytest

from facepipe.geom.sampling import bilinear, bilinear_uv, uv_to_xy


def test_bilinear_known_values_and_clamping():
    img = np.array([[0.0, 1.0, 2.0], [10.0, 11.0, 12.0]])           # value = 10 y + x
    xy = np.array([[0, 0], [1.5, 0.5], [2, 1], [0.25, 0.75], [-3, -3], [9, 9]], float)
    assert np.allclose(bilinear(img, xy), [0, 6.5, 12, 7.75, 0, 12])


def test_bilinear_channels_and_leading_shape():
    img = np.stack([np.arange(12.0).reshape(3, 4), -np.arange(12.0).reshape(3, 4)], -1)
    xy = np.array([[[1.5, 1.0], [3.0, 2.0]]])                          # (1,2,2)
    out = bilinear(img, xy)
    assert out.shape == (1, 2, 2) and np.allclose(out[0, :, 0], [5.5, 11]) and np.allclose(out[..., 1], -out[..., 0])


def test_uv_addressing_hits_texel_centres():
    tex = np.arange(8.0).reshape(2, 4)
    assert np.allclose(uv_to_xy([[0.125, 0.75]], 2, 4), [[0.0, 0.0]])   # top-left texel centre (v up)
    assert np.allclose(bilinear_uv(tex, [[0.125, 0.75], [0.875, 0.25], [0.5, 0.5]]), [0, 7, 3.5])


def test_too_small_image():
    with pytest.raises(ValueError):
        bilinear(np.zeros((1, 5)), [[0, 0]])
