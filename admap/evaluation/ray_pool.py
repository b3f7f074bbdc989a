"""Frames on a Ray cluster: an actor pool, one runtime session per actor (optional extra ``ray``).

Each actor is a :class:`FrameWorker` holding one :class:`~admap.evaluation.frame_runner.FrameRunner`
(``threads`` backend threads, and as many Ray CPUs), so a worker runs exactly the code of the
single process and its records are the same bytes. Workers read the frames themselves: the
driver sends frame ids, the reader's paths and the model directory's path, never pixels, so
the dataset root and the model directory must be readable at the same paths on every node
(a shared filesystem or a mounted object store).

Faults: each actor keeps ``depth`` frames queued. An actor that dies (its process killed, its
node lost) loses only frames whose records have not come back; they go back to the front of
the queue and run on another worker, and a replacement actor is started while ``restarts``
last. A frame on which ``max_attempts`` workers died, or a pool with no worker left, stops the
run with a message; the frames already journaled are kept and a rerun resumes after them. A
frame that fails to read stops the run naming the frame, as in the single process (the
frames already running finish and are journaled first).
"""
from __future__ import annotations

import os
import sys
import time
from collections import Counter, deque
from dataclasses import replace

from admap.deploy.memory import peak_rss_mb
from admap.evaluation.frame_runner import FrameFailed, FrameJob, FrameRunner, worker_name


class RayEvalError(RuntimeError):
    """The Ray run cannot go on (no worker left, a worker cannot start); the journal keeps what finished."""


class FrameWorker:
    """The actor: one frame runner (one runtime session) in its own process."""

    def __init__(self, job: FrameJob):
        self.runner = FrameRunner(job)
        self.frames = 0

    def info(self) -> dict:
        return {"worker": worker_name(), "pid": os.getpid()}

    def run(self, fid: str) -> dict:
        try:
            record = self.runner.run(fid)
        except FrameFailed as exc:
            return {"id": fid, "failed": [exc.frame_id, exc.phase, exc.detail], "worker": worker_name()}
        self.frames += 1
        return record

    def stats(self) -> dict:
        return {"worker": worker_name(), "frames": self.frames, "peak_rss_mb": round(peak_rss_mb(), 1)}


def connect(address: str | None = None, object_store_mb: int = 512, num_cpus: int | None = None,
            log_to_driver: bool = True) -> bool:
    """Connect to the Ray cluster at ``address`` (``auto``, ``HOST:PORT``, ``ray://HOST:PORT``),
    or with no address start a local instance on 127.0.0.1 (no dashboard, a bounded object
    store). True when this call connected (the caller then calls ``ray.shutdown()``)."""
    local = address in (None, "", "local")
    if local:
        _loopback_only()
    try:
        import ray
    except ImportError:
        raise RayEvalError("--ray needs the optional extra: pip install 'admap[ray]'") from None
    if ray.is_initialized():
        return False
    if local:
        ray.init(num_cpus=num_cpus or os.cpu_count() or 1, object_store_memory=int(object_store_mb) * 2**20,
                 include_dashboard=False, _node_ip_address="127.0.0.1", log_to_driver=log_to_driver)
    else:
        ray.init(address=address, log_to_driver=log_to_driver)
    return True


def _loopback_only() -> None:
    """A local instance is one node that nothing else joins: Ray then takes 127.0.0.1 as the
    node address, and every server of the instance listens there (Ray's switch for machines it
    does not cluster; set for this process, the processes it starts, and a Ray already imported)."""
    os.environ[_SINGLE_NODE_ENV] = "0"
    constants = sys.modules.get("ray._private.ray_constants")
    if constants is not None:
        constants.ENABLE_RAY_CLUSTER = False


_SINGLE_NODE_ENV = "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"


class RayExecutor:
    """``execute(todo, job)`` for :func:`admap.evaluation.dataset_eval.evaluate_source` on the
    connected Ray cluster: ``workers`` actors (default: the cluster's CPUs over ``job.threads``),
    ``job.threads`` threads each (default 1). :meth:`summary` tells, after a run, the workers'
    frames and peak memory, the deaths, the frames retried and the driver's own time in Ray
    calls (submitting and fetching, not waiting)."""

    def __init__(self, workers: int | None = None, restarts: int = 2, depth: int = 2, max_attempts: int = 3,
                 start_timeout_s: float = 600.0):
        for name, value, low in (("workers", workers, 1), ("restarts", restarts, 0), ("depth", depth, 1),
                                 ("max_attempts", max_attempts, 1)):
            if value is not None and (not isinstance(value, int) or value < low):
                raise ValueError(f"{name}: expected an integer >= {low}, got {value!r}")
        self.workers, self.restarts, self.depth = workers, restarts, depth
        self.max_attempts, self.start_timeout_s = max_attempts, float(start_timeout_s)
        self._summary: dict = {}

    def summary(self) -> dict:
        return dict(self._summary)

    def __call__(self, todo: list[str], job: FrameJob):
        import ray

        self._summary = {"executor": "ray", "workers": [], "deaths": [], "retried": 0, "driver_s": 0.0}
        if not todo:
            return
        if not ray.is_initialized():
            raise RayEvalError("Ray is not connected (admap.evaluation.ray_pool.connect, or python -m "
                               "admap.evaluate --ray)")
        job = replace(job, threads=job.threads or 1)
        cpus = ray.cluster_resources().get("CPU", 0)
        n = self.workers or max(1, int(cpus // job.threads))
        n = min(n, len(todo))
        remote = ray.remote(FrameWorker).options(num_cpus=job.threads, max_restarts=0, max_task_retries=0)
        job_ref = ray.put(job)
        actors: dict[int, object] = {}
        names: dict[int, str] = {}
        for slot in range(n):
            actors[slot] = remote.remote(job_ref)
        self._summary["requested"] = {"workers": n, "threads": job.threads, "cluster_cpus": cpus}
        try:
            self._wait_started(ray, actors, names, cpus, job.threads)
            yield from self._loop(ray, todo, actors, names, remote, job_ref)
            self._collect_stats(ray, actors)
        finally:
            for actor in actors.values():
                ray.kill(actor)

    def _wait_started(self, ray, actors, names, cpus, threads) -> None:
        refs = {slot: a.info.remote() for slot, a in actors.items()}
        _ready, waiting = ray.wait(list(refs.values()), num_returns=len(refs), timeout=self.start_timeout_s)
        if waiting:
            raise RayEvalError(f"{len(waiting)} of {len(refs)} Ray workers did not start within "
                               f"{self.start_timeout_s:.0f} s (the cluster has {cpus:g} CPUs; each worker asks "
                               f"for {threads}: lower --workers or --threads)")
        for slot, ref in refs.items():
            try:
                names[slot] = ray.get(ref)["worker"]
            except ray.exceptions.RayActorError as exc:
                raise RayEvalError(f"a Ray worker could not start: {exc}") from None

    def _loop(self, ray, todo, actors, names, remote, job_ref):
        order = {fid: k for k, fid in enumerate(todo)}
        pending = deque(todo)
        inflight: dict[object, tuple[int, str]] = {}
        load = Counter()
        attempts = Counter()
        restarts_left = self.restarts
        failure = None
        next_slot = max(actors) + 1
        while True:
            t0 = time.perf_counter()
            if failure is None:
                for slot in sorted(actors):
                    while load[slot] < self.depth and pending:
                        fid = pending.popleft()
                        inflight[actors[slot].run.remote(fid)] = (slot, fid)
                        load[slot] += 1
            if not inflight:
                if failure is not None:
                    raise FrameFailed(*failure)
                return
            self._summary["driver_s"] += time.perf_counter() - t0
            (ref,), _ = ray.wait(list(inflight), num_returns=1)
            t0 = time.perf_counter()
            slot, fid = inflight.pop(ref)
            load[slot] -= 1
            try:
                record = ray.get(ref)
                self._summary["driver_s"] += time.perf_counter() - t0
            except (ray.exceptions.RayActorError, ray.exceptions.ActorUnavailableError) as exc:
                gone = [r for r, (s, _) in inflight.items() if s == slot]
                lost = [fid] + [inflight.pop(r)[1] for r in gone]
                load.pop(slot, None)
                actor = actors.pop(slot, None)
                if actor is not None:
                    ray.kill(actor)
                self._summary["deaths"].append({"worker": names.get(slot, f"slot {slot}"),
                                                "frames_lost": sorted(lost, key=order.get),
                                                "error": str(exc).splitlines()[0][:300]})
                for f in lost:
                    attempts[f] += 1
                    if attempts[f] >= self.max_attempts:
                        raise RayEvalError(f"frame {f}: {attempts[f]} Ray workers died while it was given to them "
                                           f"(last: {str(exc).splitlines()[0][:200]}); stopping. The frames that "
                                           "finished are in the journal: rerun the same command to resume") from None
                pending.extendleft(sorted(lost, key=order.get, reverse=True))
                self._summary["retried"] += len(lost)
                if restarts_left > 0:
                    restarts_left -= 1
                    actors[next_slot] = remote.remote(job_ref)
                    names[next_slot] = f"replacement {next_slot}"
                    next_slot += 1
                elif not actors:
                    raise RayEvalError(f"every Ray worker died (last: {names.get(slot, slot)}: "
                                       f"{str(exc).splitlines()[0][:200]}); {len(pending)} frames were not run. "
                                       "The frames that finished are in the journal: rerun the same command to "
                                       "resume") from None
                continue
            if "failed" in record:
                failure = failure or record["failed"]
                continue
            names[slot] = record.get("worker", names.get(slot))
            yield record

    def _collect_stats(self, ray, actors) -> None:
        refs = [a.stats.remote() for a in actors.values()]
        ready, _ = ray.wait(refs, num_returns=len(refs), timeout=60)
        for ref in ready:
            try:
                self._summary["workers"].append(ray.get(ref))
            except ray.exceptions.RayActorError:
                pass
