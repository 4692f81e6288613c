"""The trainer's exceptions: each message names the offending input and the fix."""


class TrainerError(Exception):
    """Base class of the trainer's errors on bad input or a missing peer."""


class NoDataError(TrainerError):
    """No generator sent a batch within the timeout."""


class WeightsError(TrainerError):
    """Pretrained weights could not be fetched or loaded."""


class BackboneUnavailableError(TrainerError):
    """A backbone's library (torchvision) is missing or does not load with this torch."""


class CheckpointError(TrainerError):
    """A checkpoint is missing, corrupt or of another model."""


class Interrupted(TrainerError):
    """A stop was asked for (SIGTERM, SIGINT) while waiting; the run saves and stops."""


class DivergedError(TrainerError):
    """Too many steps in a row had a non-finite loss; the last good checkpoint is kept."""


class ImageError(TrainerError):
    """A frame to localize cannot be used: truncated, corrupt, or not 8-bit RGB."""


class NotAnImageError(ImageError):
    """The bytes given as a frame are no image format the reader knows."""


class ImageTooLargeError(ImageError):
    """A frame above the size limits (bytes, or pixels read from its header)."""


class FixError(TrainerError):
    """A position fix that cannot be used: outside the region the model learned, or not a
    position (non-finite, a non-positive uncertainty)."""
