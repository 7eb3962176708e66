"""A Flamenco farm on loopback for tests and benchmarks: a headless Manager with the
prt-bake job type and Workers, all from the Flamenco binaries in
``<repo>/../shared/flamenco`` (copied, never written to), with the ``blender``
variable pointing at this Python and tests/farm_blender_standin.py.

    farm = Farm(folder)            # copies the binaries and the job type
    farm.start_manager()
    farm.start_workers(2)
    ...                            # farm.url, farm.manager (farm.submit.Manager)
    farm.stop()                    # ends every process it started, by its id
"""
import json
import os
import re
import shlex
import shutil
import signal
import socket
import subprocess
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)

from farm import submit  # noqa: E402  (stdlib only: no Blender needed)

FLAMENCO = os.path.join(os.path.dirname(ROOT), "shared", "flamenco")
BINARIES = ("flamenco-manager", "flamenco-worker")
STANDIN = os.path.join(ROOT, "tests", "farm_blender_standin.py")


def missing_binaries():
    """Why the farm cannot run here (None when it can)."""
    absent = [b for b in BINARIES if not os.path.isfile(os.path.join(FLAMENCO, b))]
    if absent:
        return (f"Flamenco binaries not found ({', '.join(absent)} in {FLAMENCO}): the farm tests "
                f"need Flamenco 3.9's flamenco-manager and flamenco-worker there")
    return None


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Farm:
    """A Manager and Workers in ``folder``; ``python`` runs the stand-in (the Python
    with bpy that the Workers' "Blender" is)."""

    def __init__(self, folder, python=sys.executable):
        self.folder = os.path.abspath(str(folder))
        self.shared = os.path.join(self.folder, "shared")
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}/"
        self.manager = submit.Manager(self.url, timeout=10.0)
        self.procs = []             # (name, Popen, log file), in start order
        os.makedirs(os.path.join(self.folder, "scripts"), exist_ok=True)
        os.makedirs(self.shared, exist_ok=True)
        for b in BINARIES:
            shutil.copy(os.path.join(FLAMENCO, b), os.path.join(self.folder, b))
            os.chmod(os.path.join(self.folder, b), 0o755)
        shutil.copy(submit.JOB_TYPE_FILE, os.path.join(self.folder, "scripts"))
        self._write_manager_config(python)

    def _write_manager_config(self, python):
        # JSON is YAML: every value quoted as JSON.
        variables = {"blender": python, "blenderArgs": f"{shlex.quote(STANDIN)} -b -y"}
        lines = ["_meta:", "  version: 3", "manager_name: prt-test-farm",
                 "database: flamenco-manager.sqlite", f"listen: 127.0.0.1:{self.port}",
                 "autodiscoverable: false",
                 f"local_manager_storage_path: {json.dumps(os.path.join(self.folder, 'local'))}",
                 f"shared_storage_path: {json.dumps(self.shared)}",
                 "shaman:", "  enabled: false", "task_timeout: 10m0s", "worker_timeout: 1m0s",
                 "blocklist_threshold: 3", "variables:"]
        for name, value in variables.items():
            lines += [f"  {name}:", "    values:", "      - platform: all", f"        value: {json.dumps(value)}"]
        with open(os.path.join(self.folder, "flamenco-manager.yaml"), "w") as f:
            f.write("\n".join(lines) + "\n")

    def _start(self, name, exe, cwd, env=None):
        log = open(os.path.join(cwd, f"{name}.log"), "w")
        proc = subprocess.Popen([exe], cwd=cwd, env=env or dict(os.environ), stdout=log,
                                stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, start_new_session=True)
        self.procs.append((name, proc, log))
        return proc

    def log(self, name):
        """The log of process ``name`` (manager, worker-0, ...), without its colours."""
        folder = self.folder if name == "manager" else os.path.join(self.folder, name)
        with open(os.path.join(folder, f"{name}.log"), errors="replace") as f:
            return re.sub(r"\x1b\[[0-9;]*m", "", f.read())

    def start_manager(self, timeout=30.0):
        proc = self._start("manager", os.path.join(self.folder, "flamenco-manager"), self.folder)
        end = time.monotonic() + timeout
        while True:
            try:
                return self.manager.version()
            except submit.FarmError:
                if proc.poll() is not None or time.monotonic() > end:
                    raise RuntimeError(f"the Manager did not start:\n{self.log('manager')[-3000:]}") from None
                time.sleep(0.2)

    def start_workers(self, count=2, timeout=30.0):
        """Start ``count`` Workers, each in its own folder, and wait until the
        Manager has them all awake."""
        names = []
        for i in range(len(self.workers()), len(self.workers()) + count):
            name = f"worker-{i}"
            cwd = os.path.join(self.folder, name)
            os.makedirs(cwd, exist_ok=True)
            with open(os.path.join(cwd, "flamenco-worker.yaml"), "w") as f:
                f.write(f"manager_url: {self.url}\ntask_types: [blender, misc, file-management]\n"
                        f"restart_exit_code: 0\n")
            env = dict(os.environ, FLAMENCO_HOME=os.path.join(cwd, "home"), FLAMENCO_WORKER_NAME=name)
            self._start(name, os.path.join(self.folder, "flamenco-worker"), cwd, env)
            names.append(name)
        end = time.monotonic() + timeout
        while True:
            awake = {w["name"] for w in self.manager.request("GET", "api/v3/worker-mgt/workers")["workers"]
                     if w["status"] == "awake"}
            if awake >= set(names):
                return names
            dead = [n for n, p, _ in self.procs if n in names and p.poll() is not None]
            if dead or time.monotonic() > end:
                logs = "\n".join(self.log(n)[-2000:] for n in (dead or names))
                raise RuntimeError(f"Workers {dead or names} did not come up:\n{logs}")
            time.sleep(0.3)

    def workers(self):
        return [n for n, _, _ in self.procs if n.startswith("worker-")]

    def pids(self):
        return {name: proc.pid for name, proc, _ in self.procs}

    def stop_worker(self, name, grace=15.0):
        """End Worker ``name`` (as stop does)."""
        self._end(next(entry for entry in self.procs if entry[0] == name), grace)

    def stop(self, grace=15.0):
        """End every process this farm started, Workers first. Returns the names of
        processes still running (none, normally)."""
        for entry in reversed(self.procs):
            self._end(entry, grace)
        return [name for name, proc, _ in self.procs if proc.poll() is None]

    @staticmethod
    def _end(entry, grace):
        """SIGTERM by the process's id (Flamenco signs off and stops), SIGKILL if it is
        still there after ``grace`` seconds, then whatever is left in its process
        group (a task's process)."""
        _, proc, log = entry
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(grace)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(5)
        try:
            os.killpg(proc.pid, signal.SIGKILL)     # its own group (start_new_session)
        except (ProcessLookupError, PermissionError):
            pass
        log.close()
