"""One progress abstraction for every long job: panel bar, status bar, console.

In the UI the panel draws WindowManager.prt_progress as a bar and the status bar
shows the text; in background mode progress goes to stdout every 10%.
"""
import sys
import time

import bpy


class Progress:
    def __init__(self, context, title):
        self.title = title
        self.wm = context.window_manager
        self.workspace = getattr(context, "workspace", None)
        self.background = bpy.app.background
        self._last_print = -1.0
        self._t0 = time.perf_counter()

    def update(self, fraction, text=""):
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
