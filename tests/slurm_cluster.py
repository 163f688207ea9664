"""A real one-node Slurm cluster in a temporary folder, for the tests of `benchmark/run.py --slurm`: Debian's munge,
slurmctld and slurmd, started by hand (as root, as in CI) on free ports and stopped afterwards. Clients find it
through the SLURM_CONF of the environment it returns."""

import contextlib
import os
import shutil
import signal
import socket
import subprocess
import time
from pathlib import Path

DAEMONS = ("munged", "slurmctld", "slurmd", "sbatch", "squeue", "sinfo")


def missing() -> str | None:
    """Why no cluster can be started here, or None."""
    absent = [name for name in DAEMONS if shutil.which(name) is None]
    if absent:
        packages = "slurmctld slurmd slurm-client munge"
        return f"Slurm is not installed ({', '.join(absent)} missing): apt-get install {packages}"
    if os.geteuid() != 0:
        return "starting slurmd by hand needs root"
    return None


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


SLURM_CONF = """\
ClusterName=prefppo-test
SlurmctldHost={host}
SlurmctldPort={ctld_port}
SlurmdPort={slurmd_port}
SlurmUser=root
SlurmdUser=root
AuthType=auth/munge
AuthInfo=socket={root}/munge.socket
CredType=cred/munge
StateSaveLocation={root}/state
SlurmdSpoolDir={root}/spool
SlurmctldPidFile={root}/slurmctld.pid
SlurmdPidFile={root}/slurmd.pid
SlurmctldLogFile={root}/slurmctld.log
SlurmdLogFile={root}/slurmd.log
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
SchedulerType=sched/backfill
SelectType=select/cons_tres
SelectTypeParameters=CR_Core
ReturnToService=2
MpiDefault=none
AccountingStorageType=accounting_storage/none
JobAcctGatherType=jobacct_gather/none
JobCompType=jobcomp/none
MinJobAge=600
NodeName={host} CPUs={cpus} State=UNKNOWN
PartitionName=debug Nodes={host} Default=YES MaxTime=INFINITE State=UP
"""


@contextlib.contextmanager
def one_node_cluster(root: Path):
    """Starts munged, slurmctld and slurmd under `root`; yields the environment for Slurm's clients."""
    root.mkdir(parents=True, exist_ok=True)
    for folder in ("state", "spool", "munge"):
        (root / folder).mkdir(exist_ok=True)
    key = root / "munge.key"
    key.write_bytes(os.urandom(128))
    key.chmod(0o600)
    host = socket.gethostname()
    conf = root / "slurm.conf"
    conf.write_text(
        SLURM_CONF.format(host=host, root=root, cpus=os.cpu_count(), ctld_port=free_port(), slurmd_port=free_port())
    )
    env = dict(os.environ, SLURM_CONF=str(conf))
    munge = [
        "munged", f"--socket={root}/munge.socket", f"--key-file={key}", f"--pid-file={root}/munged.pid",
        f"--log-file={root}/munged.log", f"--seed-file={root}/munged.seed", "--force",
    ]  # fmt: skip
    pid_files = [root / "slurmd.pid", root / "slurmctld.pid", root / "munged.pid"]
    try:
        subprocess.run(munge, check=True, capture_output=True, timeout=30)
        subprocess.run(["slurmctld", "-c", "-i"], env=env, check=True, capture_output=True, timeout=30)
        subprocess.run(["slurmd", "-c"], env=env, check=True, capture_output=True, timeout=30)
        deadline = time.time() + 60
        while time.time() < deadline:
            state = subprocess.run(["sinfo", "-h", "-o", "%t"], env=env, capture_output=True, text=True).stdout
            if state.strip() in ("idle", "mix", "alloc"):
                break
            time.sleep(0.5)
        else:
            log = (root / "slurmctld.log").read_text()[-2000:] if (root / "slurmctld.log").exists() else ""
            raise RuntimeError(f"the test cluster's node never came up: {state!r}\n{log}")
        yield env
    finally:
        for pid_file in pid_files:
            with contextlib.suppress(FileNotFoundError, ValueError, ProcessLookupError):
                os.kill(int(pid_file.read_text().split()[0]), signal.SIGTERM)
        time.sleep(1)
