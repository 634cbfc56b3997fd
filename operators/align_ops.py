"""Align CADs: a modal operator over ``blender.align``; the pipeline runs off the main thread.

In the UI the work runs on a worker thread while a timer polls it, so Blender stays
responsive, shows the stage and a progress bar, and Esc (or the panel's Cancel) stops it.
The scene is only touched at the end, on the main thread, in one undo step. In background
mode (``blender -b``) no timer fires while a script runs, so the operator does the work
directly.
"""
from __future__ import annotations

import bpy

from ..blender import align
from ..core.pipeline import Cancelled
from .scene_ops import USER_ERRORS, _report_error

_RUNNING: dict = {}  # the one job in flight: {"job": AlignJob, "operator": op}


def _finish(op, context, job: align.AlignJob) -> set[str]:
    if job.error is not None:
        if isinstance(job.error, Cancelled):
            op.report({"WARNING"}, "Align CADs cancelled: the scene is unchanged")
            return {"CANCELLED"}
        if isinstance(job.error, USER_ERRORS):
            return _report_error(op, job.error)
        raise job.error
    props = context.scene.scan2cad
    try:
        placed = align.apply_result(context, job.inputs, job.result, props.colour_by_confidence, props.scan_display)
    except USER_ERRORS as e:
        return _report_error(op, e)
    seconds = sum(job.result.info["seconds"].values())
    op.report({"INFO"}, f"Placed {len(placed)} CAD models of {len(job.inputs.cads)} in {seconds:.0f} s")
    return {"FINISHED"}


class SCAN2CAD_OT_align(bpy.types.Operator):
    """Align the CAD models of the chosen source to the scan and place them in the "Scan2CAD Result" collection"""

    bl_idname = "scan2cad.align"
    bl_label = "Align CADs"
    bl_options = {"REGISTER", "UNDO"}

    _timer = None

    @classmethod
    def poll(cls, context):
        return "job" not in _RUNNING

    def _start(self, context):
        try:
            return align.AlignJob(align.gather_inputs(context))
        except USER_ERRORS as e:
            _report_error(self, e)
            return None

    def execute(self, context):
        """Synchronous: background mode, and Python calls from scripts."""
        job = self._start(context)
        if job is None:
            return {"CANCELLED"}
        try:
            job.run()
        except BaseException as e:  # reported like the threaded path's errors
            job.error = e
        return _finish(self, context, job)

    def invoke(self, context, event):
        if bpy.app.background:
            return self.execute(context)
        job = self._start(context)
        if job is None:
            return {"CANCELLED"}
        job.start()
        _RUNNING.update(job=job, operator=self)
        wm = context.window_manager
        self._timer = wm.event_timer_add(0.2, window=context.window)
        wm.progress_begin(0, 100)
        wm.modal_handler_add(self)
        return {"RUNNING_MODAL"}

    def modal(self, context, event):
        job: align.AlignJob = _RUNNING["job"]
        if event.type == "ESC":
            job.cancel()
        if event.type != "TIMER":
            return {"PASS_THROUGH"}
        context.window_manager.progress_update(int(100 * job.progress))
        context.workspace.status_text_set(f"Scan2CAD: {job.stage} ({100 * job.progress:.0f} %), Esc to cancel")
        if not job.done:
            return {"RUNNING_MODAL"}
        self._stop(context)
        return _finish(self, context, job)

    def cancel(self, context):
        if "job" in _RUNNING:
            _RUNNING["job"].cancel()
        self._stop(context)

    def _stop(self, context):
        wm = context.window_manager
        if self._timer is not None:
            wm.event_timer_remove(self._timer)
            self._timer = None
        wm.progress_end()
        context.workspace.status_text_set(None)
        _RUNNING.clear()


class SCAN2CAD_OT_cancel_align(bpy.types.Operator):
    """Stop the running Align CADs; the scene stays as it was"""

    bl_idname = "scan2cad.cancel_align"
    bl_label = "Cancel"

    @classmethod
    def poll(cls, context):
        return "job" in _RUNNING

    def execute(self, context):
        _RUNNING["job"].cancel()
        return {"FINISHED"}


def is_running() -> bool:
    return "job" in _RUNNING
