"""A real single-node Slurm for the tests, started in a folder of its own and stopped by PID.

Debian's `slurm-wlm` and `munge` (.ci/run installs them): a slurm.conf for one node on
127.0.0.1, a munge key, and munged, slurmctld and slurmd run in the foreground as this user,
their sockets, state, spool, PID and log files all in the folder, on free ports. Commands find
the cluster through SLURM_CONF (``SingleNodeSlurm.env``); nothing under /etc is read or
written. ``start`` raises SlurmUnavailable, with the reason, where the programs are missing or
the node does not come up (a container without the privileges, say): the tests then skip.
"""

from __future__ import annotations

import getpass
import os
import shutil
import signal
import socket
import subprocess
import time
from collections.abc import Callable
from pathlib import Path

PROGRAMS = ("munged", "slurmctld", "slurmd", "sinfo", "sbatch", "squeue", "scancel")
PARTITION = "bench"
START_SECONDS = 60


class SlurmUnavailable(RuntimeError):
    """Slurm cannot run here; the message says why (a skip reason)."""


def _free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


class SingleNodeSlurm:
    """One controller and one node of ``cpus`` CPUs, partition ``bench`` (the default)."""

    def __init__(self, folder: Path, cpus: int | None = None) -> None:
        self.folder = Path(folder)
        self.cpus = cpus or len(os.sched_getaffinity(0))
        self.node = socket.gethostname().split(".")[0]
        self.conf = self.folder / "slurm.conf"
        self.munge_socket = self.folder / "munge" / "munge.socket"
        self._daemons: dict[str, subprocess.Popen] = {}
        self._outputs: list = []

    @property
    def env(self) -> dict[str, str]:
        """What a process needs to use this cluster (sinfo, sbatch and submitit read it)."""
        return {"SLURM_CONF": str(self.conf)}

    def start(self) -> None:
        missing = [name for name in PROGRAMS if shutil.which(name) is None
                   and not Path(f"/usr/sbin/{name}").exists()]
        if missing:
            raise SlurmUnavailable(f"Slurm is not installed ({', '.join(missing)} missing): "
                                   "apt-get install slurm-wlm munge")
        self._write_files()
        self._start("munged", [_program("munged"), "--foreground", "--force",
                               f"--socket={self.munge_socket}",
                               f"--key-file={self.folder / 'munge' / 'munge.key'}",
                               f"--pid-file={self.folder / 'munge' / 'munged.pid'}",
                               f"--seed-file={self.folder / 'munge' / 'munged.seed'}",
                               f"--log-file={self.folder / 'log' / 'munged.log'}"])
        self._wait_for(self.munge_socket.exists, "munged made no socket")
        self._start("slurmctld", [_program("slurmctld"), "-D", "-f", str(self.conf)])
        self._start("slurmd", [_program("slurmd"), "-D", "-f", str(self.conf), "-N", self.node])
        self._wait_for(self._node_idle, "the node did not come up idle in sinfo")

    def stop(self) -> None:
        """Cancel what is still queued or running, then end the daemons, slurmd first."""
        if "slurmctld" in self._daemons:
            self.command(["scancel", f"--partition={PARTITION}"], check=False)
        for name in ("slurmd", "slurmctld", "munged"):
            daemon = self._daemons.pop(name, None)
            if daemon is None:
                continue
            daemon.send_signal(signal.SIGTERM)
            try:
                daemon.wait(timeout=20)
            except subprocess.TimeoutExpired:
                daemon.kill()
                daemon.wait()
        for output in self._outputs:
            output.close()
        self._outputs.clear()

    def command(self, args: list[str], check: bool = True) -> subprocess.CompletedProcess:
        """A Slurm client command against this cluster."""
        done = subprocess.run(args, env={**os.environ, **self.env}, capture_output=True,
                              text=True, timeout=30)
        if check and done.returncode != 0:
            raise SlurmUnavailable(f"{' '.join(args)} failed: {done.stderr.strip()[:300]}")
        return done

    def log_tail(self, lines: int = 5) -> str:
        tails = []
        for log in sorted((self.folder / "log").glob("*.log")):
            text = log.read_text(errors="replace").strip().splitlines()[-lines:]
            tails.append(f"{log.name}: {' | '.join(text)}")
        return "; ".join(tails)

    def _write_files(self) -> None:
        for sub in ("munge", "state", "spool", "log", "run"):
            (self.folder / sub).mkdir(parents=True, exist_ok=True)
        (self.folder / "munge").chmod(0o700)
        key = self.folder / "munge" / "munge.key"
        key.write_bytes(os.urandom(1024))
        key.chmod(0o600)
        self.conf.write_text(self._slurm_conf())

    def _slurm_conf(self) -> str:
        user, folder = getpass.getuser(), self.folder
        return f"""\
# A one-node cluster for the tests (tests/slurm_cluster.py).
ClusterName=skillbench
SlurmctldHost={self.node}(127.0.0.1)
SlurmctldPort={_free_port()}
SlurmdPort={_free_port()}
SlurmUser={user}
SlurmdUser={user}
AuthType=auth/munge
CredType=cred/munge
AuthInfo=socket={self.munge_socket}
StateSaveLocation={folder}/state
SlurmdSpoolDir={folder}/spool
SlurmctldPidFile={folder}/run/slurmctld.pid
SlurmdPidFile={folder}/run/slurmd.pid
SlurmctldLogFile={folder}/log/slurmctld.log
SlurmdLogFile={folder}/log/slurmd.log
# No cgroups, accounting or MPI: what a container without systemd can run.
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
JobCompType=jobcomp/none
MpiDefault=none
SwitchType=switch/none
# CPUs, not whole cores, are allocated: one-CPU tasks run side by side.
SelectType=select/cons_tres
SelectTypeParameters=CR_CPU
SchedulerType=sched/backfill
SlurmdParameters=config_overrides
ReturnToService=2
SlurmctldTimeout=30
SlurmdTimeout=60
InactiveLimit=0
KillWait=5
MinJobAge=600
NodeName={self.node} NodeAddr=127.0.0.1 CPUs={self.cpus} State=UNKNOWN
PartitionName={PARTITION} Nodes={self.node} Default=YES MaxTime=INFINITE State=UP
"""

    def _start(self, name: str, args: list[str]) -> None:
        out = open(self.folder / "log" / f"{name}.out", "w")  # noqa: SIM115 (closed by stop)
        self._outputs.append(out)
        self._daemons[name] = subprocess.Popen(args, env={**os.environ, **self.env},
                                               stdout=out, stderr=subprocess.STDOUT,
                                               start_new_session=True)

    def _node_idle(self) -> bool:
        done = self.command(["sinfo", "--noheader", "--format=%T"], check=False)
        return done.returncode == 0 and done.stdout.split() == ["idle"]

    def _wait_for(self, ready: Callable[[], bool], what: str) -> None:
        deadline = time.monotonic() + START_SECONDS
        while time.monotonic() < deadline:
            dead = [name for name, daemon in self._daemons.items() if daemon.poll() is not None]
            if dead:
                raise SlurmUnavailable(f"{', '.join(dead)} exited at start: "
                                       f"{self._out_tail(dead[0])}; {self.log_tail()}")
            if ready():
                return
            time.sleep(0.5)
        raise SlurmUnavailable(f"{what} within {START_SECONDS} s: {self.log_tail()}")

    def _out_tail(self, name: str) -> str:
        path = self.folder / "log" / f"{name}.out"
        lines = path.read_text(errors="replace").strip().splitlines() if path.exists() else []
        return " | ".join(lines[-3:]) or "no output"


def _program(name: str) -> str:
    return shutil.which(name) or f"/usr/sbin/{name}"
