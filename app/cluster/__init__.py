"""Detection on a Ray cluster (`--ray auto|ADDRESS`; Ray is the optional extra `pip install 'mvboot[cluster]'`).

- `work`: what a worker gets (image paths, boxes, hands: `WorkItems`) and gives back (`Detections` arrays), the
  detector it loads once (`DetectorSpec`), and `DetectWorker`;
- `backends`: the backend interface and the grid adapter the loop's detection calls;
- `ray_pool`: `RayBackend`, a pool of actors with retries of a lost worker's chunk, and `connect`;
- `options`: the `--ray` flags and the per-model pools the commands hand the loop.

Only `ray_pool` imports Ray, and only when a pool is opened: without `--ray` nothing here needs it.
"""
