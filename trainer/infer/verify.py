"""Answers checked against the map: the view drawn at each hypothesis, compared with the query.

A network's answer is a guess that nothing checks: where places look alike, the hinted
network proposes each of them (its K refined answers fall into several hypotheses) and
PoseNet2 answers between them. The map can tell them apart. For each hypothesis the view a
camera there would see is rendered from the map the model was trained on (``Render``: the
generator's renderer in process, or its render server), scored against the query, and the
best-scoring one is kept (``verify``). A local render-and-compare search then moves it to the
pose whose view matches best (``refine_pose``): coarse to fine over position and heading,
then altitude, in a window the network's own uncertainty sets (``Search.of_model``).

The scores compare two 8-bit RGB views of one camera (``features``, then a dot product):

- ``ncc``: normalized cross-correlation of the grey images;
- ``gradient``: NCC of the grey images' gradients, each saturated by the scale of the
  image's own gradient magnitude (the view's mean square): contrast and brightness changes between
  dates, and the gain of a season's haze, cancel;
- ``orientation``: the same gradients as doubled-angle orientations (cos 2t, sin 2t,
  weighted by saturated magnitude), blind to a reversal of contrast (a field dry on one date,
  wet on the other).

Which to use is chosen on a tuning set, never on the test set (``hinted-experiment
verify``). A score is a similarity in [-1, 1]; ``Calibration`` maps it to the probability that
the answer lies within ``near_m`` of the truth, and a threshold below which the answer is
"not found".

Nothing here imports the generator: a ``Render`` is any callable that draws poses.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from typing import Literal, get_args

import numpy as np
import numpy.typing as npt

from protocols import Camera, Pose, wrap_angle

Render = Callable[[Sequence[Pose], int], tuple[npt.NDArray[np.uint8], npt.NDArray[np.bool_]]]
"""Draws the views at poses, through the camera at 1/pool of its pixels (pool: a divisor of its
width and height; 1: the camera itself): ((N, H // pool, W // pool, 3) uint8 RGB, (N,) bool:
False where a pose's footprint leaves the map and its view was not drawn)."""

WideRender = Callable[[Pose, int, int], tuple[npt.NDArray[np.uint8], npt.NDArray[np.bool_]]]
"""Draws one view at a pose through the camera at 1/pool of its pixels, widened by a margin of
those pixels on every side: ((H', W', 3) uint8, (H', W') bool: which pixels lie on the map)."""

Score = Literal["ncc", "gradient", "orientation"]
SCORES: tuple[str, ...] = get_args(Score)


_LUMA = np.array([0.299, 0.587, 0.114], np.float32)


def _grey(images: npt.NDArray[np.uint8]) -> npt.NDArray[np.float32]:
    """(N, H, W) float32 luma of (N, H, W, 3) RGB."""
    return images @ _LUMA  # one pass, float32 out


def _unit(f: npt.NDArray[np.float32]) -> npt.NDArray[np.float32]:
    """Each row zero-mean and of unit norm (a flat row stays zero: it matches nothing)."""
    f = f - f.mean(axis=1, keepdims=True)
    norm = np.linalg.norm(f, axis=1, keepdims=True)
    return np.divide(f, norm, out=np.zeros_like(f), where=norm > 1e-6)


def _pooled(g: npt.NDArray[np.float32], pool: int) -> npt.NDArray[np.float32]:
    """(N, H // pool, W // pool): each pool x pool block's mean (the remainder cut)."""
    if pool <= 1:
        return g
    n, h, w = g.shape
    h, w = h - h % pool, w - w % pool
    return g[:, :h, :w].reshape(n, h // pool, pool, w // pool, pool).mean(axis=(2, 4))


def features(
    images: npt.NDArray[np.uint8], score: Score = "gradient", pool: int = 1
) -> npt.NDArray[np.float32]:
    """(N, D) rows whose dot products are the ``score`` between views (module docstring);
    ``images`` is (N, H, W, 3) uint8, or one (H, W, 3) view as N = 1; ``pool``: each
    pool x pool block averaged first (a coarse level of a search: views a few pixels apart
    still correlate)."""
    if score not in SCORES:
        raise ValueError(f"unknown score {score!r}; choose one of {', '.join(SCORES)}")
    if images.ndim == 3:
        images = images[None]
    if images.ndim != 4 or images.shape[-1] != 3:
        raise ValueError(f"expected (N, H, W, 3) RGB views, got shape {images.shape}")
    n = images.shape[0]
    return _unit(_channels(_pooled(_grey(images), pool), score).reshape(n, -1))


def _channels(g: npt.NDArray[np.float32], score: Score) -> npt.NDArray[np.float32]:
    """(N, C, H, W): what ``score`` correlates of (N, H, W) grey views (the module
    docstring): the grey itself, or two gradient channels saturated by the view's scale."""
    if score == "ncc":
        return g[:, None]
    n = g.shape[0]
    gy, gx = np.gradient(g, axis=(1, 2))
    mag2 = gx * gx + gy * gy
    # the view's own gradient scale (its mean square): a date's contrast, or a haze's,
    # divides out (a median would resist a few strong edges better, at 20 % of a search's time)
    scale2 = mag2.reshape(n, -1).mean(axis=1)[:, None, None] + 1e-3
    if score == "gradient":
        d = np.sqrt(mag2 + scale2)
        return np.stack([gx / d, gy / d], axis=1).astype(np.float32)
    d = mag2 + scale2
    return np.stack([(gx * gx - gy * gy) / d, 2 * gx * gy / d], axis=1).astype(np.float32)


def ncc_map(
    view: npt.NDArray[np.float32], inside: npt.NDArray[np.bool_], template: npt.NDArray[np.float32]
) -> npt.NDArray[np.float64]:
    """(H' - h + 1, W' - w + 1): the NCC of ``template`` (C, h, w) with every window of
    ``view`` (C, H', W') (over all channels at once, as ``features`` rows correlate), by the
    FFT; -inf where a window holds a pixel off the map (``inside`` False)."""
    c, h, w = template.shape
    hh, ww = view.shape[1:]
    t0 = template - template.mean()
    tn = float(np.sqrt((t0 * t0).sum()))
    num = np.zeros((hh, ww))
    for k in range(c):
        f = np.fft.rfft2(view[k]) * np.conj(np.fft.rfft2(t0[k], s=(hh, ww)))
        num += np.fft.irfft2(f, s=(hh, ww))
    num = num[: hh - h + 1, : ww - w + 1]

    def box(a: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
        s = np.zeros((a.shape[0] + 1, a.shape[1] + 1))
        s[1:, 1:] = a.cumsum(0).cumsum(1)
        return s[h:, w:] - s[:-h, w:] - s[h:, :-w] + s[:-h, :-w]

    v = view.astype(np.float64)
    s1 = sum(box(v[k]) for k in range(c))
    s2 = sum(box(v[k] * v[k]) for k in range(c))
    var = np.maximum(s2 - s1 * s1 / (c * h * w), 0.0)
    out = num / (tn * np.sqrt(var) + 1e-9)
    out[box((~inside).astype(np.float64)) > 0.5] = -np.inf
    if tn < 1e-6:
        out[:] = -np.inf  # a flat query matches nothing
    return out


def similarity(query: npt.NDArray[np.float32], views: npt.NDArray[np.float32]) -> npt.NDArray:
    """(N,) scores of ``views`` (N, D) against one ``query`` (D,) or (1, D)."""
    return views @ query.reshape(-1)


def footprint_m(camera: Camera, altitude: float) -> float:
    """The ground width the camera sees at ``altitude``, in metres."""
    return camera.gsd(altitude) * camera.width


@dataclass(frozen=True)
class Search:
    """A render-and-compare search's window and schedule around a start pose.

    The first level lays a square grid over +-``radius_m`` (points ``spacing`` footprints
    apart, at most ``max_side`` a side) and headings over +-``heading_deg`` (``heading_step_deg``
    apart, at most ``max_headings`` of them), compared on views drawn at about half the
    grid's spacing a pixel (so that a view one grid step off still correlates: the coarse
    level sees the coarse picture); the
    best view's pose is the next level's centre, with both windows halved (the grid keeps its
    number of points, so its spacing halves too), then, once the views are compared at full
    resolution, altitude over +-``altitude_frac`` of itself. ``levels`` levels; the answer's score is its full-resolution view's.
    """

    radius_m: float = 300.0
    heading_deg: float = 15.0
    altitude_frac: float = 0.15
    levels: int = 5
    spacing: float = 0.125
    heading_step_deg: float = 5.0
    max_side: int = 9
    max_headings: int = 7
    altitudes: int = 5
    screen: int = 2  # verify: the levels each hypothesis is searched before one is chosen
    wide_step_deg: float = 10.0  # the wide stage's heading step (where a WideRender is given)

    def __post_init__(self) -> None:
        for name in ("radius_m", "heading_deg", "altitude_frac", "spacing", "heading_step_deg",
                     "wide_step_deg"):  # fmt: skip
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"a search's {name} of {v}; give a finite value of 0 or more")
        if self.spacing <= 0 or self.heading_step_deg <= 0 or self.wide_step_deg <= 0:
            raise ValueError("a search's spacing and heading step must be above 0")
        if min(self.levels, self.max_side, self.max_headings, self.altitudes, self.screen) < 1:
            raise ValueError("a search needs at least one level, grid point and altitude")

    @classmethod
    def of_model(
        cls,
        s_x: float,
        s_q: float,
        footprint: float,
        wide: bool = False,
        reach: float = 2.0,
        **kw: float,
    ) -> Search:
        """The window a network's learned uncertainties set: ``exp(s_x)`` metres (the L1
        loss's scale, the mean position error it trained to) and the heading a cos/sin error of
        ``exp(s_q)`` is, each at least the footprint's quarter (a view's own basin) and 10
        degrees, at most two footprints and 90 degrees (the cost stays bounded). ``wide``
        (a search that slides the query over one wide view a heading, where its cost is a few
        FFTs): ``reach`` times that distance, at least a footprint and at most 2 x ``reach``
        footprints, and every heading (a network's heading is often off by more than its mean
        error, or by half a turn)."""
        if not (math.isfinite(reach) and reach > 0):
            raise ValueError(f"a reach of {reach}; give a positive factor")
        if wide:
            radius = min(max(reach * math.exp(s_x), footprint), 2 * reach * footprint)
            return cls(radius_m=radius, heading_deg=180.0, **kw)  # type: ignore[arg-type]
        radius = min(max(math.exp(s_x), footprint / 4), 2 * footprint)
        chord = min(math.exp(s_q), 2.0)
        heading = min(max(math.degrees(2 * math.asin(chord / 2)), 10.0), 90.0)
        return cls(radius_m=radius, heading_deg=heading, **kw)  # type: ignore[arg-type]


@dataclass(frozen=True)
class Refined:
    pose: Pose
    score: float  # the full-resolution view's (-inf: no view of the search could be drawn)
    renders: int


def _axis(half: float, step: float, limit: int) -> npt.NDArray[np.float64]:
    """Offsets over +-``half`` at most ``step`` apart, at most ``limit`` of them (odd: 0 in)."""
    n = min(limit // 2, math.ceil(half / step - 1e-9)) if half > 0 else 0
    return np.linspace(-half, half, 2 * n + 1) if n else np.zeros(1)


class _Query:
    """A query's features at each pooling a search asks for, made once each."""

    def __init__(self, image: npt.NDArray[np.uint8], score: Score) -> None:
        self.image, self.score = image, score
        self._f: dict[int, npt.NDArray[np.float32]] = {}

    def at(self, pool: int) -> npt.NDArray[np.float32]:
        if pool not in self._f:
            self._f[pool] = features(self.image, self.score, pool)[0]
        return self._f[pool]

    def channels(self, pool: int) -> npt.NDArray[np.float32]:
        """(C, H // pool, W // pool): the pooled query's channels (``_channels``)."""
        key = -pool  # beside the feature rows, by pool
        if key not in self._f:
            self._f[key] = _channels(_pooled(_grey(self.image[None]), pool), self.score)[0]
        return self._f[key]

    def best(self, poses: list[Pose], render: Render, pool: int = 1) -> tuple[int, float]:
        """The index and score of the pose whose view (drawn at 1/pool of the pixels, as the
        query is pooled) matches best (-inf: none drawn)."""
        images, drawn = render(poses, pool)
        s = np.full(len(poses), -np.inf)
        if drawn.any():
            s[drawn] = similarity(self.at(pool), features(images[drawn], self.score))
        k = int(np.argmax(s))
        return k, float(s[k])


def _pool(camera: Camera, most: int, min_side: int) -> int:
    """The largest pooling up to ``most`` that divides the camera's width and height and
    leaves at least ``min_side`` pixels a side (1 where none does)."""
    side = min(camera.width, camera.height)
    ok = [
        k
        for k in range(1, max(1, most) + 1)
        if camera.width % k == 0 and camera.height % k == 0 and side // k >= min_side
    ]
    return max(ok) if ok else 1


def _pool_for(spacing_px: float, camera: Camera) -> int:
    """A grid level's pooling: about half its spacing in pixels, at least 8 pixels a side."""
    return _pool(camera, int(spacing_px // 2), 8)


WIDE_SIDE = 16  # the wide stage's query: at least this many pixels a side, pooled


def _wide_pool(camera: Camera) -> int:
    """The wide stage's pooling: as coarse as leaves ``WIDE_SIDE`` pixels a side."""
    return _pool(camera, min(camera.width, camera.height), WIDE_SIDE)


def wide_search(
    query: npt.NDArray[np.uint8] | _Query,
    start: Pose,
    wide: WideRender,
    camera: Camera,
    search: Search,
    score: Score = "gradient",
) -> tuple[Pose, float, int, float]:
    """The wide stage of a search: at each heading over +-``search.heading_deg`` (every
    ``wide_step_deg``), one view widened by ``search.radius_m`` on every side, the pooled query
    slid over all of it (``ncc_map``), the best window's pose kept: (pose, its pooled score,
    views drawn, the pooled view's metres a pixel). Every offset within the radius is tried
    at the cost of one view a heading, where a grid of views would draw each."""
    q = query if isinstance(query, _Query) else _Query(query, score)
    pool = _wide_pool(camera)
    gsd = camera.gsd(start.altitude) * pool
    w0 = camera.width // pool
    # the widened lens below 170 degrees: half its width at most altitude x tan(84 deg)
    most = int(start.altitude * math.tan(math.radians(84.0)) / gsd - w0 / 2)
    margin = max(1, min(math.ceil(search.radius_m / gsd), most))
    template = q.channels(pool)
    best_pose, best, n = start, -math.inf, 0
    for dh in np.radians(_axis(search.heading_deg, search.wide_step_deg, 10_000)):
        yaw = wrap_angle(start.yaw + float(dh))
        img, inside = wide(
            Pose(x=start.x, y=start.y, altitude=start.altitude, yaw=yaw), pool, margin
        )
        n += 1
        r = ncc_map(_channels(_grey(img[None]), q.score)[0], inside, template)
        k = int(np.argmax(r))
        v, u = divmod(k, r.shape[1])
        if r.flat[k] > best:
            du, dv = u - margin, v - margin  # the window's offset from the centred one, pixels
            c, s = math.cos(yaw), math.sin(yaw)
            best = float(r.flat[k])
            best_pose = Pose(
                x=start.x + gsd * (c * du - s * dv),
                y=start.y - gsd * (s * du + c * dv),
                altitude=start.altitude,
                yaw=yaw,
            )
    return best_pose, best, n, gsd


def _after_wide(search: Search, gsd: float) -> Search:
    """The grid levels' window after the wide stage: two of its pooled pixels (``gsd``
    metres each) and half its heading step."""
    return replace(search, radius_m=2 * gsd, heading_deg=search.wide_step_deg / 2)


def refine_pose(
    query: npt.NDArray[np.uint8] | _Query,
    start: Pose,
    render: Render,
    camera: Camera,
    search: Search = Search(),
    score: Score = "gradient",
    wide: WideRender | None = None,
) -> Refined:
    """The pose near ``start`` whose view best matches ``query`` ((H, W, 3) uint8, the
    camera's pixels): coarse to fine over position and heading, then altitude, at each of
    ``search``'s levels (the class says how). The centre of every level's grid is its
    start, so no level moves to a worse view of its own resolution. ``wide``: the first stage
    is ``wide_search`` over the whole window instead, the grid levels then refine around its
    answer within two of its pixels and half its heading step."""
    q = query if isinstance(query, _Query) else _Query(query, score)
    pose = start
    renders = 0
    radius, heading = search.radius_m, search.heading_deg
    alt = search.altitude_frac
    if wide is not None:  # the wide stage first; the grid levels refine what it found
        pose, _, renders, gsd = wide_search(q, start, wide, camera, search, score)
        after = _after_wide(search, gsd)
        radius, heading = after.radius_m, after.heading_deg
    for _level in range(search.levels):
        fp = footprint_m(camera, pose.altitude)
        step = search.spacing * fp
        xs = _axis(radius, step, search.max_side)
        spacing_px = (xs[1] - xs[0]) / fp * camera.width if len(xs) > 1 else 0.0
        pool = _pool_for(spacing_px, camera)
        hstep = max(search.heading_step_deg, 2 * heading / max(search.max_headings - 1, 1))
        hs = np.radians(_axis(heading, hstep, search.max_headings))
        cands = [
            Pose(
                x=pose.x + dx, y=pose.y + dy, altitude=pose.altitude, yaw=wrap_angle(pose.yaw + dh)
            )
            for dh in hs
            for dy in xs
            for dx in xs
        ]
        k, s = q.best(cands, render, pool)
        renders += len(cands)
        if s > -math.inf:
            pose = cands[k]
        # altitude (a scale) only once the views are fine enough to show it: on coarse
        # views a wrong scale wins as often as the right one, and biases the levels after
        if alt > 0 and search.altitudes > 1 and pool == 1:
            fs = np.linspace(1 - alt, 1 + alt, search.altitudes)
            cands = [
                Pose(x=pose.x, y=pose.y, altitude=pose.altitude * float(f), yaw=pose.yaw)
                for f in fs
            ]
            k, s = q.best(cands, render, pool)
            renders += len(cands)
            if s > -math.inf:
                pose = cands[k]
            alt /= 2  # its window halves from the first level that searched it
        radius, heading = radius / 2, heading / 2
    _, final = q.best([pose], render)
    return Refined(pose, final, renders + 1)


@dataclass(frozen=True)
class Checked:
    """The hypothesis whose view matched the query best, and every hypothesis's score."""

    start: Pose  # the chosen hypothesis as proposed
    pose: Pose  # where its search ended
    score: float  # that pose's full-resolution view's
    index: int  # which of the candidates
    scores: tuple[float, ...]  # each candidate's, after its search (-inf: no view drawn)
    renders: int


def verify(
    query: npt.NDArray[np.uint8],
    candidates: Sequence[Pose],
    render: Render,
    camera: Camera,
    search: Search | Sequence[Search],
    score: Score = "gradient",
    wide: WideRender | None = None,
) -> Checked:
    """The candidate whose view, after a short search around it (``search``'s first
    ``screen`` levels, or with ``wide`` its wide stage; one search for all, or one each),
    best matches ``query`` ((H, W, 3) uint8), and where the rest of its search ends. A
    hypothesis a few hundred metres off the truth shows another picture at full resolution;
    searched, the right one finds the truth's view and a look-alike's does not."""
    if not candidates:
        raise ValueError("verify needs at least one hypothesis")
    searches = [search] * len(candidates) if isinstance(search, Search) else list(search)
    q = _Query(query, score)
    if wide is not None:
        found = [
            wide_search(q, c, wide, camera, w, score)
            for c, w in zip(candidates, searches, strict=True)
        ]
        k = int(np.argmax([f[1] for f in found]))
        pose, _, _, gsd = found[k]
        w = searches[k]
        fine = _after_wide(w, gsd)
        r = refine_pose(q, pose, render, camera, fine, score)
        renders = sum(f[2] for f in found) + r.renders
        return Checked(candidates[k], r.pose, r.score, k, tuple(f[1] for f in found), renders)
    screened = [
        refine_pose(q, c, render, camera, replace(w, levels=min(w.screen, w.levels)), score)
        for c, w in zip(candidates, searches, strict=True)
    ]
    k = int(np.argmax([r.score for r in screened]))
    w = searches[k]
    best, renders = screened[k], sum(r.renders for r in screened)
    rest = w.levels - min(w.screen, w.levels)
    if rest > 0 and best.score > -math.inf:
        f = 2.0 ** min(w.screen, w.levels)
        w = replace(
            w, radius_m=w.radius_m / f, heading_deg=w.heading_deg / f,
            altitude_frac=w.altitude_frac / f, levels=rest,
        )  # fmt: skip
        more = refine_pose(q, best.pose, render, camera, w, score)
        renders += more.renders
        if more.score >= best.score:
            best = more
    return Checked(
        candidates[k], best.pose, best.score, k, tuple(r.score for r in screened), renders
    )


@dataclass(frozen=True)
class Calibration:
    """A score as a confidence: P(the answer lies within ``near_m`` of the truth) =
    sigmoid(a * score + b), fitted on a tuning set; below ``threshold`` the answer is "not
    found"."""

    a: float
    b: float
    threshold: float
    near_m: float = 100.0

    def confidence(self, score: float | npt.NDArray) -> npt.NDArray:
        z = self.a * np.nan_to_num(np.asarray(score, dtype=np.float64), neginf=-10.0) + self.b
        return 1.0 / (1.0 + np.exp(-np.clip(z, -50, 50)))

    def found(self, score: float | npt.NDArray) -> npt.NDArray:
        return np.asarray(score) >= self.threshold

    @classmethod
    def fit(
        cls,
        scores: npt.NDArray,
        errors_m: npt.NDArray,
        near_m: float = 100.0,
        far_m: float = 1000.0,
        keep: float = 0.9,
    ) -> Calibration:
        """A logistic fit of (score, error within ``near_m``) by Newton's method, and the
        threshold: the lowest score that still keeps ``keep`` of the tuning answers within
        ``near_m`` (so at most 1 - keep of the good answers are flagged); where none is near,
        the highest score of an answer farther than ``far_m``."""
        s = np.nan_to_num(np.asarray(scores, np.float64), neginf=-1.0)
        y = (np.asarray(errors_m) <= near_m).astype(np.float64)
        if len(s) == 0:
            raise ValueError("a calibration needs tuning answers")
        a, b = 0.0, 0.0
        x = np.stack([s, np.ones_like(s)], axis=1)
        for _ in range(50):  # Newton's method on the log-likelihood, a small ridge for a split set
            p = 1.0 / (1.0 + np.exp(-np.clip(x @ [a, b], -50, 50)))
            grad = x.T @ (y - p) - 1e-3 * np.array([a, 0.0])
            hess = (x * (p * (1 - p))[:, None]).T @ x + np.diag([1e-3, 1e-6])
            da, db = np.linalg.solve(hess, grad)
            a, b = a + da, b + db
            if abs(da) + abs(db) < 1e-9:
                break
        near = np.sort(s[y > 0])
        if len(near):
            threshold = float(near[math.floor((1 - keep) * len(near))])
        else:
            far = s[np.asarray(errors_m) > far_m]
            threshold = float(far.max()) + 1e-6 if len(far) else float(s.min())
        return cls(float(a), float(b), threshold, near_m)
