"""The Ray engine of the batch loops: N actors, each one :class:`~m23d_infer.batch.PairWorker` (one Registrar).

``RayEngine(spec, workers=N)`` starts a local Ray instance (``ray.init(num_cpus=N)``) with N actors of one
CPU each and ``cores // N`` ONNX Runtime threads (N x threads <= cores); ``RayEngine(spec, address=ADDR)``
attaches to a running cluster instead (actors of ``threads`` CPUs each, as many as its CPUs allow unless
``workers`` says). Either way the inputs are paths the workers open themselves.

On a local instance each worker is pinned to its own ``cores // N`` cores (Linux), with OpenCV and OpenMP
threads to match, so that the workers do not compete for cores. Each actor runs one pair at a time; the
driver hands the next pair to whichever actor finished (Ray places the actors and moves the data; there is
no scheduler here). An actor whose process exits while it registers a pair is replaced by a fresh one and
the pair is tried once more (``max_attempts``); if that worker exits too, the pair comes back as
:class:`~m23d_infer.batch.WorkerLost` and the run goes on.
"""

from __future__ import annotations

import importlib.util
import logging
import os
import warnings
from collections import deque
from typing import Any, Iterator, Sequence

from m23d_infer.batch import PairWorker, RegistrarSpec, WorkerLost
from m23d_infer.errors import ConfigError, M23DError

_NO_RAY = "--workers/--address run on Ray, which is not installed: pip install 'm23d[scale]'"
#: Object store of a local instance: results are small JSON-able records, inputs are paths.
LOCAL_OBJECT_STORE_BYTES = 200 * 1024**2


def local_cores() -> int:
    """CPU cores this process may use (its affinity mask where the OS has one)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:
        return max(1, os.cpu_count() or 1)


def plan_threads(workers: int, cores: int, threads: int | None = None) -> int:
    """ORT intra-op threads per worker: ``threads`` if given, else ``cores // workers`` (at least 1)."""
    return int(threads) if threads is not None else max(1, cores // max(1, workers))


def _have_ray() -> bool:
    try:
        return importlib.util.find_spec("ray") is not None
    except ValueError:  # sys.modules["ray"] is None
        return False


def _import_ray():
    if not _have_ray():
        raise M23DError(_NO_RAY)
    try:
        import ray
    except ModuleNotFoundError as exc:
        if exc.name != "ray":
            raise
        raise M23DError(_NO_RAY) from None
    return ray


class RayEngine:
    """Runs :class:`~m23d_infer.batch.PairWorker` methods on Ray actors (see the module docstring).

    Args:
        spec: how each worker builds its Registrar (``num_threads`` is replaced by the planned threads).
        workers: number of actors (required without ``address``).
        address: a Ray cluster address (``auto``, ``HOST:6379``, ``ray://HOST:10001``); None: a local instance.
        threads: ORT threads per worker (default: ``spec.num_threads``, else ``cores // workers`` locally and
            1 on a cluster).
        max_attempts: tries of a pair whose worker process exits (a fresh worker each time).
        exit_on_ids: test hook, forwarded to every worker (its process exits on these ids).
        init_kwargs: extra ``ray.init`` arguments.
        start_timeout: seconds to wait for the workers to load their models.

    A Ray instance that is already running in this process (``ray.is_initialized()``) is used as it is and
    left running; one started here is shut down by :meth:`close`.
    """

    def __init__(
        self,
        spec: RegistrarSpec,
        workers: int | None = None,
        address: str | None = None,
        threads: int | None = None,
        max_attempts: int = 2,
        exit_on_ids: Sequence[str] = (),
        init_kwargs: dict | None = None,
        start_timeout: float = 600.0,
    ) -> None:
        if not _have_ray():  # before any output file is touched
            raise M23DError(_NO_RAY)
        if workers is None and address is None:
            raise ConfigError("RayEngine needs workers=N (a local Ray instance) or address=ADDR (a cluster)")
        if workers is not None and (isinstance(workers, bool) or int(workers) != workers or workers < 1):
            raise ConfigError(f"--workers must be an integer >= 1, got {workers!r}")
        if threads is not None and (isinstance(threads, bool) or int(threads) != threads or threads < 1):
            raise ConfigError(f"--threads must be an integer >= 1, got {threads!r}")
        self.spec, self.address = spec, address
        self.threads = threads if threads is not None else spec.num_threads
        self.workers = int(workers) if workers is not None else 0
        self.max_attempts = max(1, int(max_attempts))
        self.exit_on_ids = tuple(str(i) for i in exit_on_ids)
        self.init_kwargs = dict(init_kwargs or {})
        self.start_timeout = start_timeout
        self.replaced = 0
        self._actors: list = []
        self._slots: list = []  # the cores of each local worker (None: not pinned)
        self._owns_ray = False
        self._actor_cls = None
        self._spec_used = spec

    # ---- life cycle ----
    def start(self) -> None:
        """Start (or attach to) Ray and the actors, and wait until every one has loaded its model."""
        if self._actors:
            return
        ray = _import_ray()
        if not ray.is_initialized():
            kw: dict[str, Any] = {"include_dashboard": False, "logging_level": logging.WARNING, "log_to_driver": True}
            if self.address is None:
                kw.update(num_cpus=self.workers, object_store_memory=LOCAL_OBJECT_STORE_BYTES)
            else:
                kw.update(address=self.address)
                kw.pop("include_dashboard")
            kw.update(self.init_kwargs)
            try:
                with _worker_env(self._omp_threads()):
                    ray.init(**kw)
            except Exception as exc:  # e.g. the raylet did not come up in time on an overloaded machine
                try:
                    ray.shutdown()  # stops what did start
                except Exception:
                    pass
                where = "a local Ray instance" if self.address is None else f"the Ray cluster at {self.address}"
                raise M23DError(f"could not start {where}: {_last_line(exc)}") from None
            self._owns_ray = True
        try:
            self._start_actors(ray)
        except BaseException:
            self.close()
            raise

    def _omp_threads(self) -> int | None:
        """OpenMP threads of a local worker (Open3D's neighbour search): its share of the cores."""
        return None if self.address is not None else max(1, local_cores() // max(1, self.workers))

    def _start_actors(self, ray) -> None:
        self._slots = [None] * max(1, self.workers)
        if self.address is None:
            cores = local_cores()
            self._slots = _core_slots(self.workers)
            threads = plan_threads(self.workers, cores, self.threads)
            if self.workers * threads > cores:
                warnings.warn(
                    f"{self.workers} workers x {threads} threads exceed the {cores} cores: they will compete for them",
                    UserWarning,
                    stacklevel=3,
                )
            actor_cpus = 1
        else:
            threads = self.threads or 1
            actor_cpus = threads
            if not self.workers:
                self.workers = max(1, int(ray.cluster_resources().get("CPU", 1)) // threads)
        have = ray.cluster_resources().get("CPU", 0)
        if self.address is None and have < self.workers * actor_cpus:  # a Ray instance started before, too small
            raise ConfigError(
                f"the running Ray instance has {have:g} CPUs; {self.workers} workers need {self.workers * actor_cpus}"
            )
        self._spec_used = self.spec.with_threads(threads)
        self._actor_cls = ray.remote(num_cpus=actor_cpus, max_restarts=0, max_task_retries=0)(_RayWorker)
        self._actors = [self._new_actor(i) for i in range(self.workers)]
        try:
            ray.get([a.stats.remote() for a in self._actors], timeout=self.start_timeout)
        except ray.exceptions.GetTimeoutError:
            raise M23DError(
                f"the {self.workers} Ray workers did not start within {self.start_timeout:g} s "
                "(not enough CPUs in the cluster?)"
            ) from None
        except ray.exceptions.RayError as exc:
            raise M23DError(f"the Ray workers could not load the model: {_last_line(exc)}") from None

    def _new_actor(self, slot: int):
        cores = self._slots[slot] if slot < len(self._slots) else None
        return self._actor_cls.remote(self._spec_used, self.exit_on_ids, cores)

    def _replace(self, ray, dead):
        """A fresh actor for one whose process died (bounded, so a model that kills every worker stops the run)."""
        self.replaced += 1
        if self.replaced > 2 * self.workers + 8:
            raise M23DError(f"Ray workers keep dying ({self.replaced} replaced); the last pairs were not registered")
        try:
            ray.kill(dead, no_restart=True)
        except Exception:
            pass
        slot = self._actors.index(dead)
        fresh = self._new_actor(slot)
        self._actors[slot] = fresh
        return fresh

    def close(self) -> None:
        """Stop the actors, and the Ray instance if this engine started it."""
        try:
            import ray
        except ModuleNotFoundError:
            return
        if ray.is_initialized():
            for a in self._actors:
                try:
                    ray.kill(a, no_restart=True)
                except Exception:
                    pass
        self._actors = []
        if self._owns_ray and ray.is_initialized():
            ray.shutdown()
        self._owns_ray = False

    def __enter__(self) -> "RayEngine":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ---- work ----
    def run(self, method: str, tasks: Sequence[Any]) -> Iterator[tuple[int, Any]]:
        """Yield ``(task index, result)`` as the actors finish; every actor holds one task at a time."""
        self.start()
        ray = _import_ray()
        queue = deque(range(len(tasks)))
        tries = [0] * len(tasks)
        idle = list(self._actors)
        running: dict = {}  # ObjectRef -> (actor, task index)

        def fill() -> None:
            while idle and queue:
                actor, i = idle.pop(), queue.popleft()
                tries[i] += 1
                running[getattr(actor, method).remote(tasks[i])] = (actor, i)

        fill()
        while running:
            [ref], _ = ray.wait(list(running), num_returns=1)
            actor, i = running.pop(ref)
            try:
                result = ray.get(ref)
            except ray.exceptions.RayActorError as exc:  # the worker process exited during this pair
                actor = self._replace(ray, actor)
                if tries[i] < self.max_attempts:
                    queue.appendleft(i)
                    result = None
                else:
                    result = WorkerLost(
                        f"the worker process exited while registering this pair, {tries[i]} times ({_last_line(exc)})"
                    )
            idle.append(actor)
            fill()  # keep the workers busy before handing the result over
            if result is not None:
                yield i, result

    def call(self, method: str):
        """One actor's ``method()`` (e.g. ``model_record``)."""
        self.start()
        ray = _import_ray()
        return ray.get(getattr(self._actors[0], method).remote())

    def worker_stats(self) -> list[dict]:
        """:meth:`PairWorker.stats` of every live actor (pid, host, threads, pairs, memory)."""
        if not self._actors:
            return []
        ray = _import_ray()
        return ray.get([a.stats.remote() for a in self._actors])

    def describe(self) -> str:
        where = "local Ray" if self.address is None else f"Ray at {self.address}"
        return f"{where}, {self.workers} workers x {self._spec_used.num_threads} ORT threads"


class _RayWorker(PairWorker):
    """A :class:`PairWorker` in a Ray actor: on a local instance pinned to its own cores (``cores``), with
    OpenCV's threads to match, so that N workers on N x k cores do not compete for them."""

    def __init__(self, spec: RegistrarSpec, exit_on_ids: Sequence[str] = (), cores: Sequence[int] | None = None):
        if cores and hasattr(os, "sched_setaffinity"):
            try:
                os.sched_setaffinity(0, set(cores))
            except OSError:
                pass
        try:
            import cv2

            cv2.setNumThreads(len(cores) if cores else int(spec.num_threads or 1))
        except Exception:
            pass
        super().__init__(spec, exit_on_ids)


def _core_slots(workers: int) -> list[tuple[int, ...] | None]:
    """The cores of each local worker: an equal share of this process's cores, or None (no pinning) where
    the OS cannot pin or there are more workers than cores."""
    try:
        allowed = sorted(os.sched_getaffinity(0))
    except AttributeError:
        return [None] * workers
    share = len(allowed) // workers
    if share < 1:
        return [None] * workers
    return [tuple(allowed[i * share : (i + 1) * share]) for i in range(workers)]


class _worker_env:
    """``OMP_NUM_THREADS`` for the processes a local ``ray.init`` starts (unless the user set it)."""

    def __init__(self, threads: int | None) -> None:
        self.threads = threads

    def __enter__(self) -> None:
        self.set = self.threads is not None and "OMP_NUM_THREADS" not in os.environ
        if self.set:
            os.environ["OMP_NUM_THREADS"] = str(self.threads)

    def __exit__(self, *exc) -> None:
        if self.set:
            os.environ.pop("OMP_NUM_THREADS", None)


def _last_line(exc: BaseException) -> str:
    lines = [ln for ln in str(exc).strip().splitlines() if ln.strip()]
    return lines[-1][:300] if lines else type(exc).__name__
