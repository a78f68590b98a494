"""serve's recording: the session CSV of the loop, written by a thread (docs/formats.md, "Recordings of the loop").

Built on ``core.session.BackgroundWriter``: rows reach the OS every 20 ms (a killed server loses at most that),
the sidecar says ``incomplete`` until ``close`` finalises it (rows, sha256, complete), a failed write stops the
recording only (``failed``, and where it stopped in the log and the sidecar), a row whose model force is not
finite is written with 0 and ``FAULT_BIT`` in ``flags``, and every model hot swap is an event in the sidecar.
"""

from __future__ import annotations

from vascsim.core.session import FAULT_BIT, BackgroundWriter


def model_identity(model) -> dict:
    """The sidecar's record of a served model: ``model_sha256`` is the sha256 of the model file's bytes as
    loaded (what ``sha256sum model.json`` prints; null for a model that came from no file), ``model_file`` its
    path, ``model_content_sha256`` the file's own ``content_sha256`` field."""
    return {"model_sha256": getattr(model, "file_sha256", None), "model_file": getattr(model, "file", None),
            "model_content_sha256": getattr(model, "content_sha256", None)}


class Recorder(BackgroundWriter):
    """Session CSV written by a thread from a queue, so the loop never waits on the disk.

    ``force_N`` is the physical model force at the catheter (what ``vascsim calibrate`` fits);
    ``rendered_force_N`` the force sent to the hand (after haptic gains, clamp and slew limit). ``failed``:
    the recording stopped early (serve's exit code says so); ``failure``: ``{row, time_s, error}``."""

    COLUMNS = ["time_s", "depth_m", "angle_rad", "velocity_m_s", "force_N", "rendered_force_N", "drag_N", "shear_N",
               "contact_N", "segment", "flags"]

    def __init__(self, path: str, metadata: dict, overwrite: bool = False, log=None):
        super().__init__(path, self.COLUMNS, metadata, overwrite=overwrite, fault_flag=("flags", FAULT_BIT),
                         log=log)

    def swap(self, time_s: float, old_model, new_model) -> None:
        """Record a hot swap: from the next row on, ``new_model`` is served."""
        old, new = model_identity(old_model), model_identity(new_model)
        self.event(event="model_swap", time_s=float(time_s), old_model_sha256=old["model_sha256"],
                   new_model_sha256=new["model_sha256"], old_model_content_sha256=old["model_content_sha256"],
                   new_model_content_sha256=new["model_content_sha256"], model_file=new["model_file"])
