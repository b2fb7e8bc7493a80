"""The protocol-neutral core between HTTP and the completion pipeline: a bounded in-app queue and a thread pool.

``InferenceQueue`` admits at most ``max_concurrency + queue_size`` requests at once (more raise ``Overloaded``
at once, with a Retry-After), runs at most ``max_concurrency`` of them in its own thread pool and gives each a
deadline from the moment its decoded input is handed over (``InferenceTimeout``; the upload before that has its own
limit, ``BodyLimitMiddleware``). A slot stays taken until its thread really finishes, even after a timeout, so a
timed-out request never lets more work onto the CPUs than configured. A request whose client has hung up
(``admit``'s ``disconnected``, asked while the request waits, first after ``poll_s`` and then at intervals that
double up to ``poll_max_s``, and once more when its slot comes)
gives its place back without running (``ClientGone``), or, once running, stops at its work's next check
(``Ticket.expired``). Nothing here sees an HTTP request.
"""

from __future__ import annotations

import asyncio
import contextvars
import logging
import time
from collections.abc import Awaitable, Callable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any, TypeVar

from model_core.pipelines.completion import CompletionPipeline, CompletionResult, default_model
from model_core.pipelines.manifest import ModelLoadError, read_manifest
from model_core.pipelines.scene import TASKS as SCENE_TASKS
from model_core.pipelines.scene import ScenePipeline, SceneResult, check_scene_points
from service.codecs import Job
from service.errors import ClientGone, InferenceTimeout, InvalidInput, NotFound, NotReady, Overloaded, brief
from service.metrics import Metrics
from service.settings import Settings

T = TypeVar("T")
log = logging.getLogger("service.runtime")


class Ticket:
    """One admitted request: holds its place in the queue until released (by ``run``'s thread or on exit)."""

    def __init__(self, queue: InferenceQueue, disconnected: Callable[[], Awaitable[bool]] | None = None) -> None:
        self._queue = queue
        self.disconnected = disconnected  # whether the client has hung up (None: never asked)
        self.wait_ms = 0.0  # from ``run`` to a free slot
        self._stop_at = float("inf")  # time.monotonic() of the deadline, once ``run`` has set it
        self._gone = False  # the client hung up (set on the loop, read by the work's thread)
        self._released = False
        self._handed_over = False

    def release(self) -> None:
        if not self._released:
            self._released = True
            self._queue._leave()

    def expired(self) -> bool:
        """Whether the deadline has passed or the client has hung up (thread-safe): lets work of several steps stop
        once nobody waits for it."""
        return self._gone or time.monotonic() > self._stop_at

    async def run(self, fn: Callable[[], T]) -> T:
        """Run ``fn`` in the queue's thread pool once a slot is free, within ``timeout_s`` of this call. Call it
        once the request's body has been read: asking whether the client is still there takes the next ASGI
        message, which would be a part of an unread body."""
        return await self._queue._run(self, fn)

    async def __aenter__(self) -> Ticket:
        return self

    async def __aexit__(self, *exc: object) -> None:
        if not self._handed_over:
            self.release()


class InferenceQueue:
    def __init__(self, max_concurrency: int, queue_size: int, timeout_s: float, retry_after_s: int,
                 metrics: Metrics, poll_s: float = 0.1, poll_max_s: float = 1.0) -> None:
        self.max_concurrency = max_concurrency
        # how often a waiting request asks whether its client is still there: after poll_s, then at doubling
        # intervals up to poll_max_s, so that hundreds of long waits do not keep the event loop busy
        self.poll_s = poll_s
        self.poll_max_s = max(poll_s, poll_max_s)
        self.capacity = max_concurrency + queue_size
        self.timeout_s = timeout_s
        self.retry_after_s = retry_after_s
        self.metrics = metrics
        self.admitted = 0  # waiting + running
        self.running = 0
        self._slots = asyncio.Semaphore(max_concurrency)
        self._executor = ThreadPoolExecutor(max_workers=max_concurrency, thread_name_prefix="pcs-infer")
        self.closed = False

    def _gauges(self) -> None:
        self.metrics.in_flight.set(self.running)
        self.metrics.queue_depth.set(self.admitted - self.running)

    def admit(self, disconnected: Callable[[], Awaitable[bool]] | None = None) -> Ticket:
        """A place in the queue, or Overloaded (never waits); NotReady once ``close`` has begun. ``disconnected``
        (Starlette's ``Request.is_disconnected``) tells whether the client has hung up."""
        if self.closed:
            raise self._stopping()
        if self.admitted >= self.capacity:
            self.metrics.rejected.labels("queue_full").inc()
            raise Overloaded(f"server busy: {self.admitted} requests admitted (capacity {self.capacity}); retry later",
                             headers={"Retry-After": str(self.retry_after_s)})
        self.admitted += 1
        self._gauges()
        return Ticket(self, disconnected)

    def _stopping(self) -> NotReady:
        return NotReady("the server is shutting down", headers={"Retry-After": str(self.retry_after_s)})

    def _leave(self) -> None:
        self.admitted -= 1
        self._gauges()

    def _timeout(self) -> InferenceTimeout:
        self.metrics.rejected.labels("timeout").inc()
        return InferenceTimeout(f"request took longer than the {self.timeout_s:g} s limit")

    async def _await(self, ticket: Ticket, future: asyncio.Future[T], deadline: float) -> T:
        """``future``'s result, TimeoutError at the loop time ``deadline``, or ClientGone as soon as the ticket's
        client has hung up (asked after ``poll_s``, then at doubling intervals up to ``poll_max_s``). Leaves
        ``future`` running when it gives up."""
        loop = asyncio.get_running_loop()
        interval = self.poll_s
        while True:
            remaining = deadline - loop.time()
            if remaining <= 0:
                raise TimeoutError
            wait = remaining if ticket.disconnected is None else min(remaining, interval)
            done, _ = await asyncio.wait({future}, timeout=wait)
            if done:
                return future.result()
            if await self._client_gone(ticket):
                raise ClientGone("the client closed the connection before its answer was ready")
            interval = min(2.0 * interval, self.poll_max_s)

    async def _client_gone(self, ticket: Ticket) -> bool:
        """Whether the ticket's client has hung up; if so the ticket is marked gone (the work stops at its next
        check) and counted as pcs_rejected_total{reason="client_gone"}."""
        if ticket.disconnected is None or not await ticket.disconnected():
            return False
        ticket._gone = True
        self.metrics.rejected.labels("client_gone").inc()
        return True

    async def _run(self, ticket: Ticket, fn: Callable[[], T]) -> T:
        """``fn()`` in the pool once a slot is free, within the deadline: wait for the slot, hand the work to a
        thread, wait for its answer (each step may end in 504, 499 or 503)."""
        loop = asyncio.get_running_loop()
        deadline = loop.time() + self.timeout_s
        ticket._stop_at = time.monotonic() + self.timeout_s  # the same instant on the clock threads can read
        await self._acquire_slot(ticket, deadline)
        future = self._hand_over(ticket, fn, loop)
        return await self._await_result(ticket, future, deadline, loop)

    async def _acquire_slot(self, ticket: Ticket, deadline: float) -> None:
        """One of the slots, by ``deadline`` and while the client stays; the wait goes into ``ticket.wait_ms``."""
        queued_at = time.perf_counter()
        slot = asyncio.ensure_future(self._slots.acquire())
        try:
            await self._await(ticket, slot, deadline)
            # asked once more with the slot in hand: a client that left since the last poll costs no inference
            if await self._client_gone(ticket):
                raise ClientGone("the client closed the connection before its request's turn came")
        except BaseException as e:
            if slot.done() and not slot.cancelled():
                self._slots.release()  # acquired in the same instant as the timeout or the hang-up
            else:
                slot.cancel()
            if isinstance(e, TimeoutError):
                raise self._timeout() from None
            raise
        ticket.wait_ms = (time.perf_counter() - queued_at) * 1e3

    def _hand_over(self, ticket: Ticket, fn: Callable[[], T], loop: asyncio.AbstractEventLoop) -> asyncio.Future[T]:
        """``fn`` started in the pool with the slot held: from here the thread owns the slot and the ticket, and
        gives both back when it ends (not before, even when nobody waits for it any more)."""
        ctx = contextvars.copy_context()  # keeps the request id in log records written by the thread
        try:
            future = loop.run_in_executor(self._executor, ctx.run, fn)
        except RuntimeError:  # the pool is shut down (the server is stopping): the slot back, and 503, not 500
            self._slots.release()
            raise self._stopping() from None
        ticket._handed_over = True
        self.running += 1
        self._gauges()

        def done(f: asyncio.Future[Any]) -> None:
            self.running -= 1
            self._slots.release()
            ticket.release()
            if not f.cancelled():
                f.exception()  # mark it retrieved when nobody awaits it any more (after a timeout)

        future.add_done_callback(done)
        return future

    async def _await_result(self, ticket: Ticket, future: asyncio.Future[T], deadline: float,
                            loop: asyncio.AbstractEventLoop) -> T:
        """The thread's answer by ``deadline`` (504 after it), unless the client leaves (499) or the server stops."""
        try:
            return await self._await(ticket, future, deadline)
        except asyncio.CancelledError:
            if future.cancelled():  # ``close`` dropped the work before a thread took it: the server is stopping
                raise self._stopping() from None
            # uvicorn gave up on the request (its graceful-shutdown time ran out)
            ticket._gone = True  # so that the work stops at its next check: nobody waits for the rest
            raise
        except TimeoutError:
            if loop.time() < deadline:  # the work's own TimeoutError (a bug there, a 500), not the queue's deadline
                raise
            raise self._timeout() from None
        except InferenceTimeout:  # the work saw its deadline pass (``Ticket.expired``) before the loop's timer ran
            self.metrics.rejected.labels("timeout").inc()
            raise

    def close(self) -> None:
        """Refuse new work and wait for the running work's threads (blocking: call it off the event loop)."""
        self.closed = True
        self._executor.shutdown(wait=True, cancel_futures=True)


def default_scene(settings: Settings) -> ScenePipeline | None:
    """The scene pipeline of ``settings.model_dir`` when its manifest lists scene models, else None."""
    manifest = read_manifest(settings.model_dir)
    if not any(e.get("task") in SCENE_TASKS for e in manifest.get("models", {}).values()):
        return None
    return ScenePipeline(settings.model_dir, threads=settings.threads, max_input_points=settings.max_scene_points)


def warm_up(pipeline: CompletionPipeline, scene: ScenePipeline | None) -> None:
    """Every model run once (onnxruntime's first-run cost paid before readiness); ModelLoadError naming the model
    whose graph fails on it."""
    pipeline.warmup()
    if scene is not None:
        scene.warmup()


def default_completion_model(settings: Settings, pipeline: CompletionPipeline) -> str:
    """What a request that names no model gets (PCS_DEFAULT_MODEL; unset: the pipeline's own, s2unet); a
    ModelLoadError naming the variable when it is not a loaded completion model (the start-up fails)."""
    try:
        return default_model(pipeline.models, settings.default_model, "loaded completion models")
    except ValueError as e:
        raise ModelLoadError(f"PCS_DEFAULT_MODEL: {e}") from e


class Runtime:
    """The loaded models plus the queue; built (and warmed up) in the app's lifespan."""

    def __init__(self, settings: Settings, pipeline: CompletionPipeline, metrics: Metrics,
                 scene: ScenePipeline | None = None) -> None:
        self.settings = settings
        self.pipeline = pipeline
        self.default_model = default_completion_model(settings, pipeline)
        self.scene = scene
        self.metrics = metrics
        self.manifest = read_manifest(settings.model_dir)
        self._scene_models = {}
        if scene is not None:
            self._scene_models = {s.name: s for s in (scene.detector, scene.encoder, scene.decoder)}
            for name, model in self._scene_models.items():
                metrics.model_info.labels(name, model.version, model.entry.get("sha256", "")).set(1)
        self.queue = InferenceQueue(settings.max_concurrency, settings.queue_size, settings.request_timeout_s,
                                    settings.retry_after_s, metrics)
        self.ready = False
        for name, net in pipeline.models.items():
            metrics.model_info.labels(name, net.version, net.entry.get("sha256", "")).set(1)

    @classmethod
    def load(cls, settings: Settings, metrics: Metrics,
             pipeline_factory: Callable[[Settings], CompletionPipeline] | None = None,
             scene_factory: Callable[[Settings], ScenePipeline | None] | None = None) -> Runtime:
        """Load (sha256-checked) and warm up every model; ModelLoadError on a bad model folder.

        The scene models are loaded when the manifest has scene entries (``/reconstruct-scene`` answers 404
        without them)."""
        t0 = time.perf_counter()
        factory = pipeline_factory or (lambda s: CompletionPipeline(s.model_dir, threads=s.threads))
        pipeline = factory(settings)
        scene = (scene_factory or default_scene)(settings)
        t1 = time.perf_counter()
        # the pipelines' own loading time: a factory may hand over pipelines loaded before (``pcserve serve``)
        load_ms = sum(getattr(p, "load_ms", 0.0) for p in (pipeline, scene) if p is not None)
        if settings.warmup:
            warm_up(pipeline, scene)
        runtime = cls(settings, pipeline, metrics, scene)
        log.info("models loaded", extra={"models": sorted(pipeline.models), "model_dir": str(Path(settings.model_dir)),
                                          "load_ms": round(max(load_ms, (t1 - t0) * 1e3), 1),
                                          "warmup_ms": round((time.perf_counter() - t1) * 1e3, 1)})
        return runtime

    def check_ready(self) -> None:
        if not self.ready:
            raise NotReady("models are not loaded yet (or the server is shutting down)",
                           headers={"Retry-After": str(self.settings.retry_after_s)})

    def model_names(self) -> list[str]:
        return sorted([*self.pipeline.models, *self._scene_models])

    def model_entry(self, name: str) -> dict[str, Any]:
        if name not in self.pipeline.models and name not in self._scene_models:
            raise NotFound(f"model: no model named {brief(name)}; have {self.model_names()}")
        return self.manifest["models"][name]

    def model_name(self, model: str | None) -> str:
        """The completion model a request asks for: ``model``, or the default when it names none."""
        return self.default_model if model is None else model

    def check_options(self, model: str | None, num_points: int) -> str:
        """The model name to use; InvalidInput for an unknown model or a num_points it cannot give."""
        name = self.model_name(model)
        if name not in self.pipeline.models:
            have = sorted(self.pipeline.models)
            raise InvalidInput(f"model: expected a completion model, one of {have}, got {brief(name)}")
        limit = self.pipeline.models[name].num_dense
        if not 1 <= num_points <= limit:
            raise InvalidInput(f"num_points: expected an integer in [1, {limit}] for model {name!r}, got {num_points}")
        return name

    def validate(self, job: Job) -> None:
        """Blocking (O(N): call it from the thread pool): refuse a job the pipeline would refuse (options, box, the
        points' range), before it waits for a slot. Only its place in the queue is taken: a bad cloud sent to a busy
        server gets its 422 at once, not a 504 when the slot it waited for finally refuses it."""
        self.check_jobs([job], lambda _i: "")

    def check_jobs(self, jobs: list[Job], where: Callable[[int], str]) -> None:
        """Blocking: every job checked as the pipeline will check it (options, box, the points' range) before any
        of them runs, so a bad tenth cloud costs no inference on the first nine; an error names its job by the
        prefix ``where(i)`` (``"items.3."``, ``"label: object 4 (Car): "``)."""
        for i, job in enumerate(jobs):
            try:
                name = self.check_options(job.model, job.num_points)
                self.pipeline.prepare(job.points, box=job.box, model=name, num_points=job.num_points)
            except (InvalidInput, ValueError) as e:
                raise InvalidInput(f"{where(i)}{e}") from e

    def complete_one(self, job: Job) -> CompletionResult:
        """Blocking: one job through the pipeline (call it from the queue's thread pool)."""
        t0 = time.perf_counter()
        result = self.pipeline.complete(job.points, box=job.box, model=self.model_name(job.model),
                                        num_points=job.num_points)
        self.metrics.inference.labels(result.model).observe(time.perf_counter() - t0)
        self.metrics.points_in.observe(len(job.points))
        return result

    def complete_many(self, jobs: list[Job], expired: Callable[[], bool] = lambda: False) -> list[CompletionResult]:
        """Blocking: the jobs in order; stops before the next one once ``expired()`` (the request has had its 504
        and nobody waits for the rest: 400 cars of one KITTI frame used to hold their slot for a minute after it)."""
        results: list[CompletionResult] = []
        for job in jobs:
            if expired():
                raise InferenceTimeout(f"deadline passed after {len(results)} of {len(jobs)} clouds")
            results.append(self.complete_one(job))
        return results

    def require_scene(self) -> ScenePipeline:
        if self.scene is None:
            raise NotFound("reconstruct-scene: no scene models are loaded (the manifest in "
                           f"{self.settings.model_dir} has no {', '.join(SCENE_TASKS)} entries)")
        return self.scene

    def validate_scene(self, points: Any) -> None:
        """Blocking (O(N)): refuse a scan the scene pipeline would refuse (its coordinate range) before it waits for
        a slot, as ``validate`` does for a cloud (ValueError, a 422)."""
        check_scene_points(points, self.require_scene().max_input_points)

    def reconstruct(self, points: Any, options: Any, expired: Callable[[], bool] = lambda: False) -> SceneResult:
        """Blocking: one scan, already checked by ``service.scene_io``, through the scene pipeline (call it from the
        queue's thread pool); stops between objects once ``expired()``, like ``complete_many``."""
        scene = self.require_scene()
        t0 = time.perf_counter()
        try:
            result = scene.reconstruct(points, options.score_threshold, options.max_objects, options.mesh_resolution,
                                       stop=expired)
        except TimeoutError as e:
            raise InferenceTimeout(str(e)) from None
        self.metrics.inference.labels("scene").observe(time.perf_counter() - t0)
        self.metrics.points_in.observe(len(points))
        return result

    def close(self) -> None:
        self.ready = False
        self.queue.close()
