"""Scenes: from files on disk to prepared scenes ready to render.

Sources and grids (``sources``), 16 to 8 bits (``convert``), a tiles folder and its splits
(``tiles``), a region's scenes on one grid (``regions``), the image and validity pyramids
(``pyramid``), memory-mapped entries shared by every process of a host (``cache``) and
the built-in synthetic region (``synthetic``). Nothing here renders or serves.
"""
