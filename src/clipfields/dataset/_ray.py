"""Labelling on a Ray cluster (the optional ``clipfields[ray]`` extra): :class:`RayConfig` and
the workers :func:`~clipfields.dataset.build_dataset` labels chunks with when it is given one.

Each worker is a Ray actor holding a :class:`~clipfields.dataset._chunks.ChunkLabeller`: it
opens the capture from its path (a filesystem every node sees), makes the label source and
loads CLIP once, then labels the chunks it is sent. The results come back through Ray's object
store and the builder writes them in chunk order through the same shard writer and resume
ledger as a build in one process, so the dataset is the same and a stopped build resumes,
with or without Ray. A worker that dies is started again by Ray (``RayConfig.max_restarts``)
and its chunks are retried: labelling a chunk is a pure function of its frames (every random
choice is seeded per frame), so a retried chunk gives the same result.

Ray is imported only here and only when a build asks for it (:func:`import_ray`); without it
the builder never loads this module's Ray parts.
"""

from __future__ import annotations

import logging
import math
import numbers
import os
import secrets
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path

from clipfields.dataset._chunks import ChunkJob, ChunkLabeller, ChunkResult, LabellerInfo
from clipfields.errors import ClipFieldsError, DatasetError, bad_option

#: The namespace of the workers' named actors (``label-TOKEN-K``).
NAMESPACE = "clipfields"
#: Chunks in flight or waiting to be written, per worker: one labelling, one queued on the
#: worker (so it starts the next chunk at once) or finished out of order.
DEPTH = 2


@dataclass
class RayConfig:
    """Where and how :func:`~clipfields.dataset.build_dataset` labels on Ray.

    Attributes:
        address: None: the Ray instance this process is already connected to, else a local
            one started for the build (``workers * num_cpus`` CPUs, no dashboard) and stopped
            after it; ``"auto"``, ``"HOST:6379"`` or ``"ray://HOST:10001"``: a running
            cluster (a head node started by ``ray start``, docs/ray.md), left running.
        workers: Ray actors labelling chunks, each with its own label source and CLIP,
            loaded once. A chunk is ``BuildConfig.frames_per_shard`` frames.
        num_cpus: CPUs each worker reserves (Ray gives it as many torch/OpenMP threads).
        num_gpus: GPUs each worker reserves; above 0 its models run on CUDA.
        max_restarts: times Ray starts a worker that died again (its unfinished chunks are
            retried on it); past that the build stops, keeping what it wrote.
        start_timeout: seconds to wait for the workers to start and load their models.
    """

    address: str | None = None
    workers: int = 2
    num_cpus: float = 1.0
    num_gpus: float = 0.0
    max_restarts: int = 3
    start_timeout: float = 600.0

    def check(self) -> None:
        """One :class:`ClipFieldsError` naming the first bad field."""
        if self.address is not None and (not isinstance(self.address, str)
                                         or not self.address.strip()):  # fmt: skip
            bad_option("RayConfig.address", self.address, "None or a cluster address")
        for name, lo in (("workers", 1), ("max_restarts", 0)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, numbers.Integral) or v < lo:
                bad_option(f"RayConfig.{name}", v, f"an integer >= {lo}")
        for name, want, ok in (
            ("num_cpus", "a number > 0", lambda v: v > 0),
            ("num_gpus", "a number >= 0", lambda v: v >= 0),
            ("start_timeout", "a number of seconds > 0", lambda v: v > 0),
        ):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, numbers.Real) or not ok(v):
                bad_option(f"RayConfig.{name}", v, want)

    @property
    def device(self) -> str:
        """The torch device of the workers' models."""
        return "cuda" if self.num_gpus > 0 else "cpu"


def import_ray():
    """The ``ray`` module, or one :class:`ClipFieldsError` saying how to install it."""
    try:
        import ray  # lazy: the optional extra, loaded only when a build asks for Ray
    except ImportError as e:
        raise ClipFieldsError(
            f"Ray is not installed ({e}); install the extra: pip install 'clipfields[ray]'"
        ) from None
    return ray


def connect(rc: RayConfig):
    """Connect to Ray as ``rc`` says: ``(ray, started)``, ``started`` True when this call
    connected (a local cluster it started, or a running cluster's address), so that
    :func:`disconnect` undoes it."""
    ray = import_ray()
    if ray.is_initialized():
        return ray, False
    quiet = dict(include_dashboard=False, logging_level=logging.WARNING, log_to_driver=True)
    try:
        if rc.address is None:
            ray.init(num_cpus=max(1, math.ceil(rc.workers * rc.num_cpus)), **quiet)
        else:
            ray.init(address=rc.address, **quiet)
    except ConnectionError as e:  # no cluster at that address
        raise ClipFieldsError(
            f"cannot reach the Ray cluster at RayConfig.address {rc.address!r} ({e}); start "
            "one with ray start (docs/ray.md)"
        ) from None
    return ray, True


def disconnect(ray, started: bool) -> None:
    """Undo :func:`connect` (a local cluster stops; a running cluster stays up)."""
    if started:
        ray.shutdown()


def task_result(ray, refs, timeout=None):
    """``ray.get(refs)`` with a worker's user error raised as itself (a
    :class:`ClipFieldsError` naming the file and frame, not Ray's wrapper and traceback)."""
    try:
        return ray.get(refs, timeout=timeout)
    except ray.exceptions.RayTaskError as e:
        cause = getattr(e, "cause", None)
        if isinstance(cause, ClipFieldsError):
            raise cause from None
        raise


def _first_line(e: BaseException) -> str:
    """The first line of an exception's message (Ray's run over many), or its type's name."""
    text = str(e).strip()
    return text.splitlines()[0] if text else type(e).__name__


class _Worker(ChunkLabeller):
    """The Ray actor: a :class:`ChunkLabeller` that also tells its process id."""

    def pid(self) -> int:
        return os.getpid()


class RayLabellers:
    """``RayConfig.workers`` Ray actors labelling one capture's chunks for a build.

    Args:
        rc: the cluster and the workers' resources.
        capture, config, scene_stride: as :class:`ChunkLabeller` takes them (``config`` with
            its voxel chosen).
    """

    def __init__(self, rc: RayConfig, capture, config, scene_stride: int):
        self.rc = rc
        self.ray, self._started = connect(rc)
        self.actors: list = []
        try:
            self._start(capture, config, scene_stride)
        except BaseException:
            self.close()
            raise

    def _start(self, capture, config, scene_stride: int) -> None:
        ray, rc = self.ray, self.rc
        have = ray.cluster_resources()
        for what, per in (("CPU", rc.num_cpus), ("GPU", rc.num_gpus)):
            if per > 0 and have.get(what, 0.0) + 1e-9 < per * rc.workers:
                field = "RayConfig.num_cpus" if what == "CPU" else "RayConfig.num_gpus"
                raise ClipFieldsError(
                    f"the Ray cluster has {have.get(what, 0.0):g} {what}s; RayConfig.workers "
                    f"{rc.workers} x {field} {per:g} need {per * rc.workers:g}"
                )
        actor = ray.remote(
            num_cpus=rc.num_cpus,
            num_gpus=rc.num_gpus,
            max_restarts=rc.max_restarts,
            max_task_retries=rc.max_restarts,
        )(_Worker)
        token = secrets.token_hex(4)
        self.names = [f"label-{token}-{k}" for k in range(rc.workers)]
        # an absolute path: the workers' working directory is not this process's
        path = str(Path(capture).resolve())
        self.actors = [
            actor.options(name=n, namespace=NAMESPACE).remote(
                path, config, scene_stride, device=rc.device
            )
            for n in self.names
        ]
        t0 = time.perf_counter()
        try:
            infos: list[LabellerInfo] = task_result(
                ray, [a.open.remote() for a in self.actors], timeout=rc.start_timeout
            )
        except ray.exceptions.RayActorError as e:  # a worker process died while it started
            raise DatasetError(
                f"a Ray worker died opening {path} and loading the models (out of memory? "
                f"each reserves RayConfig.num_cpus {rc.num_cpus:g}): {_first_line(e)}"
            ) from None
        except ray.exceptions.GetTimeoutError:
            raise ClipFieldsError(
                f"the {rc.workers} Ray workers did not start within RayConfig.start_timeout "
                f"{rc.start_timeout:g} s (is the cluster busy? each needs RayConfig.num_cpus "
                f"{rc.num_cpus:g} and RayConfig.num_gpus {rc.num_gpus:g})"
            ) from None
        self.seconds = time.perf_counter() - t0
        first = infos[0]
        for k, other in enumerate(infos[1:], 1):
            if (other.source, other.clip) != (first.source, first.clip):
                raise DatasetError(
                    f"Ray worker {k} made another label source or CLIP than worker 0 "
                    f"({other.source}, {other.clip} vs {first.source}, {first.clip}): install "
                    "the same clipfields and models on every node"
                )
        self.info = first
        self.pids = [i.pid for i in infos]

    def results(self, jobs: list[ChunkJob], bar=None):
        """Label ``jobs`` on the workers; yield their :class:`ChunkResult` in the order of
        ``jobs`` (each worker keeps :data:`DEPTH` chunks queued, finished ones wait for the
        chunks before them), updating ``bar`` by each chunk's frames."""
        ray, rc = self.ray, self.rc
        todo = deque(jobs)
        load = [0] * len(self.actors)
        pending: dict = {}  # ObjectRef -> (worker, job)
        ready: dict[int, ChunkResult] = {}
        window = DEPTH * len(self.actors)

        def fill():
            while todo and len(pending) + len(ready) < window:
                k = min(range(len(load)), key=load.__getitem__)
                job = todo.popleft()
                pending[self.actors[k].label.remote(job)] = (k, job)
                load[k] += 1

        fill()
        for job in jobs:
            while job.index not in ready:
                (ref,), _ = ray.wait(list(pending), num_returns=1)
                k, done = pending.pop(ref)
                load[k] -= 1
                try:
                    ready[done.index] = task_result(ray, ref)
                except ray.exceptions.RayActorError as e:
                    first = _first_line(e)
                    raise DatasetError(
                        f"Ray worker {k} died labelling frames {done.frame_ids[0]}.."
                        f"{done.frame_ids[-1]} and was not restarted (RayConfig.max_restarts "
                        f"{rc.max_restarts} used up): {first}; the chunks written so far are "
                        "kept, the same build resumes after them"
                    ) from None
                fill()
            res = ready.pop(job.index)
            if bar is not None:
                bar.update(len(res.frame_ids))
            yield res

    def restarted(self) -> int:
        """How many workers run in another process than the one they started in (Ray
        restarted them after they died)."""
        now = task_result(self.ray, [a.pid.remote() for a in self.actors])
        return sum(a != b for a, b in zip(self.pids, now, strict=True))

    def close(self) -> None:
        """Stop the workers, and the local cluster :func:`connect` started."""
        for a in self.actors:
            try:
                self.ray.kill(a, no_restart=True)
            except Exception:  # already gone
                pass
        self.actors = []
        disconnect(self.ray, self._started)
