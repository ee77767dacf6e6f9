"""The reference task's world in the Rerun timeline: the TCP and its path, the worker's COCO-17
skeleton as tracked, and the place target (the `hri-disassembly` view, which the reference
model names with `[model] view`; docs/timeline.md)."""

from __future__ import annotations

import numpy as np
import rerun as rr

from cep_supervisor.adapters.camera_skeleton.coco import BONES, NAMES
from cep_supervisor.service.timeline import PathView, Timeline


class HriView(PathView):
    def __init__(self, model=None) -> None:
        super().__init__()

    def setup(self, timeline: Timeline) -> None:
        timeline.rec.log(
            "/",
            rr.AnnotationContext(
                [
                    rr.ClassDescription(
                        info=rr.AnnotationInfo(id=0, label="worker"),
                        keypoint_annotations=[
                            rr.AnnotationInfo(id=i, label=name) for i, name in enumerate(NAMES)
                        ],
                        keypoint_connections=list(BONES),
                    )
                ]
            ),
            static=True,
        )

    def log(self, timeline: Timeline, base: str, step: int, t: float, fields: dict) -> None:
        self.point(timeline, base, step, t, "tcp", fields.get("tcp"), 0xFFA726FF, "path")
        keypoints = fields.get("keypoints")
        if keypoints is not None and np.shape(keypoints) == (17, 3):
            kp = np.asarray(keypoints, dtype=np.float64)
            seen = np.isfinite(kp).all(axis=1)
            entity = f"world/{base}/keypoints"
            timeline.style(entity, rr.Points3D.from_fields(radii=0.01, class_ids=0))
            timeline.add(entity, "points", step, t, (kp[seen], np.flatnonzero(seen)))
        target = fields.get("target")
        if target is not None and np.shape(target) == (2,) and np.isfinite(target).all():
            entity = f"world/{base}/target"
            timeline.style(
                entity, rr.Boxes3D.from_fields(half_sizes=[[0.02, 0.02, 0.02]], colors=0xE53935FF)
            )
            timeline.add(entity, "box", step, t, [float(target[0]), float(target[1]), 0.02])
