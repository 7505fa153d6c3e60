"""Bring up a real single-node SLURM for a test (root only; Debian's slurmd, slurmctld,
slurm-client and munge, which .ci/run installs), and stop every daemon we started by PID.

Config facts found on this machine: the node name and SlurmctldHost must be `hostname -s`;
a cgroup-free config works; munged runs as the munge user after /run/munge exists.
"""
from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import time
from pathlib import Path

CONF = """ClusterName=dshgs-test
SlurmctldHost={host}
SlurmUser=root
SlurmdUser=root
AuthType=auth/munge
StateSaveLocation={state}/ctld
SlurmdSpoolDir={state}/d
SlurmctldPidFile={state}/slurmctld.pid
SlurmdPidFile={state}/slurmd.pid
SlurmctldLogFile={state}/slurmctld.log
SlurmdLogFile={state}/slurmd.log
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
SelectType=select/cons_tres
SelectTypeParameters=CR_CPU
SchedulerType=sched/backfill
MpiDefault=none
ReturnToService=2
SlurmctldTimeout=30
SlurmdTimeout=30
GresTypes=gpu
NodeName={host} CPUs={cpus} RealMemory=8000 Gres=gpu:2 State=UNKNOWN
PartitionName=debug Nodes={host} Default=YES MaxTime=INFINITE State=UP
"""
GRES = "Name=gpu File=/dev/tty0\nName=gpu File=/dev/tty1\n"


def available() -> str | None:
    """None when a SLURM can be started here, else the reason it cannot."""
    if os.geteuid() != 0:
        return "needs root to start slurmctld/slurmd/munged"
    for b in ("slurmctld", "slurmd", "munged", "sbatch", "squeue"):
        if shutil.which(b) is None and not Path(f"/usr/sbin/{b}").exists():
            return f"{b} not installed (apt-get install --no-install-recommends slurmd slurmctld slurm-client munge)"
    if Path("/etc/slurm/slurm.conf").exists() and not Path("/etc/slurm/.dshgs-test").exists():
        return "/etc/slurm/slurm.conf exists and is not ours: refusing to touch a real cluster's config"
    return None


class LocalSlurm:
    def __init__(self, state: Path):
        self.state = Path(state)
        self.pids: list[int] = []

    def _pid(self, file: Path, timeout: float = 10) -> int | None:
        t = time.time() + timeout
        while time.time() < t:
            if file.exists() and file.read_text().strip():
                return int(file.read_text().split()[0])
            time.sleep(0.1)
        return None

    def start(self) -> "LocalSlurm":
        host = socket.gethostname().split(".")[0]
        for d in ("ctld", "d"):
            (self.state / d).mkdir(parents=True, exist_ok=True)
        Path("/etc/slurm").mkdir(exist_ok=True)
        Path("/etc/slurm/.dshgs-test").write_text("written by dshgs tests\n")
        Path("/etc/slurm/slurm.conf").write_text(CONF.format(host=host, state=self.state, cpus=os.cpu_count() or 2))
        Path("/etc/slurm/gres.conf").write_text(GRES)
        Path("/run/munge").mkdir(parents=True, exist_ok=True)
        shutil.chown("/run/munge", "munge", "munge")
        if subprocess.run(["pgrep", "-x", "munged"], capture_output=True).returncode != 0:
            subprocess.run(["runuser", "-u", "munge", "--", "/usr/sbin/munged"], check=True)
            pid = self._pid(Path("/run/munge/munged.pid"))
            if pid:
                self.pids.append(pid)
        subprocess.run(["/usr/sbin/slurmctld", "-i"], check=True)
        self.pids.append(self._pid(self.state / "slurmctld.pid"))
        subprocess.run(["/usr/sbin/slurmd"], check=True)
        self.pids.append(self._pid(self.state / "slurmd.pid"))
        t = time.time() + 30
        while time.time() < t:
            r = subprocess.run(["sinfo", "-h", "-o", "%t"], capture_output=True, text=True)
            if r.stdout.strip() in ("idle", "mix", "alloc"):
                return self
            time.sleep(0.3)
        raise RuntimeError(f"SLURM node never became idle: {r.stdout} {r.stderr}; see {self.state}")

    def stop(self) -> None:
        for pid in reversed([p for p in self.pids if p]):
            try:
                os.kill(pid, signal.SIGTERM)
            except ProcessLookupError:
                continue
            for _ in range(50):
                try:
                    os.kill(pid, 0)
                except ProcessLookupError:
                    break
                time.sleep(0.1)
            else:
                try:
                    os.kill(pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
        for f in ("slurm.conf", "gres.conf", ".dshgs-test"):
            Path("/etc/slurm", f).unlink(missing_ok=True)
