import numpy as np
import pytest

from generator.scenes.convert import Conversion, to_uint8


def test_known_dn_map_to_known_bytes() -> None:
    # reflectance 0.1 of the default 0..0.3 range: 1 + 254 / 3 = 85.67 -> 86
    dn = np.array([[[0, 1, 1000, 1500, 3000, 9000]]], np.uint16).repeat(3, axis=0)
    out, rec = to_uint8(dn, dn[0] != 0, Conversion())
    assert out[0, :, 0].tolist() == [0, 1, 86, 128, 255, 255]
    assert rec.method == "range" and rec.low == 0.0 and rec.high == 0.3


def test_offset_shifts_reflectance() -> None:
    # processing baseline 04.00: reflectance = (DN - 1000) / 10000
    dn = np.array([[[1000, 2000, 4000, 500]]], np.uint16).repeat(3, axis=0)
    out, rec = to_uint8(dn, np.ones((1, 4), bool), Conversion(), offset=-1000.0)
    assert out[0, :, 0].tolist() == [1, 86, 255, 1]  # below the offset clips to 1, never 0
    assert rec.offset == -1000.0
    out2, rec2 = to_uint8(dn, np.ones((1, 4), bool), Conversion(offset=0.0), offset=-1000.0)
    assert out2[0, 1, 0] == 170 and rec2.offset == 0.0  # configuration overrides the product


def test_gamma_brightens_darks() -> None:
    dn = np.array([[[750]]], np.uint16).repeat(3, axis=0)  # reflectance 0.075: t = 0.25
    plain, _ = to_uint8(dn, np.ones((1, 1), bool), Conversion())
    bright, _ = to_uint8(dn, np.ones((1, 1), bool), Conversion(gamma=2.0))
    assert plain[0, 0, 0] == 1 + round(254 * 0.25)
    assert bright[0, 0, 0] == 1 + round(254 * 0.5)


def test_percentile_stretch_uses_valid_pixels_only() -> None:
    rng = np.random.default_rng(0)
    dn = rng.integers(1000, 2000, size=(3, 50, 50)).astype(np.uint16)
    dn[:, :5] = 0
    valid = dn[0] != 0
    out, rec = to_uint8(dn, valid, Conversion(method="percentile", percentiles=(2.0, 98.0)))
    assert (out[~valid] == 0).all()
    v = out[valid]
    assert v.min() == 1 and v.max() == 255
    assert abs(float(np.mean(v[:, 0] <= 1)) - 0.02) < 0.01
    assert rec.band_limits is not None and rec.band_limits[0][0] == pytest.approx(0.102, abs=0.002)


def test_bad_conversion_settings_are_refused() -> None:
    with pytest.raises(ValueError, match="high > low"):
        Conversion(low=0.3, high=0.1)
    with pytest.raises(ValueError, match="percentiles"):
        Conversion(method="percentile", percentiles=(50, 10))
