"""The orchestration layer's exceptions: each message names the input and the fix."""


class OrchestrationError(Exception):
    """A process could not be started or a run folder cannot be used."""


class PieceDone(OrchestrationError):
    """A piece of a long run reached its --until-step or --max-minutes: every checkpoint is
    written, and the same command (with a later limit, or none) goes on from there."""


class MissingExtraError(OrchestrationError):
    """A command needs a part of the project that this installation lacks."""
