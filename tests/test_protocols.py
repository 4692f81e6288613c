import math

import pytest
from pydantic import ValidationError

from protocols import Bounds, Camera, Pose


def test_pose_rejects_nan_and_nonpositive_altitude() -> None:
    with pytest.raises(ValidationError, match="finite number"):
        Pose(x=float("nan"), y=0.0, altitude=100.0)
    with pytest.raises(ValidationError, match="altitude must be a positive number"):
        Pose(x=0.0, y=0.0, altitude=0.0)
    with pytest.raises(ValidationError, match="altitude must be a positive number"):
        Pose(x=0.0, y=0.0, altitude=-5.0)
    with pytest.raises(ValidationError, match="finite number"):
        Pose(x=0.0, y=0.0, altitude=100.0, yaw=float("inf"))


def test_yaw_is_wrapped_into_minus_pi_pi() -> None:
    assert Pose(x=0, y=0, altitude=1, yaw=3 * math.pi / 2).yaw == pytest.approx(-math.pi / 2)
    assert Pose(x=0, y=0, altitude=1, yaw=math.pi).yaw == pytest.approx(-math.pi)


def test_camera_rejects_impossible_fov() -> None:
    for fov in (0.0, 180.0, -10.0, 200.0, 5e-324, 0.5, 179.0):
        with pytest.raises(ValidationError, match="between 1 and 170"):
            Camera(hfov_deg=fov)
    with pytest.raises(ValidationError):
        Camera(width=0)


def test_camera_footprint_matches_the_formula() -> None:
    cam = Camera(width=200, height=100, hfov_deg=100.0)
    w, h = cam.footprint(2000.0)
    assert w == pytest.approx(2 * 2000 * math.tan(math.radians(50)))
    assert h == pytest.approx(w / 2)
    assert cam.gsd(2000.0) == pytest.approx(w / 200)


def test_bounds_must_be_ordered() -> None:
    with pytest.raises(ValidationError, match="left < right"):
        Bounds(left=10, bottom=0, right=0, top=10)
