"""Errors a user can act on. The CLI prints their message on one line and exits non-zero; the API maps them to JSON."""


class VantageError(Exception):
    """A problem with the user's input or environment, with a message that says what is wrong and what to do."""

    exit_code = 2


class SceneError(VantageError):
    """A scene (or a capture to import) is missing, malformed or inconsistent."""


class Cancelled(VantageError):
    """A long job (e.g. a recommendation) was cancelled by its caller."""

    exit_code = 130


class UnreliablePoses(VantageError):
    """The camera poses failed the quality checks: a recommendation built on them would be built on wrong poses."""

    exit_code = 3
