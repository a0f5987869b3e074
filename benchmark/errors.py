"""The exception types the command line turns into a one-line message and an exit code."""


class BenchError(ValueError):
    """Bad input or a broken artefact: the message names the bad value and what is allowed."""

    exit_code = 2


class WorkerFailed(BenchError):
    """A worker process of `bench run --workers N` or `bench study --workers N` failed (raised,
    or was killed by a signal) after the input was accepted: the message names the worker, how
    it ended, its unit or trial and where its traceback was written."""

    exit_code = 1
