"""The one exception type the CLI turns into a single clear line and a non-zero exit."""


class DqnRobotError(Exception):
    """A user-facing problem: bad input, a missing run, a corrupt file.

    The message must name the problem in one line (the CLI prints ``error: <message>``).
    """
