"""The skeleton-tracking feed (docs/skeleton.md): COCO-17 keypoints in the
robot frame, from the simulation's ground truth or a recorded file, with the faults of a real
tracker (noise, a slower camera, latency, dropped frames, low confidence, misidentification).

Modules: `feed` (the fault model, vectorised over environments), `recorded` (the JSON Lines
keypoint format), `relay` (the feed over Zenoh: `cep/<env>/skeleton`).
"""
