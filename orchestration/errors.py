"""The orchestration layer's exceptions: each message names the input and the fix."""


class OrchestrationError(Exception):
    """A process could not be started or a run folder cannot be used."""


class MissingExtraError(OrchestrationError):
    """A command needs a part of the project that this installation lacks."""
