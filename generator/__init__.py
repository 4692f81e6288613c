"""Scenes, the orthographic camera, the renderer, the stream and the HTTP preview.

In rooms by stage, each using only those below it (tests/test_layout.py): ``scenes`` (a
source raster loaded, reprojected and converted to 8 bits, cached as memory-mapped
pyramids, gathered into regions; the synthetic region) -> ``render`` (footprints, pose
sampling, the ladder, pixels) -> ``serve`` (batches, the stream, the preview, the
viewer); ``fetch`` (sentinel-fetch) beside ``render``; the commands and their settings on
top. Never imports torch.
"""
