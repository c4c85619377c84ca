"""A second renderer for held-out tests: triangle meshes (trimesh) drawn by a painter's rasteriser (OpenCV polygons),
its own hand proportions, motion, rig, skin, lighting, backgrounds and sensor. It shares no appearance code with
core/synth (only the camera model and the Panoptic calibration writer), so a detector that learned core/synth's
renders is measured on pictures it never saw the like of. Training never reads it. See docs/synth.md.
"""
