"""Detection on Ray actors (`--ray auto|ADDRESS`): a pool of `DetectWorker` actors, each loading the detector once,
fed one chunk at a time; a chunk whose actor dies (a killed process, a lost node) goes to a fresh actor.

Ray is optional (`pip install 'mvboot[cluster]'`): it is imported only here, and only when a pool is opened.
"""

from __future__ import annotations

import logging
import os
import socket
from collections import deque
from collections.abc import Iterator
from urllib.parse import urlsplit

import numpy as np

from app.cluster.backends import DetectionBackend
from app.cluster.work import Detections, DetectorSpec, DetectWorker, WorkItems, split

log = logging.getLogger("mvboot.cluster")

CHUNK = 128  # images per actor call: small enough to rebalance and retry cheaply, large enough to hide the call
RETRIES = 3  # fresh actors one chunk may use up before the pass gives up
START_S = 300.0  # for actors to start and load the detector (busy nodes import torch slowly)
INSTALL = "pip install 'mvboot[cluster]'"
# The Ray instance `--ray auto` starts for itself: its node on the loopback, so its GCS, raylet and workers listen
# on 127.0.0.1 only, and no dashboard (a web server that runs jobs).
LOCAL_INIT = {"address": "local", "include_dashboard": False, "_node_ip_address": "127.0.0.1"}
SINGLE_MACHINE_ENV = "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"


class ClusterError(ValueError):
    """Ray is missing, its address does not answer, or workers keep dying; the message says what to do."""


def import_ray():
    try:
        import ray
    except ImportError:
        raise ClusterError(f"--ray: Ray is not installed here; install it with: {INSTALL}") from None
    return ray


def parse_address(address: str) -> tuple[str, int]:
    """(host, port) of a `--ray` address: `HOST:PORT` (the head's GCS, default port 6379) or `ray://HOST:PORT`
    (Ray Client, default 10001)."""
    text = address.strip()
    client = text.startswith("ray://")
    try:
        parts = urlsplit(text if client else f"//{text}")
        host, port = parts.hostname, parts.port
    except ValueError as exc:
        raise ClusterError(f"--ray {address}: not an address ({exc}); use auto, HOST:PORT or ray://HOST:PORT") from None
    if not host or parts.path or parts.query:
        raise ClusterError(f"--ray {address}: not an address; use auto, HOST:PORT or ray://HOST:PORT")
    return host, port or (10001 if client else 6379)


def check_reachable(address: str, timeout: float = 5.0) -> None:
    """ClusterError in one line when nothing accepts connections at the address (Ray itself would retry for
    minutes before saying so)."""
    host, port = parse_address(address)
    try:
        socket.create_connection((host, port), timeout=timeout).close()
    except OSError as exc:
        why = exc.strerror or type(exc).__name__
        raise ClusterError(f"--ray {address}: no Ray cluster answers at {host}:{port} ({why}); start one there with "
                           "`ray start --head`, or use --ray auto for a local instance") from None


def connect(address: str) -> bool:
    """Connect this process to Ray: `auto` joins the local instance (`ray start --head` on this machine) or starts
    one; anything else is a cluster's address. True when this call connected (and closing should disconnect)."""
    ray = import_ray()
    auto = address.strip() == "auto"
    if not auto:
        check_reachable(address)
    if ray.is_initialized():
        return False
    if auto:
        if _local_instance_running(ray):
            ray.init(include_dashboard=False)  # this machine's instance (`ray start --head`): joined as it is
        else:
            start_local(ray)
        return True
    try:
        ray.init(address=address.strip())
    except (ConnectionError, RuntimeError, TimeoutError) as exc:
        raise ClusterError(f"--ray {address}: could not join the cluster ({' '.join(str(exc).split())[:200]})") \
            from None
    return True


def _local_instance_running(ray) -> bool:
    """Whether a plain `ray.init()` would join an instance (RAY_ADDRESS, or `ray start --head` on this machine)
    rather than start one."""
    try:
        return ray._private.services.canonicalize_bootstrap_address(None) is not None
    except AttributeError:  # another Ray's internals: let Ray choose, as a plain ray.init() does
        log.warning("--ray auto: cannot tell whether a Ray instance runs here; the one Ray starts may listen "
                    "beyond the loopback")
        return True


def start_local(ray) -> None:
    """Start a Ray instance for this command alone, reachable from this machine only. On Linux Ray replaces a
    loopback node address by the machine's network one (and listens there) unless its single-machine mode is on
    (what it does on macOS and Windows), so that mode is on while the instance starts; its processes keep it."""
    # Ray's token authentication (on by default in Ray 2.61) refuses processes without the user's
    # ~/.ray/auth_token; say so when it is turned off.
    if os.environ.get("RAY_AUTH_MODE", "").lower() == "disabled":
        log.warning("RAY_AUTH_MODE=disabled: any process on this machine can join the Ray instance --ray auto "
                    "starts")
    constants = getattr(getattr(ray, "_private", None), "ray_constants", None)
    if not hasattr(constants, "ENABLE_RAY_CLUSTER"):  # another Ray's internals: the loopback address as given
        log.warning("--ray auto: this Ray has no single-machine switch; its instance may listen beyond the loopback")
        ray.init(**LOCAL_INIT)
        return
    saved_mode, saved_env = constants.ENABLE_RAY_CLUSTER, os.environ.get(SINGLE_MACHINE_ENV)
    constants.ENABLE_RAY_CLUSTER = False  # this process's Ray read the variable when it was imported
    os.environ[SINGLE_MACHINE_ENV] = "0"  # for the GCS, raylet and workers it starts
    try:
        ray.init(**LOCAL_INIT)
    finally:
        constants.ENABLE_RAY_CLUSTER = saved_mode
        if saved_env is None:
            os.environ.pop(SINGLE_MACHINE_ENV, None)
        else:
            os.environ[SINGLE_MACHINE_ENV] = saved_env


def check_workers_fit(workers: int, cpus: float = 1) -> None:
    """ClusterError when `workers` actors of `cpus` CPUs cannot all run on the connected cluster at once."""
    total = import_ray().cluster_resources().get("CPU", 0)
    if workers * cpus > total:
        raise ClusterError(f"--ray-workers {workers}: the Ray cluster has {total:g} CPUs, room for "
                           f"{int(total // cpus)} workers of {cpus:g} CPU")


class RayBackend(DetectionBackend):
    """`workers` DetectWorker actors of `cpus` CPUs each (default: as many as the cluster's CPUs allow); chunks of
    at most `chunk` images."""

    def __init__(self, spec: DetectorSpec, address: str | None = "auto", *, workers: int | None = None,
                 cpus: float = 1, chunk: int = CHUNK, retries: int = RETRIES, start_s: float = START_S):
        """`address` None: this process is connected to Ray already (`connect`), and stays so after `close`."""
        self.spec, self.chunk, self.retries, self.cpus, self.start_s = spec, int(chunk), int(retries), cpus, start_s
        self.actors: list = []
        self._owns_connection = connect(address) if address is not None else False
        self.ray = import_ray()
        self._actor_class = self.ray.remote(num_cpus=cpus, max_restarts=0)(DetectWorker)
        self.workers = int(workers) if workers else self._cluster_workers()
        self._check_fits()
        self.actors = [self._new_actor() for _ in range(self.workers)]
        self._check_ready(self.actors)

    def _cluster_workers(self) -> int:
        return max(1, int(self.ray.cluster_resources().get("CPU", 1) // self.cpus))

    def _check_fits(self) -> None:
        try:
            check_workers_fit(self.workers, self.cpus)
        except ClusterError:
            self.close()
            raise

    def _new_actor(self):
        return self._actor_class.remote(self.spec)

    def _check_ready(self, actors) -> None:
        """The detector's own error (a checkpoint that does not load, ...) when the actors could not open it;
        ClusterError when they do not start in time (the cluster's CPUs are held by others)."""
        refs = [a.ready.remote() for a in actors]
        _, late = self.ray.wait(refs, num_returns=len(refs), timeout=self.start_s)
        if late:
            free = self.ray.available_resources().get("CPU", 0)
            self.close()
            raise ClusterError(f"{len(late)} of {len(refs)} detection workers did not start within "
                               f"{self.start_s:g} s ({free:g} CPUs of the Ray cluster are free); use fewer "
                               "--ray-workers or free the cluster")
        for _, error in self.ray.get(refs):
            if error is not None:
                self.close()
                raise error

    def run(self, items: WorkItems) -> Iterator[tuple[np.ndarray, Detections]]:
        todo = deque((idx, 0) for idx in split(len(items), self.workers, self.chunk))
        idle = deque(self.actors)
        running: dict = {}
        while todo or running:
            while todo and idle:
                idx, tries = todo.popleft()
                actor = idle.popleft()
                running[actor.run.remote(items.take(idx))] = (actor, idx, tries)
            (ref,), _ = self.ray.wait(list(running), num_returns=1)
            actor, idx, tries = running.pop(ref)
            try:
                part = self.ray.get(ref)
            except self._lost_worker_errors() as exc:
                idle.append(self._replace(actor, idx, tries, items, exc))
                todo.appendleft((idx, tries + 1))
                continue
            except self.ray.exceptions.RayTaskError as exc:  # the detector's own error: the same as in process
                raise (exc.cause if isinstance(exc.cause, Exception) else exc) from None
            idle.append(actor)
            yield idx, part

    def _lost_worker_errors(self) -> tuple[type[BaseException], ...]:
        e = self.ray.exceptions
        return (e.RayActorError, e.ObjectLostError, e.WorkerCrashedError)

    def _replace(self, actor, idx: np.ndarray, tries: int, items: WorkItems, exc: BaseException):
        """A fresh actor in place of one that died while detecting chunk `idx` (which is retried on it)."""
        first = items.paths[int(idx[0])]
        if tries >= self.retries:
            raise ClusterError(f"the chunk of {len(idx)} images from {first} lost {tries + 1} workers "
                               f"({type(exc).__name__}); giving up") from None
        log.warning("a worker died on the chunk of %d images from %s (%s); retrying it on a fresh worker",
                    len(idx), first, type(exc).__name__)
        self.ray.kill(actor)
        fresh = self._new_actor()
        self._check_ready([fresh])
        self.actors[self.actors.index(actor)] = fresh
        return fresh

    def close(self) -> None:
        for a in self.actors:
            self.ray.kill(a)
        self.actors = []
        if self._owns_connection:
            self.ray.shutdown()
            self._owns_connection = False
