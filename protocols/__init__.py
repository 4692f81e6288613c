"""What crosses the wire between the generator and the trainer.

pydantic and numpy only: no sockets, no rasterio, no torch.
"""

from protocols.pose import (
    PROTOCOL_VERSION,
    Bounds,
    Camera,
    ConversionRecord,
    Pose,
    SceneDescriptor,
    Split,
)

__all__ = [
    "PROTOCOL_VERSION",
    "Bounds",
    "Camera",
    "ConversionRecord",
    "Pose",
    "SceneDescriptor",
    "Split",
]
