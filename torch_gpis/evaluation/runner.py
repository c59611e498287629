"""Run many episodes on worker processes (local) or Ray, resumably.

A *batch function* is named by ``"module:function"`` so that spawned processes and Ray workers
import it themselves; it takes a list of episode dicts (:meth:`EpisodeSpec.to_dict`) and returns
one result dict per episode, in order, each with at least ``"success"`` (bool), and, with
``record_data``, the episode's arrays under ``"_arrays"``, which the runner writes to a sidecar
(:mod:`torch_gpis.evaluation.episode_data`). Per-episode failures (a simulator that dies, an
object thrown off the table) are the batch function's to record.

Two ways to feed it:

- **Queues** (a batch function with the keywords ``slots`` and ``on_result``, as the grasp
  episodes' :func:`torch_gpis.sim.batch.run_episode_records`): every worker gets its whole
  queue (its share of the episodes of one ``group_key`` value) and steps ``batch_size`` of them
  at a time, continuously batched (docs/episodes.md#continuous-batching); each record comes back
  and is written as soon as its episode ends. A queue that crashes its worker, raises or runs
  past ``timeout`` per ``batch_size`` episodes loses only its unfinished episodes: they are
  retried (as a new queue) ``retries`` times and then recorded as failed with the reason. On
  Ray the records stream back through a Ray queue in the same way, and queues hold at most
  ``4 * batch_size`` episodes (smaller shares balance a cluster's nodes).
- **Batches** (any other batch function): chunks of ``batch_size`` episodes, one call each,
  retried and recorded as failed as a whole.

Work is formed in spec order from the episodes still missing, so a resumed run may group
differently: the batch function must make each episode's outcome independent of its batch
mates (true for independent simulators and a row-wise batched controller).
"""

from __future__ import annotations

import importlib
import inspect
import math
import os
import socket
import time
from collections.abc import Callable, Iterator
from concurrent.futures import TimeoutError as FutureTimeout
from pathlib import Path

from torch_gpis._optional import require
from torch_gpis.errors import InputDataError
from torch_gpis.evaluation.episode_data import prune, write_batch
from torch_gpis.evaluation.results import ResultsFile
from torch_gpis.evaluation.specs import EpisodeSpec

RESULTS_NAME = "episodes.jsonl"


def load_function(path: str) -> Callable:
    """Import ``"package.module:function"``."""
    if ":" not in path:
        raise InputDataError(f"`batch_fn` must be 'module:function', got {path!r}")
    mod, name = path.split(":", 1)
    try:
        return getattr(importlib.import_module(mod), name)
    except (ImportError, AttributeError) as exc:
        raise InputDataError(f"cannot import batch function {path!r}: {exc}") from exc


def run_batch(batch_fn: str, episodes: list[dict], options: dict | None = None) -> list[dict]:
    """Worker entry point: run one batch and check the batch function's answer.

    ``options`` are keyword arguments of the batch function (e.g. ``record_data=True``).

    Torch runs single-threaded in every worker, on both backends (Ray sets that for its
    workers anyway): W workers then share the cores without oversubscription, and the same
    reduction order on both backends keeps contact-rich episodes bit-identical.
    """
    import torch

    torch.set_num_threads(1)
    t = time.perf_counter()
    results = load_function(batch_fn)(episodes, **(options or {}))
    if len(results) != len(episodes):
        raise RuntimeError(f"batch function returned {len(results)} results for {len(episodes)}")
    wall = time.perf_counter() - t
    worker = f"{socket.gethostname()}:{os.getpid()}"
    out = []
    for ep, res in zip(episodes, results, strict=True):
        if "success" not in res:
            raise RuntimeError("batch function result lacks 'success'")
        out.append(
            {**ep, **res, "batch_wall_s": wall, "batch_size": len(episodes), "worker": worker}
        )
    return out


def takes_queues(fn: Callable) -> bool:
    """Whether a batch function runs queues (has the keywords ``slots`` and ``on_result``)."""
    params = inspect.signature(fn).parameters
    return "slots" in params and "on_result" in params


def run_queue(
    batch_fn: str,
    episodes: list[dict],
    options: dict | None,
    slots: int,
    sink=None,
    key: int = 0,
) -> list[dict]:
    """Worker entry point of a queue: ``slots`` episodes at a time, continuously batched.

    With a ``sink`` (a queue shared with the runner) every record is put there as
    ``(key, record)`` the moment its episode ends and nothing is returned; without one the
    records are returned at the end. A record's ``batch_wall_s`` is the queue's wall time up to
    its episode's end, ``batch_size`` the number of slots. Torch runs single-threaded (see
    :func:`run_batch`).
    """
    import torch

    torch.set_num_threads(1)
    t = time.perf_counter()
    worker = f"{socket.gethostname()}:{os.getpid()}"

    def record(k: int, res: dict) -> dict:
        if "success" not in res:
            raise RuntimeError("batch function result lacks 'success'")
        wall = time.perf_counter() - t
        return {**episodes[k], **res, "batch_wall_s": wall, "batch_size": slots, "worker": worker}

    fn = load_function(batch_fn)
    if sink is None:
        results = fn(episodes, slots=slots, on_result=None, **(options or {}))
        if len(results) != len(episodes):
            raise RuntimeError(
                f"batch function returned {len(results)} results for {len(episodes)}"
            )
        return [record(k, r) for k, r in enumerate(results)]
    fn(episodes, slots=slots, on_result=lambda k, r: sink.put((key, record(k, r))),
       **(options or {}))  # fmt: skip
    return []


def _queues(todo: list[dict], parts: int, most: int | None, group_key: str | None):
    """Each group's episodes (spec order) in ``parts`` contiguous queues of at most ``most``."""
    groups: dict = {}
    for ep in todo:
        groups.setdefault(ep.get(group_key) if group_key else None, []).append(ep)
    out = []
    for g in groups.values():
        size = math.ceil(len(g) / parts)
        if most is not None:
            size = min(size, most)
        out.extend(g[i : i + size] for i in range(0, len(g), size))
    return out


class _Work:
    """Batches or queues of episodes to run: their attempts and the episodes each recorded.

    A job that ends (normally or not) leaves its unrecorded episodes: they go back as a new job
    ``retries`` times, then are recorded as failed with the job's reason.
    """

    def __init__(self, items: list[list[dict]], retries: int) -> None:
        self.pending = [(b, 1) for b in items]
        self.retries = retries
        self.jobs: dict[int, tuple[list[dict], int, set]] = {}  # key -> (episodes, attempt, done)
        self._keys = 0

    def start(self) -> tuple[int, list[dict]]:
        """The next job's key and episodes."""
        b, attempt = self.pending.pop(0)
        key, self._keys = self._keys, self._keys + 1
        self.jobs[key] = (b, attempt, set())
        return key, b

    def recorded(self, key: int, recs: list[dict]) -> list[dict]:
        """Records of job ``key`` (marked done), with its attempt number."""
        _, attempt, done = self.jobs[key]
        done.update(r["episode_id"] for r in recs)
        return [{**r, "attempts": attempt} for r in recs]

    def end(self, key: int, reason: str | None) -> list[dict]:
        """Job ``key`` ended: retry its unrecorded episodes, or return them as failed records."""
        b, attempt, done = self.jobs.pop(key)
        left = [ep for ep in b if ep["episode_id"] not in done]
        if not left:
            return []
        if attempt <= self.retries:
            self.pending.append((left, attempt + 1))
            return []
        return _failed(left, reason or "batch function skipped the episode", attempt)


def _pebble_result(job, what: str, limit: float, expired: type):
    """A finished pebble job's ``(result, None)``, or ``(None, why it failed)``."""
    try:
        return job.result(), None
    except FutureTimeout:
        return None, f"{what} timed out after {limit:g} s"
    except expired as exc:
        return None, f"worker died ({exc})"
    except Exception as exc:  # the batch function raised: recorded, never fatal
        return None, f"batch raised {type(exc).__name__}: {exc}"


def _drain(sink, empty: type, wait: float) -> Iterator[tuple[int, dict]]:
    """``(key, record)`` pairs a queue sink holds now (waiting up to ``wait`` for the first)."""
    while True:
        try:
            item = sink.get(timeout=wait) if wait else sink.get_nowait()
        except empty:
            return
        wait = 0.0
        yield item


def _exit_with_parent(poll: float = 1.0) -> None:
    """Initializer of a spawned helper process: it ends when the process that started it is gone.

    A parent killed by a signal (SIGTERM, SIGKILL) never runs the pool's cleanup, and its
    workers (and the manager serving their record queue) would go on running episodes nobody
    records. A daemon thread watches the parent pid (a reparented process sees another one)
    and exits at once.
    """
    import os
    import threading
    import time

    parent = os.getppid()

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(poll)
        os._exit(1)

    threading.Thread(target=watch, name="exit-with-parent", daemon=True).start()


def _manager_context():
    """The start method of the record queue's server: fork where that is safe, else spawn.

    The server only relays records (no torch, no simulator). A spawned one imports the
    caller's modules again, torch included: about 2 s of every run's start-up, paid before the
    first worker starts. A fork costs milliseconds, but it is safe only from a process with
    one thread (a fork copies the calling thread alone, and locks held by others stay held),
    and only on Linux (macOS's system libraries do not survive a fork).
    """
    import multiprocessing
    import sys
    import threading

    methods = multiprocessing.get_all_start_methods()
    if sys.platform.startswith("linux") and "fork" in methods and threading.active_count() == 1:
        return multiprocessing.get_context("fork")
    return multiprocessing.get_context("spawn")


def _pool(pebble, workers: int, ctx):
    """A pebble process pool of ``workers`` spawned workers that end with this process."""
    return pebble.ProcessPool(max_workers=workers, context=ctx, initializer=_exit_with_parent)


def _record_server():
    """A started manager to serve the workers' record queue, ending with this process.

    Started when the caller builds its stream, before it draws the first record (and starts a
    progress bar's thread), so that it can be forked (:func:`_manager_context`).
    """
    from multiprocessing.managers import SyncManager

    manager = SyncManager(ctx=_manager_context())
    manager.start(_exit_with_parent)  # the queue's server process ends with this one too
    return manager


def _local_queues(
    manager,
    batch_fn: str,
    queues: list[list[dict]],
    workers: int,
    slots: int,
    timeout: float,
    retries: int,
    options: dict,
) -> Iterator[list[dict]]:
    """Queues on a pebble process pool; records stream back through ``manager``'s queue."""
    import multiprocessing
    import queue as queue_mod

    pebble = require("pebble", extra="eval")
    ctx = multiprocessing.get_context("spawn")
    work = _Work(queues, retries)
    with manager, _pool(pebble, workers, ctx) as pool:
        sink = manager.Queue()
        running: dict = {}  # job -> key

        def drain(wait: float) -> Iterator[list[dict]]:
            for key, rec in _drain(sink, queue_mod.Empty, wait):
                yield work.recorded(key, [rec])

        while work.pending or running:
            while work.pending and len(running) < workers:
                key, q = work.start()
                job = pool.schedule(run_queue, args=(batch_fn, q, options, slots, sink, key),
                                    timeout=job_limit(q, slots, timeout))  # fmt: skip
                running[job] = key
            yield from drain(0.2)
            for job in [j for j in running if j.done()]:
                key = running.pop(job)
                yield from drain(0.0)  # a worker's puts reach the manager before it returns
                limit = job_limit(work.jobs[key][0], slots, timeout)
                _, reason = _pebble_result(job, "queue", limit, pebble.ProcessExpired)
                failed = work.end(key, reason)
                if failed:
                    yield failed


def job_limit(q: list[dict], slots: int, timeout: float) -> float:
    """The time a queue may take: ``timeout`` per ``slots`` episodes."""
    return timeout * math.ceil(len(q) / slots)


def _failed(batch: list[dict], reason: str, attempts: int) -> list[dict]:
    return [
        {
            **ep,
            "success": False,
            "failure_reason": reason,
            "attempts": attempts,
            "batch_size": len(batch),
        }
        for ep in batch
    ]


def _batches(todo: list[dict], size: int, group_key: str | None) -> list[list[dict]]:
    """Chunks of ``size`` in spec order; with ``group_key`` a batch never mixes its values."""
    groups: dict = {}
    for ep in todo:
        groups.setdefault(ep.get(group_key) if group_key else None, []).append(ep)
    return [g[i : i + size] for g in groups.values() for i in range(0, len(g), size)]


def _local(
    batch_fn: str,
    batches: list[list[dict]],
    workers: int,
    timeout: float,
    retries: int,
    options: dict,
) -> Iterator[list[dict]]:
    """Pebble process pool: per-batch timeouts and crash isolation (a dead worker is replaced)."""
    import multiprocessing

    pebble = require("pebble", extra="eval")
    work = _Work(batches, retries)
    ctx = multiprocessing.get_context("spawn")
    with _pool(pebble, workers, ctx) as pool:
        running = {}
        while work.pending or running:
            while work.pending and len(running) < workers:
                key, b = work.start()
                job = pool.schedule(run_batch, args=(batch_fn, b, options), timeout=timeout)
                running[job] = key
            done = next(iter(_wait_any(running)))
            key = running.pop(done)
            recs, reason = _pebble_result(done, "batch", timeout, pebble.ProcessExpired)
            if recs is not None:
                yield work.recorded(key, recs)
            failed = work.end(key, reason)
            if failed:
                yield failed


def _wait_any(futures):
    from concurrent.futures import FIRST_COMPLETED, wait

    done, _ = wait(list(futures), return_when=FIRST_COMPLETED)
    return done


def _ray(
    batch_fn: str,
    batches: list[list[dict]],
    workers: int,
    timeout: float,
    retries: int,
    address: str | None,
    options: dict,
    slots: int | None = None,
    gpus: float = 0.0,
) -> Iterator[list[dict]]:
    """The batches (or with ``slots``, queues) as Ray tasks (a local instance or a cluster).

    A queue's records stream back through a Ray queue (an actor) as its episodes end, so a
    queue that dies or times out loses only its unfinished episodes, as on the local backend.
    Every task asks for ``gpus`` of a GPU (Ray hides the GPUs from a task that asks for none).
    """
    try:
        ray = require("ray", extra="ray")
    except ImportError as exc:
        raise InputDataError(
            "backend 'ray' needs the ray extra: pip install 'torch_gpis[ray]'"
        ) from exc
    started_here = not ray.is_initialized()
    if started_here:
        kw = {"address": address} if address else {"num_cpus": workers}
        ray.init(include_dashboard=False, log_to_driver=False, **kw)
    task = ray.remote(max_retries=0, num_cpus=1, num_gpus=gpus)(
        run_batch if slots is None else run_queue
    )
    work = _Work(batches, retries)
    sink = None
    if slots is not None:
        from ray.util.queue import Empty, Queue

        sink = Queue(actor_options={"num_cpus": 0})

    def limit(b: list[dict]) -> float:
        return timeout if slots is None else job_limit(b, slots, timeout)

    def drain() -> Iterator[list[dict]]:
        if sink is not None:
            for key, rec in _drain(sink, Empty, 0.0):
                yield work.recorded(key, [rec])

    running: dict = {}  # ref -> (key, start time)
    try:
        while work.pending or running:
            while work.pending and len(running) < workers:
                key, b = work.start()
                args = (batch_fn, b, options) if sink is None else (
                    batch_fn, b, options, slots, sink, key)  # fmt: skip
                running[task.remote(*args)] = (key, time.monotonic())
            ready, _ = ray.wait(list(running), num_returns=1, timeout=1.0)
            yield from drain()
            if ready:
                ref = ready[0]
                key, _ = running.pop(ref)
                yield from drain()  # a task's puts reach the queue actor before it returns
                try:
                    recs, reason = ray.get(ref), None
                except Exception as exc:  # worker crash or the batch function raised
                    recs = None
                    reason = (
                        f"batch failed on Ray: {type(exc).__name__}: {str(exc).splitlines()[0]}"
                    )
                if recs:
                    yield work.recorded(key, recs)
            else:
                late = [
                    r for r, (k, t0) in running.items()
                    if time.monotonic() - t0 > limit(work.jobs[k][0])
                ]  # fmt: skip
                if not late:
                    continue
                ref = late[0]
                key, _ = running.pop(ref)
                ray.cancel(ref, force=True)
                yield from drain()
                what = "batch" if slots is None else "queue"
                reason = f"{what} timed out after {limit(work.jobs[key][0]):g} s"
            failed = work.end(key, reason)
            if failed:
                yield failed
    finally:
        if sink is not None:
            sink.shutdown()
        if started_here:
            ray.shutdown()


def run_evaluation(
    specs: list[EpisodeSpec],
    batch_fn: str,
    out: str | os.PathLike,
    batch_size: int = 8,
    workers: int = 1,
    backend: str = "local",
    ray_address: str | None = None,
    resume: bool = False,
    timeout: float = 1800.0,
    retries: int = 1,
    progress: bool = True,
    group_key: str | None = "shape_source",
    record_data: bool = False,
    batch_options: dict | None = None,
    device: str | None = None,
) -> list[dict]:
    """Run the episodes that are not yet in ``out/episodes.jsonl`` and return all records.

    Args:
        specs: The episodes (duplicates by id are run once).
        batch_fn: ``"module:function"`` running a list of episode dicts.
        out: Output folder.
        batch_size: Environments a worker steps together (episodes per batch, or the slots
            of a continuously batched queue).
        workers: Parallel batches (processes, or Ray CPUs).
        backend: ``"local"`` or ``"ray"``.
        ray_address: Cluster address for the Ray backend (default: start a local instance).
        resume: Continue an existing results file; without it an existing file is an error.
        timeout: Seconds one batch (a queue: per ``batch_size`` of its episodes) may take
            before it is killed and its unfinished episodes retried.
        retries: Retries of a failed batch before its episodes are recorded as failed.
        progress: Show a tqdm progress bar (episodes/s, success rate).
        group_key: Episode field a batch must not mix (one shape source per batched
            controller call); None batches purely in spec order.
        record_data: Ask the batch function for each episode's arrays
            (``record_data=True``) and keep them in ``out/data/batch-<id>.npz``, named by the
            records' ``data_file`` (:mod:`torch_gpis.evaluation.episode_data`).
        batch_options: Further keyword arguments of the batch function (plain values: they
            travel to the workers).
        device: Torch device of the batch function (its ``device`` keyword; None: not
            passed). A CUDA device is shared by the local workers (each has its own CUDA
            context on it); on Ray every task asks for ``1 / workers`` of a GPU, so that Ray
            shows it one (``cuda`` is then that GPU, whatever index the driver named).

    Returns:
        One record per spec, in spec order.
    """
    if batch_size < 1 or workers < 1:
        raise InputDataError(
            f"`batch_size` and `workers` must be >= 1, got {batch_size}, {workers}"
        )
    if backend not in ("local", "ray"):
        raise InputDataError(f"`backend` must be 'local' or 'ray', got {backend!r}")
    load_function(batch_fn)  # fail early and clearly, not in a worker
    out = Path(out)
    results = ResultsFile(out / RESULTS_NAME)
    if results.path.exists() and not resume:
        raise InputDataError(f"{results.path} exists: pass resume=True (--resume) or another --out")
    done = results.load()
    if not record_data and any(r.get("data_file") for r in done.values()):
        raise InputDataError(
            f"{results.path} is a run with recorded data: resume it with record_data=True "
            "(--record-data), or its new episodes would have none"
        )
    # sidecars of batches whose records never made it to disk (killed run) go before a rerun
    prune(out, done)
    options = {**(batch_options or {}), **({"record_data": True} if record_data else {})}
    kind = None if device is None else str(device).split(":")[0]  # "cuda:1" -> "cuda"
    if device is not None:
        options["device"] = str(device) if backend == "local" else kind
    gpus = 1.0 / workers if kind == "cuda" else 0.0
    unique = {s.episode_id: s for s in specs}
    todo = [s.to_dict() for i, s in unique.items() if i not in done]
    queued = takes_queues(load_function(batch_fn))
    if queued and backend == "local":
        queues = _queues(todo, workers, None, group_key)
        stream = _local_queues(_record_server(), batch_fn, queues, workers, batch_size, timeout,
                               retries, options)  # fmt: skip
    elif queued:
        queues = _queues(todo, workers, 4 * batch_size, group_key)
        stream = _ray(batch_fn, queues, workers, timeout, retries, ray_address, options,
                      slots=batch_size, gpus=gpus)  # fmt: skip
    elif backend == "local":
        stream = _local(batch_fn, _batches(todo, batch_size, group_key), workers, timeout,
                        retries, options)  # fmt: skip
    else:
        stream = _ray(batch_fn, _batches(todo, batch_size, group_key), workers, timeout,
                      retries, ray_address, options, gpus=gpus)  # fmt: skip
    tqdm = require("tqdm", extra="eval").tqdm

    bar = tqdm(total=len(unique), initial=len(unique) - len(todo), disable=not progress, unit="ep")
    t0, n_new, n_ok = (
        time.perf_counter(),
        0,
        sum(bool(r["success"]) for r in done.values() if r["episode_id"] in unique),
    )
    for recs in stream:
        write_batch(out, recs)  # the arrays first: a record names a whole file
        results.append(recs)
        for r in recs:
            done[r["episode_id"]] = r
        n_new += len(recs)
        n_ok += sum(bool(r["success"]) for r in recs)
        bar.update(len(recs))
        bar.set_postfix(
            eps=f"{n_new / max(time.perf_counter() - t0, 1e-9):.2f}/s",
            success=f"{n_ok / max(bar.n, 1):.2f}",
        )
    bar.close()
    return [done[i] for i in unique]
