"""Photometric augmentation: a sample's look drawn from an ``Augmentation``, applied to its crop.

Drawn from the sample's own seed, on a stream of its own beside the pose's (``LOOK_STREAM``),
so that turning augmentation on changes no sample's scene or pose, and a header's seeds
reproduce its looks. Applied to the 8-bit crop after it is rendered, in this order, each a
step of how a picture of the ground is formed:

1. the date's colours (``transfer``): each channel's mean and sd at the crop's place matched
   to another training date's at the same place, from a coarse pyramid level (the footprint
   some 16 pixels across), so that no second crop is rendered;
2. the light and the sensor's response, per channel: gain, contrast about the crop's mean,
   gamma;
3. haze, a grey veil (before or after the saturation is the same for a grey veil);

the three a lookup table per channel, one ``cv2.LUT`` call; then

4. saturation, toward the crop's luma (``cv2.addWeighted``);
5. clouds and their shadows (``generator/render/clouds.py``);
6. blur, a Gaussian (below ``MIN_BLUR`` none);
7. sensor noise, Gaussian, from a fixed noise tile at an offset drawn per sample, added with
   one ``cv2.addWeighted`` (drawing a crop's worth of normals each time would cost more
   than the rendering).

What it costs beside the render: benchmarks/render_bench.py (its ``looks`` figures).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import cv2
import numpy as np
import numpy.typing as npt

from generator.render.clouds import paint_clouds
from generator.scenes.cache import PreparedScene
from protocols import Camera, Pose
from protocols.looks import Augmentation, CloudLayer, Look

LOOK_STREAM = 0x100C  # the looks' random stream, beside the sample's own (scene and pose)
MIN_BLUR = 0.3  # sigma, output pixels: below it a blur changes nearly nothing
NOISE_SCALE = 16.0  # the noise tile's levels per standard deviation (int8 range: 8 sd)
STATS_PIXELS = 16  # the footprint's width at the level the transfer's statistics are read
MIN_SD = 2.0  # a channel flatter than this is not stretched to another date's sd


def look_rng(seed: int, part: int = 0) -> np.random.Generator:
    """A sample's looks' generator: the sample's seed, on the looks' own stream (part 0 the
    numbers, part 1 the noise and cloud fields)."""
    return np.random.default_rng([seed, LOOK_STREAM, part])


def draw_look(aug: Augmentation, seed: int, others: Sequence[str] = ()) -> Look | None:
    """The look of the sample of ``seed``: drawn from ``aug``; ``others`` are the training
    dates it may take its colours from (not its own). None where nothing is drawn."""
    if not aug.drawn:
        return None
    rng = look_rng(seed)
    fields: dict[str, object] = {}
    if aug.photometric:
        spread = aug.channel_spread

        def per_channel(r: tuple[float, float]) -> tuple[float, float, float]:
            base = rng.uniform(*r)
            jitter = rng.uniform(1 - spread, 1 + spread, 3)
            return tuple(float(max(1e-3, base * j)) for j in jitter)  # type: ignore[return-value]

        fields = {
            "gain": per_channel(aug.brightness),
            "contrast": per_channel(aug.contrast),
            "gamma": per_channel(aug.gamma),
            "saturation": float(rng.uniform(*aug.saturation)),
            "haze": float(rng.uniform(*aug.haze)),
            "veil": float(rng.uniform(170.0, 230.0)),
            "blur": float(rng.uniform(*aug.blur)),
            "noise": float(rng.uniform(*aug.noise)),
        }
        if others and rng.random() < aug.transfer:
            fields["transfer"] = others[int(rng.integers(len(others)))]
    if rng.random() < aug.cloud_probability:
        fields["clouds"] = draw_clouds(aug, rng)
    return Look.model_validate(fields)


def draw_clouds(aug: Augmentation, rng: np.random.Generator) -> CloudLayer:
    """A cloud layer from ``aug``'s ranges."""
    return CloudLayer(
        cover=float(rng.uniform(*aug.cloud_cover)),
        thickness=float(rng.uniform(*aug.cloud_thickness)),
        sun_azimuth_deg=float(rng.uniform(*aug.sun_azimuth_deg)),
        sun_elevation_deg=float(rng.uniform(*aug.sun_elevation_deg)),
        height_m=float(rng.uniform(*aug.cloud_height_m)),
    )


def only_clouds(cover: tuple[float, float], base: Augmentation | None = None) -> Augmentation:
    """Clouds on every sample, of a cover drawn from ``cover``, nothing else: a cloudy test
    set (the sun and thickness from ``base``, else the defaults)."""
    base = base or Augmentation()
    return base.model_copy(
        update={"photometric": False, "cloud_probability": 1.0, "cloud_cover": cover}
    )


def place_stats(
    scene: PreparedScene, pose: Pose, camera: Camera
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """Each channel's mean and sd around ``pose``'s footprint, from a coarse level."""
    grid = scene.grid
    reach = math.hypot(*camera.footprint(pose.altitude)) / 2  # any heading's footprint
    level = int(np.clip(math.floor(math.log2(max(1.0, 2 * reach / STATS_PIXELS / grid.pixel_size))),
                        0, len(scene.levels) - 1))  # fmt: skip
    img = scene.levels[level]
    size = grid.pixel_size * (1 << level)
    left, _, _, top = grid.bounds
    c0, c1 = int((pose.x - reach - left) / size), math.ceil((pose.x + reach - left) / size)
    r0, r1 = int((top - pose.y - reach) / size), math.ceil((top - pose.y + reach) / size)
    window = np.asarray(img[max(r0, 0) : max(r1, r0 + 1), max(c0, 0) : max(c1, c0 + 1)])
    px = window.reshape(-1, 3).astype(np.float64)
    if not len(px):
        return np.full(3, 127.5), np.full(3, 50.0)
    return px.mean(axis=0), px.std(axis=0)


class LookPainter:
    """Applies looks to the crops of a region's scenes (their places' statistics for the
    colour transfer, the noise tile), one per batch maker or preview."""

    def __init__(self, scenes: Mapping[str, PreparedScene], camera: Camera) -> None:
        self.scenes, self.camera = scenes, camera
        self._tile = np.zeros((0, 0, 3), np.uint8)  # twice the largest crop, made on first use

    def _noise(self, h: int, w: int) -> npt.NDArray[np.uint8]:
        th, tw = self._tile.shape[:2]
        if th < 2 * h or tw < 2 * w:  # the same tile everywhere: a fixed seed
            rng = np.random.default_rng(LOOK_STREAM)
            noise = rng.normal(128, NOISE_SCALE, (2 * h, 2 * w, 3))
            self._tile = np.clip(noise, 0, 255).astype(np.uint8)
        return self._tile

    def lut(
        self, crop: npt.NDArray[np.uint8], look: Look, pose: Pose, scene_id: str
    ) -> npt.NDArray[np.uint8]:
        """The (256, 1, 3) table of steps 1-3 for this crop."""
        a, b = np.ones(3), np.zeros(3)
        if look.transfer is not None and look.transfer in self.scenes:
            mu_s, sd_s = place_stats(self.scenes[scene_id], pose, self.camera)
            mu_d, sd_d = place_stats(self.scenes[look.transfer], pose, self.camera)
            a = np.clip(np.maximum(sd_d, MIN_SD) / np.maximum(sd_s, MIN_SD), 0.5, 2.0)
            b = mu_d - a * mu_s
        mean = np.array(cv2.mean(crop)[:3])
        gain = np.array(look.gain)
        centre = gain * (a * mean + b)  # the crop's mean after the transfer and the gain
        x = np.arange(256, dtype=np.float64)[:, None]  # (256, 1) against (3,)
        v = gain * (a * x + b)
        v = centre + np.array(look.contrast) * (v - centre)
        v = 255.0 * np.clip(v / 255.0, 0.0, 1.0) ** np.array(look.gamma)
        v = (1.0 - look.haze) * v + look.haze * look.veil
        return np.clip(v + 0.5, 0, 255).astype(np.uint8).reshape(256, 1, 3)

    def apply(
        self, crop: npt.NDArray[np.uint8], look: Look, pose: Pose, scene_id: str, seed: int
    ) -> None:
        """``crop`` (H, W, 3), rendered at ``pose`` on ``scene_id``, given ``look`` in place."""
        if look.plain:
            return
        h, w = crop.shape[:2]
        cv2.LUT(crop, self.lut(crop, look, pose, scene_id), dst=crop)
        if look.saturation != 1.0:
            grey = cv2.cvtColor(cv2.cvtColor(crop, cv2.COLOR_RGB2GRAY), cv2.COLOR_GRAY2RGB)
            cv2.addWeighted(crop, look.saturation, grey, 1.0 - look.saturation, 0.0, dst=crop)
        rng = look_rng(seed, 1)  # the fields' own draws, beside the numbers'
        if look.clouds is not None:
            paint_clouds(crop, look.clouds, rng, self.camera.gsd(pose.altitude), pose.yaw)
        if look.blur >= MIN_BLUR:
            cv2.GaussianBlur(crop, (0, 0), look.blur, dst=crop)
        if look.noise > 0:
            tile = self._noise(h, w)
            oy, ox = (int(v) for v in rng.integers(0, (tile.shape[0] - h, tile.shape[1] - w)))
            k = look.noise / NOISE_SCALE
            cv2.addWeighted(crop, 1.0, tile[oy : oy + h, ox : ox + w], k, -128.0 * k, dst=crop)
