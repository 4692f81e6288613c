"""Scenes, the orthographic camera, the renderer, the stream and the HTTP preview.

Data flow: source raster -> ``scenes`` (load, reproject, 8-bit ``convert``) ->
``cache`` (memory-mapped arrays and pyramid) -> ``regions`` (scenes on one grid,
their common validity) -> ``camera`` (footprints, pose sampling) -> ``render``
(pixels). ``synthetic`` makes the built-in region. Never imports torch.
"""
