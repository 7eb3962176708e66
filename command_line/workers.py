"""The worker processes of `prt bake --workers W`: how the shares are split between
this process and its workers (split_shares), a worker's command line
(worker_command) and the processes (Workers).

Imports no bpy and nothing of the extension but bake/settings.py: ``python cli.py``
starts the workers before it imports bpy (parser.start_workers_early).
"""
import os
import sys

from ..bake import settings as bake_settings

#: Seconds a worker process needs before it casts its first ray (Python, bpy, the
#: file, the world and the BVH; measured 1.5-2.5 s here), and a bake's cost per ray:
#: only used to give this process, which starts at once, a larger share.
WORKER_STARTUP_SECONDS = 2.0
SECONDS_PER_RAY = 2.0e-6
SHARES_PER_WORKER = 16


def split_shares(workers, vertices, rays, startup=WORKER_STARTUP_SECONDS):
    """(shares of this process, [shares of each worker process], N): N = 16 per
    process; this process, which is ``startup`` seconds ahead of its workers, takes
    enough more that all should finish together (an even split for 0). Each
    process's shares are spread over 0..N-1."""
    count = SHARES_PER_WORKER * workers
    work = max(vertices * rays * SECONDS_PER_RAY, 1e-9)
    others = workers - 1
    # own: p T = s + (1 - p) T / others  ->  p = (s + T / others) / (T + T / others)
    p = (startup + work / others) / (work + work / others)
    own = int(round(min(max(p, 1.0 / workers), 0.9) * count))
    own = min(max(own, 1), count - others)
    # Spread evenly over 0..N-1 (every other share for an even split of two): shares
    # next to each other hold neighbouring blocks, so interleaving evens out their cost.
    mine = [k * count // own for k in range(own)]
    rest = sorted(set(range(count)) - set(mine))
    per = [rest[i::others] for i in range(others)]
    return mine, per, count


def worker_command(blend, args, indices, count, part, binary=None):
    """The command line of one worker process: `bake BLEND --chunk I,J,../N --chunk-out
    PART` with this bake's settings, run the way this process runs (``binary``: the
    Blender binary, or "" for the bpy module with this checkout's cli.py; default: as
    bpy says)."""
    if binary is None:
        import bpy
        binary = getattr(bpy.app, "binary_path", "") or ""
    if binary and os.path.basename(binary).lower().startswith("blender"):
        head = [binary, "--background", blend, "--command", "prt"]
        file_args = []
    else:
        head = [sys.executable, os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "cli.py")]
        file_args = [blend]
    objects = getattr(args, "worker_objects", None)   # as this process resolved them, or
    if objects is None and args.objects:               # as given (the selection is the file's)
        objects = [n.strip() for n in args.objects.split(",") if n.strip()]
    return head + ["bake"] + file_args + bake_settings.cli_arguments(args) + (
        ["--objects", ",".join(objects)] if objects else []) + [
        "--chunk", f"{','.join(str(int(i)) for i in indices)}/{count}", "--chunk-out", part]


class Workers:
    """The W - 1 worker processes of `bake --workers W`, each baking its shares into a
    part file in a temporary folder; ``own`` are this process's shares of ``count``.
    ``scene_copy``: True when ``blend`` is a copy of the scene saved for the workers
    (in a folder of its own, removed with them), False when it is the user's file."""

    def __init__(self, blend, args, workers, own, theirs, count, binary=None, scene_copy=False):
        import subprocess
        import tempfile
        self.folder = tempfile.mkdtemp(prefix="prt_workers_")
        self.blend, self.scene_copy = blend, scene_copy
        self.own, self.count = own, count
        self.parts = [os.path.join(self.folder, f"part_{i}.npz") for i in range(workers)]
        self.procs = []
        for i in range(1, workers):
            log = open(os.path.join(self.folder, f"worker_{i}.log"), "w")
            cmd = worker_command(blend, args, theirs[i - 1], count, self.parts[i], binary)
            self.procs.append((subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT,
                                                env=dict(os.environ)), log, i))

    def wait(self):
        """Wait for every worker; the messages (with their logs) of those that failed.
        (No exception here: an early Workers is made by the script's copy of this
        module, cli.py's, not the extension's.)"""
        failed = []
        for proc, log, i in self.procs:
            proc.wait()
            log.close()
            if proc.returncode != 0:
                with open(os.path.join(self.folder, f"worker_{i}.log")) as f:
                    failed.append(f"worker {i}/{len(self.parts)} exited with {proc.returncode}:\n"
                                  f"{f.read()[-4000:]}")
        return failed

    def close(self):
        """Stop any worker still running and remove the folder (and the scene copy)."""
        import shutil
        for proc, log, _ in self.procs:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
            if not log.closed:
                log.close()
        shutil.rmtree(self.folder, ignore_errors=True)
        if self.scene_copy:
            shutil.rmtree(os.path.dirname(self.blend), ignore_errors=True)
