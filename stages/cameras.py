"""The posed rig as later stages read it: sfm's `cameras.json`, or the manifest's own poses when
sfm was skipped because the manifest gives every camera's extrinsics.

Shared by the stages after sfm (a library module, not a stage: stages still meet only through
artifacts, this only reads them)."""

from __future__ import annotations

import json

from pipeline.errors import StageInputError
from pipeline.stage import StageContext


def posed_cameras(ctx: StageContext) -> dict:
    """`{"frame": {...}, "cameras": {id: {registered, width, height, fx, fy, cx, cy, distortion,
    R, t, center}}}` in the sfm stage's format (OpenCV conventions, world→camera R, t)."""
    sfm = ctx.upstream.get("sfm")
    if sfm is not None and sfm.available:
        return json.loads(sfm.artifact("cameras").read_text())
    manifest = ctx.capture.manifest
    if not all(c.extrinsics is not None for c in manifest.cameras):
        reason = f"sfm was {sfm.status}: {sfm.reason}" if sfm is not None else "no sfm stage"
        raise StageInputError(f"no camera poses: {reason}; run sfm or give cameras[].extrinsics in capture.yaml")
    intrinsics = {}
    calib = ctx.upstream.get("calibrate")
    if calib is not None and calib.available:
        intrinsics = json.loads(calib.artifact("intrinsics").read_text())["cameras"]
    cameras = {}
    for cam in manifest.cameras:
        if cam.intrinsics is not None:
            i = cam.intrinsics
            intr = {"fx": i.fx, "fy": i.fy, "cx": i.cx, "cy": i.cy,
                    "distortion": (list(i.distortion) + [0.0] * 5)[:5] if len(i.distortion) <= 5 else list(i.distortion)}
        elif cam.id in intrinsics:
            intr = {k: intrinsics[cam.id][k] for k in ("fx", "fy", "cx", "cy", "distortion")}
        else:
            raise StageInputError(f"capture.yaml: camera {cam.id!r} has extrinsics but no intrinsics and was not "
                                  "calibrated; give cameras[].intrinsics or board photos")
        R = cam.extrinsics.rotation_matrix()
        t = list(cam.extrinsics.t)
        center = [-sum(R[k][j] * t[k] for k in range(3)) for j in range(3)]
        cameras[cam.id] = {"registered": True, "width": cam.width, "height": cam.height, **intr,
                           "R": R, "t": t, "center": center}
    frame = {"kind": "stage", "metric": True, "description": "stage frame of the manifest (given extrinsics)"}
    return {"frame": frame, "cameras": cameras}
