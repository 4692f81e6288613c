"""Photometric augmentation: a sample's look drawn from an ``Augmentation``, applied to its crop.

Drawn from the sample's own seed, on a stream of its own beside the pose's (``LOOK_STREAM``),
so that turning augmentation on changes no sample's scene or pose, and a header's seeds
reproduce its looks. Applied to the 8-bit crop after it is rendered, in the order a picture
of the ground is formed:

1. the scene's light, one ``cv2.transform`` (a 3 x 4 matrix a crop, every step here
   affine): the date's colours (``transfer``: each channel's mean and sd over the crop's
   footprint matched to another training date's over the same footprint, both read from
   a coarse pyramid level, so that no second crop is rendered), the gain and the contrast
   about the crop's mean per channel, the saturation toward the luma, and the haze (a grey
   veil);
2. the clouds and their shadows (``generator/render/clouds.py``);
3. the sensor: its gamma per channel (a lookup table, ``cv2.LUT``), blur (a Gaussian) and
   noise (Gaussian, whole levels: two saturating adds of a fixed noise tile's positive and
   negative parts at an offset drawn per sample; drawing a crop's worth of normals each
   time would cost more than the rendering).

Why one matrix: every pass over a crop costs a share of a one-warp ladder render, and a
table pass more than a 3 x 4 transform, so the affine steps share one transform and the
steps that need a pass of their own (gamma, blur) are drawn for a fraction of the samples
(``gamma_probability``, ``blur_probability``). And why a batch's looks are drawn and their
matrices made together (``draw_looks``, ``LookPainter.apply_many``): a numpy call costs about
the same for a frame's numbers as for one crop's, and made a crop at a time (in numpy or in
plain floats) they cost about as much as the transform they drive; together they are the
same numbers, and the same pixels.
What it costs beside the render: benchmarks/render_bench.py (its ``looks`` figures).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Mapping, Sequence

import cv2
import numpy as np
import numpy.typing as npt

from generator.render.camera import half_extent
from generator.render.clouds import paint_clouds
from generator.scenes.cache import PreparedScene
from protocols import Camera, Pose
from protocols.looks import PLAIN, Augmentation, CloudLayer, Look

LOOK_STREAM = 0x100C  # the looks' random stream, beside the sample's own (scene and pose)
MIN_BLUR = 0.3  # sigma, output pixels: below it a blur changes nearly nothing
LUMA = (0.299, 0.587, 0.114)  # RGB to luma (ITU-R BT.601), what saturation keeps


class Slot:
    """Where each number of a look is drawn in its row of ``DRAWS`` uniforms: a per-channel
    value takes four (its base, then one a channel), a ``*_DRAWN`` slot says whether its
    step is drawn at all, the clouds take five (``draw_clouds``). Fixed: a new number goes
    at the end, so that no seed's looks change. Plain ints, not an ``IntEnum``: a look
    reads sixteen of them, and an enum member's lookup cost 1.5 us a look (20 % of
    ``look_of``)."""

    GAIN = 0  # to 3
    CONTRAST = 4  # to 7
    SATURATION = 8
    HAZE = 9
    VEIL = 10
    GAMMA_DRAWN = 11
    GAMMA = 12  # to 15
    BLUR_DRAWN = 16
    BLUR = 17
    NOISE_DRAWN = 18
    NOISE = 19
    TRANSFER_DRAWN = 20
    TRANSFER = 21
    CLOUDS_DRAWN = 22
    CLOUDS = 23  # to 27
    PHOTOMETRIC_DRAWN = 28


DRAWS = Slot.PHOTOMETRIC_DRAWN + 1  # the uniforms a look is drawn from (``Slot``)
STATS_PIXELS = 8  # the footprint's width at the level the transfer's statistics are read
MIN_SD = 2.0  # a channel flatter than this is not stretched to another date's sd


def look_rng(seed: int, part: int = 0) -> np.random.Generator:
    """A sample's looks' generator: the sample's seed, on the looks' own stream (part 1 the
    cloud fields)."""
    return np.random.default_rng([seed, LOOK_STREAM, part])


_GOLDEN = np.uint64(0x9E3779B97F4A7C15)


def uniforms(seed: int, n: int, part: int = 0) -> list[float]:
    """``n`` uniforms in [0, 1) of a sample's seed on the looks' stream (``part`` 0 the look's
    numbers, 2 the noise's offsets): SplitMix64 of the seed's counter, a hash rather than a
    generator, since seeding one (``look_rng``) costs more than a look's whole draw."""
    return uniform_rows([seed], n, part)[0]


def uniform_rows(seeds: Sequence[int], n: int, part: int = 0) -> list[list[float]]:
    """``uniforms`` of many seeds in one numpy pass (row k those of ``seeds[k]``, the same
    numbers): numpy's cost here is per call, not per value."""
    key = (LOOK_STREAM << 48) ^ (part << 40)
    base = np.array([(s ^ key) & (2**64 - 1) for s in seeds], np.uint64)
    with np.errstate(over="ignore"):
        z = base[:, None] + np.arange(1, n + 1, dtype=np.uint64) * _GOLDEN  # (len(seeds), n)
        z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
        z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
        z ^= z >> np.uint64(31)
    return ((z >> np.uint64(11)).astype(np.float64) * 2.0**-53).tolist()


def within(r: tuple[float, float], v: float) -> float:
    """The point ``v`` of the way (a uniform in [0, 1)) through the range ``r``."""
    return r[0] + (r[1] - r[0]) * v


def draw_look(aug: Augmentation, seed: int, others: Sequence[str] = ()) -> Look | None:
    """The look of the sample of ``seed``: drawn from ``aug``; ``others`` are the training
    dates it may take its colours from (not its own). None where nothing is drawn.

    Every number is drawn, used or not, at once (``DRAWS`` uniforms), so one setting moves
    no other value of the same sample, and a draw costs microseconds."""
    return draw_looks(aug, [seed], [others])[0]


def draw_looks(
    aug: Augmentation, seeds: Sequence[int], others: Sequence[Sequence[str]]
) -> list[Look | None]:
    """``draw_look`` of each of ``seeds`` (``others[k]`` the dates sample k may take its
    colours from), their uniforms drawn together: a batch's looks, the same as one by one."""
    if not aug.drawn:
        return [None] * len(seeds)
    return [look_of(aug, u, o) for u, o in zip(uniform_rows(seeds, DRAWS), others, strict=True)]


def look_of(aug: Augmentation, u: Sequence[float], others: Sequence[str]) -> Look:
    """The look that ``DRAWS`` uniforms ``u`` give under ``aug``."""
    fields: dict[str, object] = {}

    def per_channel(r: tuple[float, float], at: int) -> tuple[float, float, float]:
        base, spread = within(r, u[at]), aug.channel_spread
        return tuple(max(1e-3, base * (1 + spread * (2 * v - 1))) for v in u[at + 1 : at + 4])  # type: ignore[return-value]

    if aug.photometric and u[Slot.PHOTOMETRIC_DRAWN] < aug.probability:
        fields = {
            "gain": per_channel(aug.brightness, Slot.GAIN),
            "contrast": per_channel(aug.contrast, Slot.CONTRAST),
            "saturation": within(aug.saturation, u[Slot.SATURATION]),
            "haze": within(aug.haze, u[Slot.HAZE]),
            "veil": within((170.0, 230.0), u[Slot.VEIL]),
        }
        if u[Slot.GAMMA_DRAWN] < aug.gamma_probability:
            fields["gamma"] = per_channel(aug.gamma, Slot.GAMMA)
        if u[Slot.BLUR_DRAWN] < aug.blur_probability:
            fields["blur"] = within(aug.blur, u[Slot.BLUR])
        if u[Slot.NOISE_DRAWN] < aug.noise_probability:
            fields["noise"] = round(within(aug.noise, u[Slot.NOISE]))
        if others and u[Slot.TRANSFER_DRAWN] < aug.transfer:
            pick = min(int(u[Slot.TRANSFER] * len(others)), len(others) - 1)
            fields["transfer"] = others[pick]
    if u[Slot.CLOUDS_DRAWN] < aug.cloud_probability:
        fields["clouds"] = draw_clouds(aug, u[Slot.CLOUDS : Slot.CLOUDS + 5])
    return Look.model_validate(fields)


def draw_clouds(aug: Augmentation, u: Sequence[float]) -> CloudLayer:
    """A cloud layer from ``aug``'s ranges and five uniforms in [0, 1)."""
    return CloudLayer(
        cover=within(aug.cloud_cover, u[0]),
        thickness=within(aug.cloud_thickness, u[1]),
        sun_azimuth_deg=within(aug.sun_azimuth_deg, u[2]),
        sun_elevation_deg=within(aug.sun_elevation_deg, u[3]),
        height_m=within(aug.cloud_height_m, u[4]),
    )


def only_clouds(cover: tuple[float, float], base: Augmentation | None = None) -> Augmentation:
    """Clouds on every sample, of a cover drawn from ``cover``, nothing else: a cloudy test
    set (the sun and thickness from ``base``, else the defaults)."""
    base = base or Augmentation()
    return base.model_copy(
        update={"photometric": False, "cloud_probability": 1.0, "cloud_cover": cover}
    )


@functools.lru_cache(maxsize=8)
def noise_tiles(h: int, w: int, sd: int) -> tuple[npt.NDArray[np.uint8], npt.NDArray[np.uint8]]:
    """The positive and negative parts of whole-level Gaussian noise of ``sd`` over (2h, 2w,
    3), the same everywhere (a fixed seed), made once a size: a crop takes a window of each."""
    noise = np.random.default_rng([LOOK_STREAM, sd]).normal(0.0, sd, (2 * h, 2 * w, 3))
    whole = np.rint(noise)
    pos = np.clip(whole, 0, 255).astype(np.uint8)
    neg = np.clip(-whole, 0, 255).astype(np.uint8)
    pos.flags.writeable = neg.flags.writeable = False
    return pos, neg


class PlaceStats:
    """Each channel's mean and sd over a footprint's east-north bounding box, from the scene
    level where the footprint is some ``STATS_PIXELS`` across: four reads of that level's
    summed-area tables (``cv2.integral2``, made once a scene and level), not a pass over
    its pixels."""

    def __init__(self, scene: PreparedScene) -> None:
        self.scene = scene
        self.grid = scene.grid
        self._tables: dict[int, tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]] = {}

    def _table(self, level: int) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
        if level not in self._tables:
            img = np.ascontiguousarray(self.scene.levels[level])
            total, squares = cv2.integral2(img, sdepth=cv2.CV_64F, sqdepth=cv2.CV_64F)
            self._tables[level] = np.asarray(total, np.float64), np.asarray(squares, np.float64)
        return self._tables[level]

    def __call__(self, pose: Pose, camera: Camera) -> tuple[list[float], list[float]]:
        grid = self.grid
        ex, ey = half_extent(camera, pose.altitude, pose.yaw)
        width = camera.footprint(pose.altitude)[0]
        level = math.floor(math.log2(max(1.0, width / STATS_PIXELS / grid.pixel_size)))
        level = min(level, len(self.scene.levels) - 1)
        total, squares = self._table(level)
        rows, cols = total.shape[0] - 1, total.shape[1] - 1
        size = grid.pixel_size * (1 << level)
        left, _, _, top = grid.bounds
        c0 = min(cols - 1, max(0, round((pose.x - ex - left) / size)))
        r0 = min(rows - 1, max(0, round((top - pose.y - ey) / size)))
        c1 = min(cols, max(c0 + 1, round((pose.x + ex - left) / size)))
        r1 = min(rows, max(r0 + 1, round((top - pose.y + ey) / size)))
        n = (r1 - r0) * (c1 - c0)
        s = (total[r1, c1] - total[r0, c1] - total[r1, c0] + total[r0, c0]) / n
        q = (squares[r1, c1] - squares[r0, c1] - squares[r1, c0] + squares[r0, c0]) / n
        mean = s.tolist()
        return mean, [math.sqrt(max(0.0, v - m * m)) for v, m in zip(q.tolist(), mean, strict=True)]


def plain_light(look: Look) -> bool:
    """Whether step 1 (the one matrix) changes nothing."""
    one = PLAIN.gain
    return (
        look.gain == one and look.contrast == one and look.saturation == 1.0
        and look.haze == 0.0 and look.transfer is None
    )  # fmt: skip


class LookPainter:
    """Applies looks to the crops of a region's scenes (their places' statistics for the
    colour transfer, the noise tile), one per batch maker or preview."""

    def __init__(self, scenes: Mapping[str, PreparedScene], camera: Camera) -> None:
        self.scenes, self.camera = scenes, camera
        self.stats = {sid: PlaceStats(scene) for sid, scene in scenes.items()}

    def transfer(self, look: Look, pose: Pose, scene_id: str) -> tuple[list[float], list[float]]:
        """The colour transfer's per-channel map ``a x + b`` (identity without one): the
        crop's date's mean and sd over the footprint matched to ``look.transfer``'s."""
        if look.transfer is None or look.transfer not in self.scenes:
            return [1.0, 1.0, 1.0], [0.0, 0.0, 0.0]
        mu_s, sd_s = self.stats[scene_id](pose, self.camera)
        mu_d, sd_d = self.stats[look.transfer](pose, self.camera)
        a = [
            min(2.0, max(0.5, max(d, MIN_SD) / max(s_, MIN_SD)))
            for d, s_ in zip(sd_d, sd_s, strict=True)
        ]
        return a, [float(md - ai * ms) for md, ai, ms in zip(mu_d, a, mu_s, strict=True)]

    def matrices(
        self,
        crops: Sequence[npt.NDArray[np.uint8]],
        looks: Sequence[Look],
        poses: Sequence[Pose],
        scene_ids: Sequence[str],
    ) -> npt.NDArray[np.float32]:
        """The (n, 3, 4) affine maps of step 1 for these crops: colour transfer, gain,
        contrast about the crop's mean, saturation, haze; the numbers of all the crops in
        one numpy pass (one crop's 3 x 4 matrix in numpy costs more than its transform)."""
        ab = [self.transfer(lk, p, sid) for lk, p, sid in zip(looks, poses, scene_ids, strict=True)]
        a = np.array([t[0] for t in ab])  # (n, 3)
        b = np.array([t[1] for t in ab])  # (n, 3)
        mean = np.array([cv2.mean(c)[:3] for c in crops])  # (n, 3), the crop's own
        g = np.array([lk.gain for lk in looks])  # (n, 3)
        k = np.array([lk.contrast for lk in looks])  # (n, 3)
        s = np.array([lk.saturation for lk in looks])[:, None, None]  # (n, 1, 1)
        h = np.array([lk.haze for lk in looks])[:, None]  # (n, 1)
        veil = np.array([lk.veil for lk in looks])[:, None]  # (n, 1)
        centre = g * (a * mean + b)  # each channel's mean after transfer and gain
        scale = k * g * a  # v = scale * x + shift, per channel
        shift = k * g * b + (1.0 - k) * centre
        # toward the luma: out_i = s v_i + (1 - s) luma(v), then the veil
        mix = (1.0 - s) * np.array(LUMA) + s * np.eye(3)  # (n, 3, 3), [i, j]
        m = np.empty((len(looks), 3, 4), np.float32)
        m[:, :, :3] = (1.0 - h)[:, :, None] * mix * scale[:, None, :]
        t = mix * shift[:, None, :]
        m[:, :, 3] = (1.0 - h) * (t[:, :, 0] + t[:, :, 1] + t[:, :, 2]) + h * veil
        return m

    def apply(
        self, crop: npt.NDArray[np.uint8], look: Look, pose: Pose, scene_id: str, seed: int
    ) -> None:
        """``crop`` (H, W, 3), rendered at ``pose`` on ``scene_id``, given ``look`` in place."""
        self.apply_many([crop], [look], [pose], [scene_id], [seed])

    def apply_many(
        self,
        crops: npt.NDArray[np.uint8] | Sequence[npt.NDArray[np.uint8]],
        looks: Sequence[Look | None],
        poses: Sequence[Pose],
        scene_ids: Sequence[str],
        seeds: Sequence[int],
    ) -> None:
        """Each of ``crops`` (H, W, 3; a batch, or a list) given its look in place (None or
        plain: as it is), the numbers of all of them drawn together (``matrices``, the
        noise's offsets): the same pixels as one ``apply`` a crop."""
        todo = [(i, lk) for i, lk in enumerate(looks) if lk is not None and not lk.plain]
        lit = [(i, lk) for i, lk in todo if not plain_light(lk)]
        if lit:
            ms = self.matrices(
                [crops[i] for i, _ in lit],
                [lk for _, lk in lit],
                [poses[i] for i, _ in lit],
                [scene_ids[i] for i, _ in lit],
            )
            for (i, _), m in zip(lit, ms, strict=True):
                cv2.transform(crops[i], m, dst=crops[i])
        noised = [i for i, lk in todo if lk.noise > 0]
        offsets = dict(
            zip(noised, uniform_rows([seeds[i] for i in noised], 2, part=2), strict=True)
        )
        for i, look in todo:
            crop, pose = crops[i], poses[i]
            h, w = crop.shape[:2]
            if look.clouds is not None:  # the field's own generator, beside the numbers
                gsd = self.camera.gsd(pose.altitude)
                paint_clouds(crop, look.clouds, look_rng(seeds[i], 1), gsd, pose.yaw)
            if look.gamma != PLAIN.gamma:
                x = np.arange(256, dtype=np.float64)[:, None] / 255.0  # (256, 1) against (3,)
                table = 255.0 * x ** np.array(look.gamma) + 0.5
                cv2.LUT(crop, table.astype(np.uint8).reshape(256, 1, 3), dst=crop)
            if look.blur >= MIN_BLUR:
                k = 3 if look.blur < 0.8 else 5  # the Gaussian's support: +- 2 to 3 sigma
                cv2.GaussianBlur(crop, (k, k), look.blur, dst=crop)
            if i in offsets:
                pos, neg = noise_tiles(h, w, look.noise)
                uy, ux = offsets[i]
                oy, ox = min(h, int(uy * (h + 1))), min(w, int(ux * (w + 1)))
                cv2.add(crop, pos[oy : oy + h, ox : ox + w], dst=crop)
                cv2.subtract(crop, neg[oy : oy + h, ox : ox + w], dst=crop)
