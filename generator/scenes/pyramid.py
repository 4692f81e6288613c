"""Image pyramids for anti-aliased rendering, and validity pyramids for pose checks.

Level k halves level k-1 with a 2 x 2 box filter (``cv2.INTER_AREA`` at an exact
factor of 2, after dropping an odd last row or column), so level-k pixel (i, j)
covers exactly level-0 pixels [i 2^k, (i+1) 2^k) x [j 2^k, (j+1) 2^k): the
geometry stays exact at every level (a Gaussian ``pyrDown`` would shift it by
half a pixel).

The validity pyramid answers "does this footprint touch an invalid pixel?" from a
few hundred point samples: ``any[k]`` is 1 where a level-k block, or one of its
eight neighbours, holds an invalid pixel (so sampling it at a spacing no larger
than a block is conservative); ``frac[k]`` is the fraction of invalid pixels of
each block, scaled to 0..255, for footprints allowed some invalid pixels.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import numpy.typing as npt

MIN_LEVEL_SIZE = 8


def n_levels(height: int, width: int) -> int:
    n = 1
    while min(height, width) >> n >= MIN_LEVEL_SIZE:
        n += 1
    return n


def halve(img: npt.NDArray[np.uint8]) -> npt.NDArray[np.uint8]:
    h, w = img.shape[0] // 2 * 2, img.shape[1] // 2 * 2
    return np.asarray(
        cv2.resize(img[:h, :w], (w // 2, h // 2), interpolation=cv2.INTER_AREA), dtype=np.uint8
    )


def image_pyramid(rgb: npt.NDArray[np.uint8]) -> list[npt.NDArray[np.uint8]]:
    levels = [rgb]
    for _ in range(1, n_levels(*rgb.shape[:2])):
        levels.append(halve(levels[-1]))
    return levels


@dataclass(frozen=True)
class Validity:
    any: list[npt.NDArray[np.uint8]]
    frac: list[npt.NDArray[np.uint8]]
    all_valid: bool = False  # no invalid pixel at all: any footprint inside the bounds is valid

    @property
    def levels(self) -> int:
        return len(self.any)


def _pad_even(a: npt.NDArray[np.uint8], fill: int) -> npt.NDArray[np.uint8]:
    h, w = a.shape
    if h % 2 == 0 and w % 2 == 0:
        return a
    out = np.full((h + h % 2, w + w % 2), fill, dtype=a.dtype)
    out[:h, :w] = a
    return out


def validity_pyramid(valid: npt.NDArray[np.bool_]) -> Validity:
    kernel = np.ones((3, 3), np.uint8)
    raw = (~valid).astype(np.uint8)
    frac = raw * np.uint8(255)
    anys: list[npt.NDArray[np.uint8]] = [np.asarray(cv2.dilate(raw, kernel), dtype=np.uint8)]
    fracs: list[npt.NDArray[np.uint8]] = [frac]
    for _ in range(1, n_levels(*valid.shape)):
        # Outside the scene counts as invalid, so odd edges are padded with "invalid".
        r = _pad_even(raw, 1)
        raw = r.reshape(r.shape[0] // 2, 2, r.shape[1] // 2, 2).max(axis=(1, 3))
        f = _pad_even(frac, 255).astype(np.uint16)
        frac = ((f[0::2, 0::2] + f[1::2, 0::2] + f[0::2, 1::2] + f[1::2, 1::2] + 2) // 4).astype(
            np.uint8
        )
        anys.append(np.asarray(cv2.dilate(raw, kernel), dtype=np.uint8))
        fracs.append(frac)
    return Validity(anys, fracs, all_valid=bool(valid.all()))
