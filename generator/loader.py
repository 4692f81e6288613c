"""The configured region: a tiles-folder region, or the built-in synthetic one.

Every command that renders (``hinted-generator``, ``hinted-crops``, the preview) opens its
region here, from the generator's settings, so the same settings give the same region and
the same cache entries whichever command asks.
"""

from __future__ import annotations

import dataclasses

from generator.errors import RegionError
from generator.scenes.cache import SceneCache
from generator.scenes.regions import Region
from generator.scenes.synthetic import SyntheticConfig, lookalike_corners, synthetic_region
from generator.scenes.tiles import region_from_tiles, synthetic_setup
from generator.settings import GeneratorSettings


def synthetic_config(settings: GeneratorSettings) -> SyntheticConfig:
    """The synthetic region the settings describe (before the setup picks its dates): its
    size, and the number, size and places of its look-alike patches (the defaults: the region
    every earlier run used, one cache entry)."""
    cfg = SyntheticConfig.of_size(settings.synthetic_size)
    px = settings.synthetic_lookalike_px or cfg.lookalike_px
    at = settings.synthetic_lookalike_at
    n = settings.synthetic_lookalikes
    if at is not None:
        if "synthetic_lookalikes" in settings.model_fields_set and n != len(at):
            raise RegionError(
                f"synthetic_lookalikes {n} but synthetic_lookalike_at places {len(at)} patches: "
                "give one of the two, or the same number"
            )
        n = len(at)
    if (n, px, at) != (cfg.n_lookalikes, cfg.lookalike_px, cfg.lookalike_at):
        if 2 * px > cfg.size:
            raise RegionError(
                f"synthetic_lookalike_px {px}: a patch must be at most half the region's side "
                f"({cfg.size // 2} px at synthetic_size {cfg.size})"
            )
        cfg = dataclasses.replace(cfg, n_lookalikes=n, lookalike_px=px, lookalike_at=at)
        if at is not None:
            try:
                lookalike_corners(cfg)
            except ValueError as e:
                raise RegionError(f"synthetic_lookalike_at: {e}") from None
    if settings.synthetic_fields != cfg.fields:
        cfg = dataclasses.replace(cfg, fields=settings.synthetic_fields)
    return cfg


def open_region(settings: GeneratorSettings) -> Region:
    """The region of ``settings``: ``tiles``/``region``, or the synthetic one when no tiles
    folder is set (or the region is named ``synthetic``)."""
    cache = SceneCache(settings.cache_dir)
    if settings.tiles is None or settings.region == "synthetic":
        if settings.repeat is not None or settings.repeat_dates:
            raise RegionError(
                "repeat and repeat_dates repeat a tiles region; the synthetic region's "
                "look-alikes are synthetic_lookalikes: give a tiles folder and region, or unset "
                "repeat"
            )
        cfg = synthetic_setup(synthetic_config(settings), settings.setup)
        return synthetic_region(cfg, settings.conversion, cache)
    return region_from_tiles(
        settings.tiles,
        settings.region,
        settings.setup,
        conversion=settings.conversion,
        cache=cache,
        repeat=settings.repeat,
        repeat_dates=settings.repeat_dates,
    )
