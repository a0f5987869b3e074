"""The one exception type the command line turns into a one-line message and exit code 2."""


class BenchError(ValueError):
    """Bad input or a broken artefact: the message names the bad value and what is allowed."""
