"""The bootstrapping loop (paper, Algorithm 1) over the store, one module per step:

- `detectors`: which model a round uses (id, name, checkpoint, pretrained) and the process's detector cache;
- `detect`: step a, every view of every frame with boxes from the body or the tracked 3D hand;
- `start`: steps b–d, triangulate per finger, filter, score and queue the N best (a round's start);
- `review`: verdicts without a person (the filters alone; a simulated reviewer on synthetic captures);
- `finish`: step e, labels T_{i+1}, training d_{i+1} on T0 ∪ T_{i+1}, blending with d0, the round's end;
- `shadow`: shadow mode on synthetic captures, measured against the renderer's truth;
- `mocap`, `video`: the same detectors and triangulation for motion capture and single videos;
- `common`: the loop's one error type and the store look-ups the steps share;
- `models_home`: where checkpoints live (the store's `models_dir` setting).

Every step is resumable and idempotent; long steps report `progress(stage, done, total)` (core.progress).
"""
