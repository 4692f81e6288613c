"""Pose regressors (PoseNet2, Hinted Embedding, Hinted Residual) trained from frames.

The trainer consumes frames from ``protocols``; it never imports ``generator``,
rasterio or FastAPI.
"""
