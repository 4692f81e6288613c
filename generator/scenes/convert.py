"""16-bit digital numbers to 8-bit RGB "according to pixel intensity ranges".

reflectance = (DN + offset) / quantification, then either

* ``range``: reflectance in [low, high] (default 0 to 0.3) is mapped onto
  1..255 as ``1 + 254 * t ** (1 / gamma)`` with ``t`` the clipped position in
  the range (gamma > 1 brightens the darks), or
* ``percentile``: the same with per-band limits at the given percentiles of the
  scene's valid pixels (default 2 to 98 %).

Value 0 is reserved for "no data" and never produced for a valid pixel. Because
the DN are 16-bit integers, the mapping is a 65,536-entry lookup table per band:
exact, and cheap enough for a 10980 x 10980 tile.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
import numpy.typing as npt

from protocols import ConversionRecord


@dataclass(frozen=True)
class Conversion:
    """Conversion settings; ``quantification`` and ``offset`` of None mean "from the product"."""

    method: Literal["range", "percentile"] = "range"
    low: float = 0.0
    high: float = 0.3
    gamma: float = 1.0
    percentiles: tuple[float, float] = (2.0, 98.0)
    quantification: float | None = None
    offset: float | None = None

    def __post_init__(self) -> None:
        if self.method not in ("range", "percentile"):
            raise ValueError(
                f"conversion method must be 'range' or 'percentile', not {self.method!r}"
            )
        if not self.high > self.low:
            raise ValueError(
                f"conversion range needs high > low reflectance, got {self.low}..{self.high}"
            )
        if not self.gamma > 0:
            raise ValueError(f"conversion gamma must be positive, got {self.gamma}")
        lo, hi = self.percentiles
        if not 0 <= lo < hi <= 100:
            raise ValueError(f"percentiles must satisfy 0 <= low < high <= 100, got {lo}, {hi}")
        if self.quantification is not None and not self.quantification > 0:
            raise ValueError(f"quantification must be positive, got {self.quantification}")


def _lut(
    quant: float, offset: float, low: float, high: float, gamma: float
) -> npt.NDArray[np.uint8]:
    dn = np.arange(65536, dtype=np.float64)
    refl = (dn + offset) / quant
    t = np.clip((refl - low) / (high - low), 0.0, 1.0)
    return (1.0 + np.rint(254.0 * t ** (1.0 / gamma))).astype(np.uint8)


def _percentile_limits(
    band: npt.NDArray[np.uint16], valid: npt.NDArray[np.bool_], pcts: tuple[float, float]
) -> tuple[int, int]:
    """Exact DN percentiles of the valid pixels, from a 65,536-bin histogram."""
    hist = np.bincount(band[valid], minlength=65536)
    cdf = np.cumsum(hist, dtype=np.float64)
    cdf /= cdf[-1]
    lo = int(np.searchsorted(cdf, pcts[0] / 100.0))
    hi = int(np.searchsorted(cdf, pcts[1] / 100.0))
    return lo, max(hi, lo + 1)


def to_uint8(
    dn: npt.NDArray[np.uint16],
    valid: npt.NDArray[np.bool_],
    conversion: Conversion,
    quantification: float = 10000.0,
    offset: float = 0.0,
) -> tuple[npt.NDArray[np.uint8], ConversionRecord]:
    """Convert (3, H, W) DN to an (H, W, 3) uint8 image; invalid pixels become 0.

    ``quantification`` and ``offset`` are the product's; the conversion's own
    values, when set, override them.
    """
    if dn.ndim != 3 or dn.shape[0] != 3:
        raise ValueError(f"expected DN of shape (3, H, W), got {dn.shape}")
    quant = conversion.quantification if conversion.quantification is not None else quantification
    off = conversion.offset if conversion.offset is not None else offset
    out = np.empty((*dn.shape[1:], 3), dtype=np.uint8)
    limits: list[tuple[float, float]] = []
    for b in range(3):
        band = dn[b]
        if band.dtype != np.uint16:
            band = band.astype(np.uint16)
        if conversion.method == "percentile":
            lo_dn, hi_dn = _percentile_limits(band, valid, conversion.percentiles)
            low, high = (lo_dn + off) / quant, (hi_dn + off) / quant
        else:
            low, high = conversion.low, conversion.high
        limits.append((low, high))
        out[..., b] = _lut(quant, off, low, high, conversion.gamma)[band]
    out[~valid] = 0
    record = ConversionRecord(
        method=conversion.method,
        quantification=quant,
        offset=off,
        low=conversion.low if conversion.method == "range" else None,
        high=conversion.high if conversion.method == "range" else None,
        gamma=conversion.gamma,
        percentiles=conversion.percentiles if conversion.method == "percentile" else None,
        band_limits=tuple(limits),
    )
    return out, record
