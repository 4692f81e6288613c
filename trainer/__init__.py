"""Pose regressors (PoseNet2, Hinted Embedding, Hinted Residual) trained from frames.

The trainer consumes frames from ``protocols``, from a socket or from any ``BatchSource``
a test or a user hands it; it never imports ``generator``, rasterio, OpenCV or FastAPI
(``tests/test_boundaries.py`` checks it). Commands that start generators live in
``orchestration``.
"""
