"""Readers and writers for outside formats (pure: arrays and files in, arrays and files out).

- `calibration`: rig calibrations, CMU Panoptic JSON, anipose TOML and OpenCV JSON/YAML, read into a `Rig` and written.
- `glb`: animated hand skeletons as binary glTF through trimesh (animations added to trimesh's export tree).
- `panoptic`: Panoptic-style `hdHand3d/handRecon3D_hd{frame:08d}.json` per frame.
- `tracks`: compact NPZ and CSV of 3D hand tracks.
- `openpose`: OpenPose hand JSON (`people[].hand_right_keypoints_2d` ...).
- `coco`: COCO keypoints JSON with the hand skeleton.
- `jsonable`: JSON-safe copies of nested results with numpy values (the store's JSON columns, evaluation files).
"""
