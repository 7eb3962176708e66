"""A bake on a Flamenco farm (the prt-bake job type, N shares on 2 Workers) against
the same bake in one process, as ratios measured in one run (prints only; no asserts).

The scene is bench_bake's seed-paper case (Suzanne subdivided twice over an 88x88
grid, 15,879 vertices, forest HDRI), order 5, --suns OFF, R rays per vertex.  The
farm is tests/flamenco_farm.py's: a Flamenco 3.9 Manager and 2 Workers on loopback,
whose "Blender" is tests/farm_blender_standin.py (`python cli.py`), so each task
starts Python and bpy, as Blender would start.

One process: `python cli.py bake paper.blend ...`, the whole command, measured before
and after the farm runs.  Farm: for each N, the job is submitted first and two fresh
Workers are started at once, then the time to the job's completion (the Workers' 3 s
before their first request included; an idle Worker, which asks every 20 s, is not
waited for).  Per task: its Blender time (the share or the merge, from the Workers'
logs) and the Workers' idle time between tasks.  The merged file is compared with the
one-process bake, byte for byte.

Run: .venv/bin/python benchmarks/bench_farm.py [--rays 1024] [--shares 2,4,8]
"""
import argparse
import os
import re
import shlex
import subprocess
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
sys.path.insert(0, HERE)
sys.path.insert(0, os.path.join(ROOT, "tests"))

import bench_bake  # noqa: E402
import flamenco_farm  # noqa: E402
from flamenco_farm import submit  # noqa: E402

OBJECTS = "Suzanne,Ground"
# The Workers' log: when a task's command started and ended.
_LOG = re.compile(r"^(\d{4}-\d\d-\d\dT\d\d:\d\d:\d\d)\S*\s+\S+\s+(starting task|command exited successfully)"
                  r".*?task=([0-9a-f-]{36})", re.M)


def one_process(blend, options, out):
    cmd = [sys.executable, os.path.join(ROOT, "cli.py"), "bake", blend, "--objects", OBJECTS, *options,
           "--output", out]
    la = os.getloadavg()[0]
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True)
    t = time.perf_counter() - t0
    if proc.returncode:
        raise SystemExit(f"one-process bake failed:\n{proc.stdout[-2000:]}\n{proc.stderr[-2000:]}")
    print(f"  one process: {t:6.1f} s (load average {la:.2f} before, {os.getloadavg()[0]:.2f} after)")
    return t


def task_times(farm, names):
    """{task id: (start, end)} in seconds (the Workers' logs, 1 s resolution)."""
    import datetime
    spans = {}
    for name in names:
        for stamp, what, task in _LOG.findall(farm.log(name)):
            t = datetime.datetime.fromisoformat(stamp).timestamp()
            spans.setdefault(task, [None, None])[0 if what == "starting task" else 1] = t
    return spans


def farm_run(farm, blend, options, shares, out, nv):
    settings = submit.job_settings(blend, OBJECTS, shares, shlex.join(options), out)
    job = farm.manager.submit(submit.new_job(f"bench {shares}", settings))
    la = os.getloadavg()[0]
    t0 = time.perf_counter()
    names = farm.start_workers(2)
    job = farm.manager.wait(job["id"], poll=0.5)
    t = time.perf_counter() - t0
    if job["status"] != "completed":
        raise SystemExit(f"farm job {job['status']}: {submit.failed_tasks(farm.manager, job['id'])}")
    spans = task_times(farm, names)
    tasks = farm.manager.tasks(job["id"])
    share = [spans[x["id"]][1] - spans[x["id"]][0] for x in tasks if x["name"].startswith("bake share")]
    merge = [spans[x["id"]][1] - spans[x["id"]][0] for x in tasks if x["name"].startswith("merge")][0]
    busy = sum(share) + merge
    parts = job["settings"]["parts"]
    size = sum(os.path.getsize(os.path.join(parts, f)) for f in os.listdir(parts))
    print(f"  {shares} shares on 2 Workers: {t:6.1f} s (load average {la:.2f} before, "
          f"{os.getloadavg()[0]:.2f} after); a share {min(share):.0f}-{max(share):.0f} s "
          f"({sum(share):.0f} s in all), "
          f"the merge {merge:.0f} s, Workers idle {2 * t - busy:.0f} s of {2 * t:.0f}; "
          f"parts {size / 1e6:.1f} MB ({size / nv:.0f} bytes per vertex)")
    for name in names:              # fresh Workers for the next run (see the docstring)
        farm.stop_worker(name)
    return t


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--rays", type=int, default=1024)
    ap.add_argument("--shares", default="2,4,8")
    a = ap.parse_args()
    reason = flamenco_farm.missing_binaries()
    if reason:
        raise SystemExit(reason)
    M = bench_bake.load()
    with tempfile.TemporaryDirectory(prefix="bench_farm_") as folder:
        run(M, folder, a.rays, [int(x) for x in a.shares.split(",")])


def run(M, folder, rays, shares):
    blend, nv = bench_bake.paper_file(M, folder)
    options = ["--order", str(bench_bake.ORDER), "--rays", str(rays), "--suns", "OFF"]
    print(f"== farm: {nv} vertices, order {bench_bake.ORDER}, {rays} rays, --suns OFF; "
          f"{os.cpu_count()} cores ==")
    base = [one_process(blend, options, os.path.join(folder, "one.blend"))]
    farm = flamenco_farm.Farm(os.path.join(folder, "farm"))
    results = {}
    try:
        farm.start_manager()
        for n in shares:
            out = os.path.join(folder, f"farm_{n}.blend")
            results[n] = (farm_run(farm, blend, options, n, out, nv), out)
    finally:
        farm.stop()
    base.append(one_process(blend, options, os.path.join(folder, "one_after.blend")))
    t1 = sum(base) / len(base)
    for n, (t, out) in results.items():
        same = bench_bake.same_bake(os.path.join(folder, "one.blend"), out)
        print(f"  {n} shares: speed-up {t1 / t:.2f}x against one process ({t1:.1f} s, the mean of "
              f"before and after); bit-identical: {same}")


if __name__ == "__main__":
    main()
