"""Scenes, the orthographic camera and the renderer (and, later, the stream).

Data flow: source raster -> ``scenes`` (load, reproject, 8-bit ``convert``) ->
``cache`` (memory-mapped arrays and pyramid) -> ``regions`` (scenes on one grid,
their common validity) -> ``camera`` (footprints, pose sampling) -> ``render``
(pixels). ``synthetic`` makes the built-in region. Never imports torch.
"""
