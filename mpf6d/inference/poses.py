"""What inference returns: one :class:`ObjectPose` per object found in a frame (numpy, float64, metres)."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class ObjectPose:
    """One object found in a frame, with its estimated pose.

    Attributes:
        obj_id: the dataset's object id; name: its name (from the checkpoint).
        R: ``(3, 3)`` float64 rotation model → camera.
        t: ``(3,)`` float64 translation model → camera, **metres**.
        confidence: the network's confidence of the chosen point, in (0, 1).
        mask: ``(H, W)`` bool post-processed predicted mask at the frame's resolution.
        box: the mask's box ``(x, y, w, h)`` in pixels.
    """

    obj_id: int
    name: str
    R: np.ndarray
    t: np.ndarray
    confidence: float
    mask: np.ndarray = field(repr=False)
    box: tuple[int, int, int, int] = (0, 0, 0, 0)

    @property
    def pose(self) -> np.ndarray:
        """Homogeneous ``(4, 4)`` pose model → camera (translation in metres)."""
        from mpf6d.geometry.numpy import pose_to_matrix

        return pose_to_matrix(self.R, self.t)

    def to_dict(self) -> dict:
        """JSON-ready: obj_id, name, confidence, R (row-major 3×3), t (m), pose (4×4), box, mask pixels."""
        return {"obj_id": int(self.obj_id), "name": self.name, "confidence": float(self.confidence),
                "R": self.R.tolist(), "t": self.t.tolist(), "pose": self.pose.tolist(),
                "box_xywh": [int(v) for v in self.box], "mask_pixels": int(self.mask.sum())}
