"""`--ray auto|ADDRESS` and `--ray-workers N` for the commands that detect (round start, bootstrap, mocap), and the
object they hand the loop: the actor pool of the model being detected with, opened on first use and reused across
captures and hands. Ray itself is imported only once `--ray` is given."""

from __future__ import annotations

import argparse
from contextlib import nullcontext

from app.commands.common import POSITIVE_INT


def add_ray_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--ray", default=None, metavar="auto|ADDRESS",
                        help="detect on Ray actors: auto (this machine's Ray instance; if none runs, one is started "
                             "for this command, listening on 127.0.0.1 only) or a cluster's HOST:PORT / "
                             "ray://HOST:PORT; images and models on storage every node sees "
                             "(needs pip install 'mvboot[cluster]')")
    parser.add_argument("--ray-workers", type=POSITIVE_INT, default=None, metavar="N",
                        help="detection actors, one CPU each (default: every CPU of the cluster)")


class RayDetection:
    """Connected on creation (so a bad address fails before any work); `for_model(model_row)` is the model's actor
    pool (the pool of another model is closed first: a round's detection uses one model); `close()` ends the actors
    and the connection this object opened."""

    def __init__(self, address: str, workers: int | None = None):
        from app.cluster.ray_pool import check_workers_fit, connect

        self.address, self.workers = address, workers
        self._owns_connection = connect(address)
        self._pool = None
        self._model_id: int | None = None
        if workers:
            try:
                check_workers_fit(workers)
            except ValueError:
                self.close()
                raise

    def for_model(self, model_row):
        from app.cluster.ray_pool import RayBackend
        from app.cluster.work import DetectorSpec

        if self._model_id != int(model_row.id):
            self._close_pool()
            self._pool = RayBackend(DetectorSpec.of_model(model_row), None, workers=self.workers)
            self._model_id = int(model_row.id)
        return self._pool

    def _close_pool(self) -> None:
        if self._pool is not None:
            self._pool.close()
        self._pool, self._model_id = None, None

    def close(self) -> None:
        self._close_pool()
        if self._owns_connection:
            from app.cluster.ray_pool import import_ray

            import_ray().shutdown()
            self._owns_connection = False

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def ray_detection(args: argparse.Namespace) -> RayDetection | nullcontext:
    """The `--ray` flags as a RayDetection to use in a `with` (without `--ray`: a context that gives None)."""
    address = getattr(args, "ray", None)
    if not address:
        return nullcontext(None)
    return RayDetection(address, getattr(args, "ray_workers", None))
