"""One progress abstraction for every long job: panel bar, status bar, console.

In the UI the panel draws WindowManager.prt_progress as a bar and the status bar
shows the text; in background mode progress goes to stdout every 10%.

A ``Range`` is a part [start, stop] of a job's progress: a fraction of it maps to
the whole (``at``), and it splits into sub-ranges, nested as deep as wanted::

    with Progress(context, "PRT bake") as progress:       # end() on the way out
        with progress.range(0.2, 0.8) as sub:
            sub.update(0.5, "half way")                    # shows 50%

The bake job (bake/job.py) hands each pass the Range of its object and the
pass yields ``range.at(its own fraction)``; a bare ``Range()`` shows nothing.
"""
import sys
import time

import bpy


class Range:
    """Fractions of [start, stop] of the whole; ``update`` shows them through the
    Progress it belongs to (none for a bare Range)."""

    def __init__(self, start=0.0, stop=1.0, root=None):
        self.start, self.stop = float(start), float(stop)
        self.root = root

    def at(self, fraction):
        """This range's ``fraction`` as a fraction of the whole."""
        return self.start + fraction * (self.stop - self.start)

    def range(self, start, stop):
        """The sub-range [start, stop] of this range (fractions of it)."""
        return Range(self.at(start), self.at(stop), self.root)

    def update(self, fraction, text=""):
        if self.root is not None:
            self.root.show(self.at(fraction), text)

    def follow(self, steps):
        """Show every (fraction, text) of a step generator (BakeJob.steps) in this
        range, to its end; returns the generator's return value."""
        while True:
            try:
                fraction, text = next(steps)
            except StopIteration as stop:
                return stop.value
            self.update(fraction, text)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False


class Progress(Range):
    def __init__(self, context, title):
        super().__init__(root=self)
        self.title = title
        self.wm = context.window_manager
        self.workspace = getattr(context, "workspace", None)
        self.background = bpy.app.background
        self._last_print = -1.0
        self._t0 = time.perf_counter()

    def show(self, fraction, text=""):
        fraction = min(max(float(fraction), 0.0), 1.0)
        msg = f"{self.title}: {text} ({fraction:.0%})" if text else f"{self.title} ({fraction:.0%})"
        if self.wm is not None and hasattr(self.wm, "prt_progress"):
            self.wm.prt_progress = fraction
            self.wm.prt_progress_text = msg
        if self.background:
            if fraction - self._last_print >= 0.1 or fraction >= 1.0 and self._last_print < 1.0:
                self._last_print = fraction
                print(msg, file=sys.stdout, flush=True)
        elif self.workspace is not None:
            self.workspace.status_text_set(msg + "   Esc: cancel")

    def end(self):
        if self.wm is not None and hasattr(self.wm, "prt_progress"):
            self.wm.prt_progress = 0.0
            self.wm.prt_progress_text = ""
        if not self.background and self.workspace is not None:
            self.workspace.status_text_set(None)

    def __exit__(self, *exc):
        self.end()
        return False
