"""COCO-17 keypoints: their names and order, and a standing worker's pose.

Shared by the scripted episodes, the MuJoCo simulation's worker and the skeleton feed, so that
all three speak of the same 17 points in the same order (the model's field `keypoints`, [17][3]).
"""

from __future__ import annotations

import numpy as np

NAMES = (
    "nose",
    "left_eye",
    "right_eye",
    "left_ear",
    "right_ear",
    "left_shoulder",
    "right_shoulder",
    "left_elbow",
    "right_elbow",
    "left_wrist",
    "right_wrist",
    "left_hip",
    "right_hip",
    "left_knee",
    "right_knee",
    "left_ankle",
    "right_ankle",
)

# A worker standing at a table with the hands on it, in the worker's own frame: x forward, y to
# the worker's left, z up from the floor, metres; rows in the order of NAMES.
STANDING = np.array(
    [
        [0.10, 0.00, 1.60],
        [0.09, 0.03, 1.63],
        [0.09, -0.03, 1.63],
        [0.05, 0.07, 1.60],
        [0.05, -0.07, 1.60],
        [0.00, 0.19, 1.42],
        [0.00, -0.19, 1.42],
        [0.12, 0.24, 1.18],
        [0.12, -0.24, 1.18],
        [0.28, 0.18, 1.02],
        [0.28, -0.18, 1.02],
        [0.00, 0.12, 0.95],
        [0.00, -0.12, 0.95],
        [0.03, 0.12, 0.50],
        [0.03, -0.12, 0.50],
        [0.00, 0.12, 0.06],
        [0.00, -0.12, 0.06],
    ]
)
STANDING.setflags(write=False)

# The same worker walking: the arms hang by the body.
WALKING = STANDING.copy()
WALKING[7:11] = [
    [0.02, 0.22, 1.17],
    [0.02, -0.22, 1.17],
    [0.05, 0.23, 0.90],
    [0.05, -0.23, 0.90],
]  # elbows, wrists
WALKING.setflags(write=False)

# Bones between keypoints (indices into NAMES), for drawing a skeleton.
BONES = (
    (5, 6), (5, 7), (7, 9), (6, 8), (8, 10), (5, 11), (6, 12), (11, 12),
    (11, 13), (13, 15), (12, 14), (14, 16), (0, 1), (0, 2), (1, 3), (2, 4),
)  # fmt: skip
