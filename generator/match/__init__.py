"""Match: a frame found in the map with no network, the field's classic baseline.

``ncc`` slides the frame over the map by normalized cross-correlation (OpenCV's
``matchTemplate``) at each of a set of headings and altitudes; ``features`` matches SIFT
keypoints with RANSAC. Uses ``generator.scenes`` only (the map is a prepared scene).
"""
