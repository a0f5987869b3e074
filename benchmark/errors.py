"""The exception types the command line turns into a one-line message and an exit code."""


class BenchError(ValueError):
    """Bad input or a broken artefact: the message names the bad value and what is allowed."""

    exit_code = 2


class WorkerFailed(BenchError):
    """A worker process of `bench run --workers N` or `bench study --workers N` failed (raised,
    or was killed by a signal) after the input was accepted: the message names the worker, how
    it ended, its unit or trial and where its traceback was written."""

    exit_code = 1


class Terminated(SystemExit):
    """SIGTERM in the main process, raised where it lands: it unwinds like Ctrl-C (runs end
    KILLED, scratch files are removed) and the command line says so in one line."""

    def __init__(self, signum: int) -> None:
        super().__init__(128 + signum)
