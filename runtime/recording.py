"""serve's recording: the session CSV of the loop, written by a thread (docs/formats.md, "Recordings of the loop")."""

from __future__ import annotations

import queue
import sys
import threading

from vascsim.core.session import SessionWriter


class Recorder:
    """Session CSV written by a thread from a queue, so the loop never waits on the disk.

    ``force_N`` is the physical model force at the catheter (what ``vascsim calibrate`` fits);
    ``rendered_force_N`` the force sent to the hand (after haptic gains, clamp and slew limit)."""

    COLUMNS = ["time_s", "depth_m", "angle_rad", "velocity_m_s", "force_N", "rendered_force_N", "drag_N", "shear_N",
               "contact_N", "segment", "flags"]

    def __init__(self, path: str, metadata: dict, overwrite: bool = False, log=None):
        self.q: queue.SimpleQueue = queue.SimpleQueue()
        self.writer = SessionWriter(path, self.COLUMNS, metadata, overwrite=overwrite)
        self.log = log or (lambda s: print(s, file=sys.stderr, flush=True))
        self.failed = False
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def put(self, row) -> None:
        if not self.failed:
            self.q.put(row)

    def _run(self):
        try:
            while True:
                row = self.q.get()
                if row is None:
                    break
                self.writer.write_row(row)
            self.writer.close()
        except Exception as e:  # a full disk must not stop the loop; say so once
            self.failed = True
            self.log(f"serve: recording stopped: {type(e).__name__}: {e}")

    def close(self):
        self.q.put(None)
        self.thread.join(timeout=5)
