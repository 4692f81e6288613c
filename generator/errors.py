"""The generator's exceptions: each message names the offending input and the fix."""

from __future__ import annotations

from pathlib import Path


class GeneratorError(Exception):
    """Base class of every error the generator raises on bad input."""


class SceneError(GeneratorError):
    """A scene source cannot be used. ``path`` names the file or folder."""

    def __init__(self, path: str | Path, problem: str, fix: str = "") -> None:
        self.path = str(path)
        self.problem = problem
        self.fix = fix
        msg = f"{self.path}: {problem}"
        if fix:
            msg += f"; {fix}"
        super().__init__(msg)


class CorruptRasterError(SceneError):
    """The file exists but is not a readable raster."""


class MissingCRSError(SceneError):
    """The raster has no coordinate reference system."""


class MissingBandError(SceneError):
    """A band the generator needs is not in the source."""


class EmptySceneError(SceneError):
    """Every pixel of the scene is no-data."""


class UnknownSourceError(SceneError):
    """The path is none of the supported scene kinds."""


class RegionError(GeneratorError):
    """Scenes cannot be combined into one region."""


class UnknownSceneError(GeneratorError, KeyError):
    """No scene of that id in the region (a KeyError too, for lookups)."""

    def __str__(self) -> str:  # KeyError would quote the whole message
        return str(self.args[0]) if self.args else ""


class UnknownRunError(GeneratorError, KeyError):
    """The viewer was asked for a run folder it does not list."""

    def __str__(self) -> str:  # KeyError would quote the message
        return str(self.args[0]) if self.args else ""


class RunDataError(GeneratorError):
    """A run's predictions file cannot be read (damaged, or another format)."""


class ConfigError(GeneratorError):
    """A region manifest or setting cannot be used."""


class PoseError(GeneratorError):
    """A pose cannot be rendered or sampled in a scene."""


class FootprintOutsideSceneError(PoseError):
    """The camera footprint leaves the scene or covers no-data pixels."""


class FootprintTooLargeError(PoseError):
    """The footprint is larger than the whole scene at this altitude."""


class NoValidPoseError(PoseError):
    """Pose sampling found no pose whose footprint is valid."""
