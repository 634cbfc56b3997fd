"""Align one CAD object from hand-marked keypoint pairs, and export such work as annotations.

Pairs are empties named ``CAD <n>`` (on the CAD object, where it sits now) and ``Scan <n>``
(the same point on the scan), matched by n. The active object is the CAD model; its new
``matrix_world`` is the CMA-ES pose of ``core.keypoint_alignment`` in its own local frame.
"""
from __future__ import annotations

import re

import bpy
import numpy as np

from ..blender import scene
from ..core.keypoint_alignment import align_from_pairs
from .scene_ops import USER_ERRORS, _report_error

_PAIR_NAME = re.compile(r"^(CAD|Scan) (\d+)$")


def marked_pairs(context) -> tuple[np.ndarray, np.ndarray, list[int]]:
    """World positions of the matched ``CAD n`` / ``Scan n`` empties, in order of n."""
    found: dict[str, dict[int, np.ndarray]] = {"CAD": {}, "Scan": {}}
    for obj in context.scene.objects:
        match = _PAIR_NAME.match(obj.name)
        if match and obj.type == "EMPTY":
            found[match.group(1)][int(match.group(2))] = np.array(obj.matrix_world.translation)
    numbers = sorted(set(found["CAD"]) & set(found["Scan"]))
    return (np.array([found["CAD"][n] for n in numbers]).reshape(-1, 3),
            np.array([found["Scan"][n] for n in numbers]).reshape(-1, 3), numbers)


class SCAN2CAD_OT_align_pairs(bpy.types.Operator):
    """Pose the active CAD object from keypoint pairs: empties named "CAD 1", "Scan 1", ... (at least 6 pairs)"""

    bl_idname = "scan2cad.align_pairs"
    bl_label = "Align from Keypoint Pairs"
    bl_options = {"REGISTER", "UNDO"}

    @classmethod
    def poll(cls, context):
        return context.active_object is not None and context.active_object.type == "MESH"

    def execute(self, context):
        obj = context.active_object
        cad_world, scan_world, numbers = marked_pairs(context)
        M = scene.matrix_world_array(obj)
        cad_local = (cad_world - M[:3, 3]) @ np.linalg.inv(M[:3, :3]).T
        try:
            fit = align_from_pairs(cad_local, scan_world)
        except USER_ERRORS as e:
            return _report_error(self, e)
        obj.matrix_world = scene.matrix_of(fit.pose.matrix())
        obj["scan2cad_keypoints_cad"] = cad_local.reshape(-1).tolist()
        obj["scan2cad_keypoints_scan"] = scan_world.reshape(-1).tolist()
        obj["scan2cad_pair_rms"] = fit.rms
        self.report({"INFO"}, f"Posed {obj.name} from {len(numbers)} pairs: {100 * fit.rms:.1f} cm RMS")
        return {"FINISHED"}
