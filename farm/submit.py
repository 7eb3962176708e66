"""Submit a PRT bake to a Flamenco Manager (job type ``prt-bake``,
farm/flamenco/prt_bake.js) over its HTTP API, wait for it if asked, and say how it
ended.  ``prt farm-submit`` ends here (command_line/commands.py picks the file and the objects).

Standard library only (urllib), so it runs in any Blender and any Python, with or
without bpy.  The Manager's API (v3): ``POST /api/v3/jobs`` submits (the job type's
compileJob checks the settings; its message comes back as the refusal),
``GET /api/v3/jobs/ID`` and ``/api/v3/jobs/ID/tasks`` follow it, and
``GET /api/v3/tasks/ID/logtail`` has the end of a task's log.
"""
import json
import os
import platform
import re
import time
import urllib.error
import urllib.parse
import urllib.request

JOB_TYPE = "prt-bake"
#: The job type, shipped with the extension: the farm admin copies it into the
#: Manager's scripts/ folder (docs/farm.md).
JOB_TYPE_FILE = os.path.join(os.path.dirname(os.path.abspath(__file__)), "flamenco", "prt_bake.js")
#: Job statuses a job stays in: a wait ends there.
FINAL = ("completed", "failed", "canceled")
#: Lines of a failed task's log shown with the failure.
LOG_LINES = 12

# The JavaScript engine's position suffix on a compileJob error:
# "... at compileJob (prt_bake.js:61:11(42))".
_JS_POSITION = re.compile(r"\s+at [\w.$<>]+ \([^()\s]*:\d+:\d+(\(\d+\))?\)\s*$")


class FarmError(Exception):
    """The Manager cannot be reached, or refused; the message says which and why."""


class Refused(FarmError):
    """The Manager answered with an HTTP error: its ``code`` and message, ``detail``."""

    def __init__(self, message, code, detail):
        super().__init__(message)
        self.code, self.detail = code, detail


class Manager:
    """The few calls of a Flamenco Manager's HTTP API that a submitter needs."""

    def __init__(self, url, timeout=30.0):
        parsed = urllib.parse.urlparse(url if "://" in url else f"http://{url}")
        if parsed.scheme not in ("http", "https") or not parsed.netloc:
            raise FarmError(f"'{url}' is not a Manager URL (e.g. http://flamenco:8080/)")
        self.url = parsed.geturl().rstrip("/") + "/"
        self.timeout = timeout

    def request(self, method, path, body=None):
        """JSON (or text) of ``method path``; FarmError with the Manager's message."""
        data = None if body is None else json.dumps(body).encode("utf-8")
        req = urllib.request.Request(urllib.parse.urljoin(self.url, path), data=data, method=method,
                                     headers={"Content-Type": "application/json"})
        try:
            with urllib.request.urlopen(req, timeout=self.timeout) as resp:
                raw, kind = resp.read(), resp.headers.get_content_type()
        except urllib.error.HTTPError as exc:
            detail = _message(exc)
            raise Refused(f"the Manager at {self.url} answered {method} {path} with {exc.code}: {detail}",
                          exc.code, detail) from None
        except (urllib.error.URLError, OSError) as exc:
            raise FarmError(f"cannot reach the Flamenco Manager at {self.url} "
                            f"({getattr(exc, 'reason', exc)})") from None
        if not raw:
            return None
        if kind == "application/json":
            return json.loads(raw)
        return raw.decode("utf-8", "replace")

    def version(self):
        return self.request("GET", "api/v3/version")

    def submit(self, job):
        """Post a job; the Manager compiles it at once. Returns the job (its id, status,
        and the settings as compileJob recorded them)."""
        try:
            return self.request("POST", "api/v3/jobs", job)
        except Refused as exc:
            detail = exc.detail
            if "job type unknown" in detail.lower():
                detail = (f"it has no job type '{job['type']}': install {os.path.basename(JOB_TYPE_FILE)} "
                          f"(in the extension's farm/flamenco/ folder) into the Manager's scripts/ folder")
            raise FarmError(f"the Manager refused the job: {detail}") from None

    def job(self, job_id):
        return self.request("GET", f"api/v3/jobs/{job_id}")

    def tasks(self, job_id):
        return (self.request("GET", f"api/v3/jobs/{job_id}/tasks") or {}).get("tasks", [])

    def log_tail(self, task_id):
        return self.request("GET", f"api/v3/tasks/{task_id}/logtail") or ""

    def wait(self, job_id, timeout=None, poll=2.0, progress=None):
        """Poll until the job is completed, failed or canceled, or ``timeout`` seconds
        passed; returns the job as last seen. ``progress(job, tasks)`` is called
        whenever its status or its count of completed tasks changes."""
        end = None if timeout is None else time.monotonic() + timeout
        seen = None
        while True:
            job = self.job(job_id)
            tasks = self.tasks(job_id) if progress else []
            state = (job["status"], sum(t["status"] == "completed" for t in tasks))
            if progress and state != seen:
                progress(job, tasks)
                seen = state
            if job["status"] in FINAL or (end is not None and time.monotonic() >= end):
                return job
            time.sleep(poll if end is None else max(0.0, min(poll, end - time.monotonic())))


def _message(http_error):
    """The message of a Manager's error answer ({"code": .., "message": ..} or text)."""
    try:
        body = http_error.read().decode("utf-8", "replace")
    except OSError:
        body = ""
    try:
        body = json.loads(body).get("message", body)
    except (ValueError, AttributeError):
        pass
    return _JS_POSITION.sub("", str(body).strip()) or http_error.reason


def job_settings(blendfile, objects, shares=None, bake_args=None, output=None):
    """The prt-bake settings; those left as None are left out (the job type fills
    in its defaults: 8 shares, no further bake options, NAME_prt.blend beside the file)."""
    settings = {"blendfile": blendfile, "objects": objects, "shares": shares,
                "bake_args": bake_args, "output": output}
    return {k: v for k, v in settings.items() if v is not None}


def new_job(name, settings, priority=50, job_type=JOB_TYPE):
    """A job as ``POST /api/v3/jobs`` takes it."""
    return {"name": name, "type": job_type, "priority": int(priority),
            "submitter_platform": platform.system().lower(), "settings": settings, "metadata": {}}


def failed_tasks(manager, job_id, lines=LOG_LINES):
    """[(task, the last ``lines`` lines of its log)] of the job's failed tasks."""
    out = []
    for task in manager.tasks(job_id):
        if task["status"] == "failed":
            tail = manager.log_tail(task["id"]).rstrip().splitlines()[-lines:]
            out.append((task, tail))
    return out


def _progress_printer(out):
    def progress(job, tasks):
        done = sum(t["status"] == "completed" for t in tasks)
        out(f"job {job['id'][:8]}: {job['status']}, {done} of {len(tasks)} tasks completed")
    return progress


def _say(line):
    print(line, flush=True)     # at once, also into a pipe or a farm log


def run(manager_url, settings, name, priority=50, wait=False, timeout=None, poll=2.0, out=_say):
    """Submit; with ``wait``, follow the job to its end. Returns the exit code:
    0 submitted (or, waited for, completed), 1 failed, canceled or still running at
    the timeout. FarmError when the Manager cannot be reached or refuses."""
    manager = Manager(manager_url)
    job = manager.submit(new_job(name, settings, priority))
    s = job.get("settings", {})
    out(f"submitted job {job['id']} '{job['name']}' to {manager.url}: {s.get('shares')} shares "
        f"of {s.get('objects')}, then a merge into {s.get('output')}")
    out(f"  parts: {s.get('parts')}")
    if not wait:
        return 0
    job = manager.wait(job["id"], timeout=timeout, poll=poll, progress=_progress_printer(out))
    status = job["status"]
    if status == "completed":
        out(f"job {job['id']}: completed; saved {s.get('output')}")
        return 0
    if status not in FINAL:
        out(f"job {job['id']}: still {status} after {timeout:g} s; it goes on on the farm")
        return 1
    out(f"job {job['id']}: {status}" + (f" ({job['activity']})" if job.get("activity") else ""))
    for task, tail in failed_tasks(manager, job["id"]):
        worker = (task.get("worker") or {}).get("name") or "?"
        out(f"  task '{task['name']}' failed on worker {worker}; the end of its log:")
        for line in tail:
            out(f"    {line}")
    return 1
