"""The service's core under stress: start-up failures, shutdown, the queue's accounting under cancellation and
after close, timeouts in the metrics, request ids, and the settings (the API key never shown)."""

from __future__ import annotations

import asyncio
import logging
import re
import threading
from contextlib import contextmanager

import pytest
from fastapi.testclient import TestClient

from service.app import create_app
from service.cli import main as cli_main
from service.errors import ClientGone, InferenceTimeout, NotReady
from service.metrics import Metrics
from service.runtime import InferenceQueue
from service.settings import Settings
from tests.service.test_service_errors import SMALL, Gated, _error
from tests.service.test_service_ops import MODELS

BODY = b'{"points": [[0.1, 0.0, 0.0], [0.0, 0.1, 0.0]], "num_points": 16}'


class _Records(logging.Handler):
    def __init__(self) -> None:
        super().__init__(logging.DEBUG)
        self.records: list[logging.LogRecord] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.records.append(record)


def _scope(path: str, method: str = "POST", body: bytes = BODY) -> dict:
    return {"type": "http", "asgi": {"version": "3.0"}, "http_version": "1.1", "method": method, "scheme": "http",
            "path": path, "raw_path": path.encode(), "query_string": b"", "root_path": "",
            "client": ("127.0.0.1", 1), "server": ("testserver", 80),
            "headers": [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode())]}


async def _call(app, path: str = "/complete", method: str = "POST", body: bytes = BODY,
                hang_up: asyncio.Event | None = None) -> list[dict]:
    """One request straight through the ASGI app; the client stays connected until the task ends, or until
    ``hang_up`` is set."""
    messages = [{"type": "http.request", "body": body, "more_body": False}]
    sent: list[dict] = []
    gone = hang_up or asyncio.Event()

    async def receive() -> dict:
        if messages:
            return messages.pop(0)
        await gone.wait()
        return {"type": "http.disconnect"}

    async def send(message: dict) -> None:
        sent.append(message)

    await app(_scope(path, method, body), receive, send)
    return sent


async def _until(condition, what: str, seconds: float = 20.0) -> None:
    for _ in range(int(seconds / 0.01)):
        if condition():
            return
        await asyncio.sleep(0.01)
    raise AssertionError(f"timed out waiting for {what}")


@contextmanager
def _gated(make_client, **settings):
    """``with _gated(make_client, max_concurrency=1) as (client, gated):`` an app whose inferences wait behind
    ``gated.gate`` (``Gated``)."""
    holder = {}

    def wrap(p):
        holder["gated"] = Gated(p)
        return holder["gated"]

    with make_client(wrap=wrap, **settings) as c:
        yield c, holder["gated"]


def _requests(text: str, status: str) -> float:
    m = re.search(rf'pcs_requests_total\{{method="POST",route="/complete",status="{status}"\}} (\S+)', text)
    return float(m.group(1)) if m else 0.0


# ------------------------------------------------------------------------------------------- the queue


def test_cancelled_requests_free_their_place_exactly_once(make_client):
    """A request cancelled while it waits for a slot (as uvicorn cancels what is left when its graceful-shutdown
    time runs out) gives its place back at once; one cancelled while its inference runs keeps the slot until the
    thread ends, then frees it; neither is counted as a success, and the in-flight gauges come back to rest."""
    with _gated(make_client, max_concurrency=1, queue_size=2) as (c, gated):
        queue = c.app.state.runtime.queue
        before = c.get("/metrics").text

        async def scenario() -> None:
            running = asyncio.create_task(_call(c.app))
            await _until(lambda: queue.running == 1, "the first inference to start")
            waiting = asyncio.create_task(_call(c.app))
            await _until(lambda: len(queue._slots._waiters or ()) == 1, "the second request to wait for a slot")
            assert queue.admitted == 2
            waiting.cancel()
            with pytest.raises(asyncio.CancelledError):
                await waiting
            assert queue.admitted == 1 and queue.running == 1  # its place back, once
            running.cancel()
            with pytest.raises(asyncio.CancelledError):
                await running
            assert queue.admitted == 1 and queue.running == 1  # the thread still runs: it keeps its slot
            gated.gate.set()
            await _until(lambda: queue.admitted == 0, "the thread to give its slot back")
            assert queue.running == 0 and queue._slots._value == 1

        c.portal.call(scenario)
        assert c.post("/complete", json=SMALL).status_code == 200  # the slot is free for the next caller
        assert queue.admitted == 0 and queue._slots._value == 1
        after = c.get("/metrics").text
        assert _requests(after, "200") == _requests(before, "200") + 1  # the last one only
        assert "pcs_queue_depth 0.0" in after and "pcs_inference_in_flight 0.0" in after
        assert "pcs_http_requests_in_flight 1.0" in after  # this /metrics request alone


def test_a_client_that_hangs_up_while_queued_gives_its_place_back_without_running(make_client):
    """A request whose client closes the connection while it waits for a slot leaves the queue at once (499,
    counted as pcs_rejected_total{reason="client_gone"}) instead of running an inference nobody reads when its
    turn comes; the request ahead of it, whose client stays, is answered as usual."""
    with _gated(make_client, max_concurrency=1, queue_size=2) as (c, gated):
        queue = c.app.state.runtime.queue

        async def scenario() -> tuple[list[dict], list[dict]]:
            running = asyncio.create_task(_call(c.app))
            await _until(lambda: queue.running == 1, "the first inference to start")
            hang_up = asyncio.Event()
            waiting = asyncio.create_task(_call(c.app, hang_up=hang_up))
            await _until(lambda: queue.admitted == 2, "the second request to wait for a slot")
            hang_up.set()
            gone = await asyncio.wait_for(waiting, 5)
            assert queue.admitted == 1 and queue.running == 1  # its place back while the first still runs
            gated.gate.set()
            return await asyncio.wait_for(running, 20), gone

        first, gone = c.portal.call(scenario)
        assert first[0]["status"] == 200 and gone[0]["status"] == 499
        assert b"client_closed_request" in gone[1]["body"]
        assert gated.calls == 1  # the second request never ran
        assert queue.admitted == 0 and queue._slots._value == 1
        assert 'pcs_rejected_total{reason="client_gone"} 1.0' in c.get("/metrics").text


def test_a_client_gone_between_two_polls_costs_no_inference():
    """The queue asks whether the client is still there once more when a slot comes: a request whose client left
    after the last poll (here polls are a minute apart) gives the slot straight back instead of running."""
    metrics = Metrics()
    queue = InferenceQueue(1, 1, 30.0, 1, metrics, poll_s=60.0)
    ran = []

    async def scenario() -> None:
        left = False

        async def disconnected() -> bool:
            return left

        await queue._slots.acquire()  # someone else holds the only slot
        async with queue.admit(disconnected) as ticket:
            task = asyncio.create_task(ticket.run(lambda: ran.append(1)))
            await _until(lambda: len(queue._slots._waiters or ()) == 1, "the request to wait for the slot")
            left = True  # the client leaves; the next poll would be a minute away
            queue._slots.release()
            with pytest.raises(ClientGone):
                await asyncio.wait_for(task, 5)
        assert queue._slots._value == 1 and queue.admitted == 0 and queue.running == 0

    asyncio.run(scenario())
    assert ran == []  # no inference for nobody
    assert metrics.registry.get_sample_value("pcs_rejected_total", {"reason": "client_gone"}) == 1
    queue.close()


def test_a_waiting_request_asks_for_its_client_at_doubling_intervals_up_to_the_cap():
    """The first hang-up check comes after poll_s, the next ones at doubling intervals up to poll_max_s: a request
    that waits long asks about once a poll_max_s, so hundreds waiting do not keep the event loop busy."""
    queue = InferenceQueue(1, 1, 30.0, 1, Metrics(), poll_s=0.02, poll_max_s=0.16)
    asked: list[float] = []

    async def scenario() -> None:
        loop = asyncio.get_running_loop()

        async def disconnected() -> bool:
            asked.append(loop.time())
            return len(asked) >= 7  # the client leaves at the 7th check

        await queue._slots.acquire()  # someone else holds the only slot
        t0 = loop.time()
        async with queue.admit(disconnected) as ticket:
            with pytest.raises(ClientGone):
                await asyncio.wait_for(ticket.run(lambda: None), 10)
        gaps = [b - a for a, b in zip([t0, *asked], asked, strict=False)]
        expected = [0.02, 0.04, 0.08, 0.16, 0.16, 0.16, 0.16]
        assert len(gaps) == 7
        for gap, want in zip(gaps, expected, strict=True):
            assert want - 0.005 <= gap <= want + 0.1, (gaps, expected)

    asyncio.run(scenario())
    queue.close()


@pytest.mark.parametrize("how", ["hang-up", "cancel"])
def test_running_work_stops_at_its_next_check_once_nobody_waits_for_it(how):
    """Once the client hangs up (the request is answered 499 at once) or uvicorn cancels the request (its
    graceful-shutdown time ran out), the work's own check (``Ticket.expired``, what a batch asks between clouds)
    turns true and its thread stops within a few checks; the slot stays taken until that thread has ended."""
    metrics = Metrics()
    queue = InferenceQueue(1, 0, 30.0, 1, metrics, poll_s=0.01)
    started, stopped = threading.Event(), threading.Event()
    checks = []

    def work(ticket) -> None:
        started.set()
        while not ticket.expired() and len(checks) < 2000:  # 2000 x 5 ms: ends in 10 s even if never told
            checks.append(1)
            threading.Event().wait(0.005)
        stopped.set()

    async def one() -> int:
        left = False

        async def disconnected() -> bool:
            return left

        async with queue.admit(disconnected) as ticket:
            task = asyncio.create_task(ticket.run(lambda: work(ticket)))
            await _until(started.is_set, "the work to start")
            before = len(checks)
            if how == "hang-up":
                left = True
                with pytest.raises(ClientGone):
                    await asyncio.wait_for(task, 5)
            else:
                task.cancel()
                with pytest.raises(asyncio.CancelledError):
                    await task
            assert queue.running == 1  # the thread still holds its slot
        await _until(stopped.is_set, "the work to stop", seconds=2.0)
        await _until(lambda: queue.running == 0, "the thread to give its slot back")
        return len(checks) - before

    more = asyncio.run(one())
    assert more < 100, f"the work went on for {more} more checks"
    assert queue.admitted == 0 and queue._slots._value == 1
    gone = metrics.registry.get_sample_value("pcs_rejected_total", {"reason": "client_gone"})
    assert gone == (1 if how == "hang-up" else None)
    queue.close()


def test_a_slot_granted_in_the_instant_its_request_is_cancelled_goes_back():
    """The slot's semaphore can grant a waiting request its slot in the same loop step as the request is cancelled;
    the slot must come back (it leaked: the next caller would wait for ever)."""
    queue = InferenceQueue(1, 1, 30.0, 1, Metrics())

    async def scenario() -> None:
        await queue._slots.acquire()  # someone else holds the only slot
        ticket = queue.admit()
        task = asyncio.create_task(ticket.run(lambda: None))
        await _until(lambda: len(queue._slots._waiters or ()) == 1, "the request to wait for the slot")
        queue._slots.release()  # granted...
        await asyncio.sleep(0)
        task.cancel()  # ...and cancelled before the request saw it
        with pytest.raises(asyncio.CancelledError):
            await task
        ticket.release()

    asyncio.run(scenario())
    assert queue._slots._value == 1 and queue.admitted == 0
    queue.close()


@pytest.mark.parametrize(("error", "counted"), [
    (InferenceTimeout("deadline passed after 3 of 40 clouds"), 1.0),
    (TimeoutError("a socket inside the work timed out"), None),
])
def test_timeouts_the_work_raises(error, counted):
    """A batch (or a scene) that sees its deadline pass between clouds raises the 504 itself, sometimes before the
    loop's own timer fires (on a busy machine): that 504 was missing from pcs_rejected_total{reason="timeout"}.
    Only the queue's deadline is a 504, though: a TimeoutError of the work's own (a bug there) goes up as it is,
    not counted."""
    metrics = Metrics()
    queue = InferenceQueue(1, 0, 30.0, 1, metrics)

    def work() -> None:
        raise error

    async def one() -> None:
        async with queue.admit() as ticket:
            await ticket.run(work)

    with pytest.raises(type(error), match=str(error)):
        asyncio.run(one())
    assert metrics.registry.get_sample_value("pcs_rejected_total", {"reason": "timeout"}) == counted
    assert queue.admitted == 0 and queue.running == 0
    queue.close()


def test_work_that_close_drops_before_it_started_is_503_and_frees_everything():
    """``close`` cancels work still waiting for a pool thread (``cancel_futures``): that request is told the server
    is stopping (503), not treated as one uvicorn gave up on (a bare CancelledError), and its slot comes back."""
    queue = InferenceQueue(1, 1, 30.0, 1, Metrics())
    busy, ran = threading.Event(), []

    async def scenario() -> None:
        queue._executor.submit(busy.wait)  # the pool's only thread is taken outside the queue
        async with queue.admit() as ticket:
            task = asyncio.create_task(ticket.run(lambda: ran.append(1)))
            await _until(lambda: queue.running == 1, "the work to be handed to the pool")
            closing = asyncio.get_running_loop().run_in_executor(None, queue.close)  # blocks until busy ends
            await _until(lambda: queue._executor._shutdown, "close to begin")
            busy.set()
            with pytest.raises(NotReady):
                await asyncio.wait_for(task, 5)
            await closing
        assert queue.running == 0 and queue.admitted == 0 and queue._slots._value == 1

    asyncio.run(scenario())
    assert ran == []


def test_work_after_close_is_503_and_gives_its_place_back():
    """A request admitted before the queue closed and run after: it took a slot, then the shut-down pool refused
    the work with RuntimeError (a 500) and slot and place stayed taken for good."""
    queue = InferenceQueue(1, 1, 30.0, 4, Metrics())

    async def late() -> None:
        async with queue.admit() as ticket:
            queue.close()
            await ticket.run(lambda: None)

    with pytest.raises(NotReady) as e:
        asyncio.run(late())
    assert e.value.headers["Retry-After"] == "4"
    assert queue.admitted == 0 and queue.running == 0 and queue._slots._value == 1
    with pytest.raises(NotReady, match="shutting down"):
        queue.admit()  # nothing new once closed


# ------------------------------------------------------------------------------------------- lifespan


def test_shutdown_is_not_ready_and_waits_for_running_work_without_blocking_the_loop(pipeline, make_settings):
    """At shutdown readiness is 503 at once and the running inference finishes (drained, not cut off); the wait
    for it ran on the event loop and blocked it: nothing else was served meanwhile."""
    app = create_app(make_settings(max_concurrency=1, queue_size=0), pipeline_factory=lambda _: pipeline,
                     scene_factory=lambda _: None)
    gate = threading.Event()
    finished: list[bool] = []
    probes: list[int] = []

    def work() -> None:
        finished.append(gate.wait(20))  # False: nobody opened the gate, the loop was blocked

    async def main() -> None:
        async with app.router.lifespan_context(app):
            runtime = app.state.runtime
            ready = await _call(app, "/v2/health/ready", "GET", b"")
            assert ready[0]["status"] == 200
            ticket = runtime.queue.admit()
            inference = asyncio.create_task(ticket.run(work))
            await _until(lambda: runtime.queue.running == 1, "the inference to start")

            async def meanwhile() -> None:  # runs only if the loop is free while the shutdown waits
                await _until(lambda: not runtime.ready, "the shutdown to begin")
                probes.append((await _call(app, "/v2/health/ready", "GET", b""))[0]["status"])
                await asyncio.sleep(0.3)  # a shutdown that did not wait for the work would be over by now
                gate.set()

            helper = asyncio.create_task(meanwhile())
        # the lifespan is over: the inference must have ended by now (drained), not only once awaited below
        assert finished == [True], finished
        await helper
        await inference
        assert runtime.queue.running == 0 and runtime.queue.admitted == 0

    asyncio.run(main())
    assert probes == [503]


def test_a_start_up_failure_of_any_kind_is_logged_as_one_line(pipeline, make_settings):
    """A warm-up or scene pipeline that fails with something other than ModelLoadError stopped start-up with no
    line in the service's JSON log (only ModelLoadError was logged)."""

    def broken(_):
        raise RuntimeError("onnxruntime: invalid graph")

    app = create_app(make_settings(), pipeline_factory=lambda _: pipeline, scene_factory=broken)
    handler = _Records()
    logger = logging.getLogger("service.app")
    logger.addHandler(handler)
    try:
        with pytest.raises(RuntimeError, match="invalid graph"), TestClient(app):
            pass
    finally:
        logger.removeHandler(handler)
    critical = [r for r in handler.records if r.levelno == logging.CRITICAL]
    assert len(critical) == 1
    assert critical[0].getMessage() == "start-up failed: RuntimeError: onnxruntime: invalid graph"
    assert app.state.metrics.registry.get_sample_value("pcs_ready") == 0


def test_not_ready_before_start_up_sends_the_configured_retry_after(make_settings):
    c = TestClient(create_app(make_settings(retry_after_s=7)))  # no `with`: no lifespan, no models
    r = c.post("/complete", json=SMALL)
    _error(r, 503, "not_ready")
    assert r.headers["retry-after"] == "7"  # was 1 whatever PCS_RETRY_AFTER_S said
    for probe in ("/v2/health/ready", "/readyz"):  # the readiness probe's 503 too
        r = c.get(probe)
        assert r.status_code == 503 and r.headers["retry-after"] == "7"


# ------------------------------------------------------------------------------------------- request ids


def test_a_request_id_ending_in_a_newline_is_not_echoed(client):
    """``re.match`` with ``$`` let ``abc\\n`` through; it came back, line break and all, in X-Request-ID."""
    for bad in ("abc\n", "abc\r", "a" * 129, "", "a b", "a\x00"):
        rid = client.get("/v2/health/live", headers={"X-Request-ID": bad}).headers["x-request-id"]
        assert re.fullmatch(r"[0-9a-f]{32}", rid), (bad, rid)
    ok = "A-z.0:9_" + "x" * 120
    assert client.get("/v2/health/live", headers={"X-Request-ID": ok}).headers["x-request-id"] == ok


# ------------------------------------------------------------------------------------------- settings


@pytest.mark.parametrize("key", ["", "s3cret-key\n", " s3cret-key", "s3cret\x01key", "s3cret-ключ"])
def test_an_unusable_api_key_is_refused_without_showing_it(key, make_settings):
    """An empty PCS_API_KEY let in every request that sent an empty X-API-Key (and refused the rest); a key with a
    trailing newline (from a secret file), a control or a non-ASCII character could never be matched."""
    with pytest.raises(ValueError, match="api_key") as e:
        make_settings(api_key=key)
    if key:
        assert key not in str(e.value) and "s3cret" not in str(e.value)
    make_settings(api_key="s3cret key-1")  # a space inside is fine


def test_an_empty_api_key_no_longer_lets_an_empty_header_in(make_client):
    with pytest.raises(ValueError, match="api_key"), make_client(api_key=""):
        pass


def test_environment_errors_name_the_variable_and_never_the_key(monkeypatch, capsys):
    monkeypatch.setenv("PCS_MAX_CONCURRENCY", "0")
    monkeypatch.setenv("PCS_API_KEY", "hunter2-secret\n")
    with pytest.raises(ValueError) as e:
        create_app()  # as `uvicorn service.app:app` builds it: the message said max_concurrency, not the variable
    text = str(e.value)
    assert "PCS_MAX_CONCURRENCY='0'" in text and "PCS_API_KEY" in text and "hunter2" not in text
    assert "hunter2" not in repr(e.value.__cause__) and e.value.__suppress_context__
    assert cli_main(["models", "--models-dir", str(MODELS)]) == 1
    err = capsys.readouterr().err
    assert err.startswith("pcserve models: bad settings") and "PCS_API_KEY" in err and "hunter2" not in err
    monkeypatch.delenv("PCS_MAX_CONCURRENCY")
    monkeypatch.setenv("PCS_API_KEY", "hunter2-secret")
    assert Settings().api_key.get_secret_value() == "hunter2-secret"


def test_a_misspelt_variable_is_logged_and_an_empty_models_folder_refused(monkeypatch, make_settings):
    """PCS_MODELS_DIR (for PCS_MODEL_DIR) was ignored without a word, the default folder used; PCS_MODEL_DIR=''
    was the working directory."""
    from service.settings import unknown_variables

    env = {"PCS_MODELS_DIR": "/srv/models", "PCS_THREADS": "2", "PCS_REAL_DATA": "/data", "PCS_FOO": "1", "PATH": "x"}
    assert unknown_variables(env) == ["PCS_FOO is not a setting and is ignored",
                                      "PCS_MODELS_DIR is not a setting and is ignored (did you mean PCS_MODEL_DIR?)"]
    records = []
    handler = logging.Handler(logging.WARNING)
    handler.emit = records.append  # type: ignore[method-assign]
    logging.getLogger("service.app").addHandler(handler)
    monkeypatch.setenv("PCS_MODELS_DIR", "/srv/models")
    try:
        create_app(make_settings())
    finally:
        logging.getLogger("service.app").removeHandler(handler)
    assert any("PCS_MODELS_DIR" in r.getMessage() and "PCS_MODEL_DIR" in r.getMessage() for r in records)
    with pytest.raises(ValueError, match=r"(?s)model_dir.*is empty; expected the models folder"):
        Settings(model_dir="")
    monkeypatch.setenv("PCS_MODEL_DIR", " ")
    with pytest.raises(ValueError, match=r"(?s)PCS_MODEL_DIR.*is empty"):
        create_app()


def test_an_empty_bind_address_is_refused_by_its_name(monkeypatch, capsys):
    """PCS_HOST='' was taken (asyncio binds every interface for ''); `pcserve serve` then blamed --host."""
    with pytest.raises(ValueError, match="host"):
        Settings(host=" ")
    assert Settings(host=" 0.0.0.0 ").host == "0.0.0.0"
    monkeypatch.setenv("PCS_HOST", "")
    monkeypatch.setenv("PCS_MODEL_DIR", str(MODELS))
    assert cli_main(["serve"]) == 1
    err = capsys.readouterr().err
    assert "PCS_HOST=''" in err and "bind address" in err and "--host" not in err


def test_the_input_points_histogram_resolves_scenes_up_to_their_limit(make_settings):
    metrics = Metrics()
    limit = make_settings().max_scene_points
    metrics.points_in.observe(300_000)
    metrics.points_in.observe(limit)
    top = max(b for b in metrics.points_in._upper_bounds if b != float("inf"))
    assert top >= limit  # the largest scene allowed is in a bucket of its own, not only in +Inf
    assert metrics.registry.get_sample_value("pcs_input_points_bucket", {"le": "200000.0"}) == 0
    assert metrics.registry.get_sample_value("pcs_input_points_bucket", {"le": f"{top:.1f}"}) == 2


def _read_answer(sock, deadline_s: float = 20.0) -> bytes:
    import time

    sock.settimeout(0.5)
    data, end = b"", time.monotonic() + deadline_s
    while time.monotonic() < end:
        try:
            chunk = sock.recv(65536)
        except TimeoutError:
            continue
        if not chunk:
            break
        data += chunk
    return data


def test_a_request_cut_off_by_the_graceful_shutdown_timeout_gets_a_json_503(pipeline, scene_pipeline, make_settings):
    """uvicorn cancels what still runs when --timeout-graceful-shutdown is over; its own answer to such a request
    is a plain-text 500. Here a real uvicorn (1 s timeout) shuts down under an upload that stalled half way: the
    client gets the service's JSON 503 with the request id, and the server stops."""
    import json
    import socket
    import time

    import uvicorn

    from bench.server import listen

    app = create_app(make_settings(retry_after_s=7), pipeline_factory=lambda _: pipeline,
                     scene_factory=lambda _: scene_pipeline)
    sock = listen()
    port = sock.getsockname()[1]
    errors: list[logging.LogRecord] = []  # uvicorn's own error log: it had one traceback per request cut off
    catch = logging.Handler(logging.DEBUG)
    catch.emit = errors.append  # type: ignore[method-assign]
    uv_log = logging.getLogger("uvicorn.error")
    uv_log.addHandler(catch)
    server = uvicorn.Server(uvicorn.Config(app, log_level="error", log_config=None, timeout_graceful_shutdown=1))
    thread = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, daemon=True)
    thread.start()
    try:
        end = time.monotonic() + 60
        while not server.started and time.monotonic() < end:
            time.sleep(0.05)
        assert server.started
        client = socket.create_connection(("127.0.0.1", port))
        client.sendall(b"POST /complete HTTP/1.1\r\nHost: x\r\nContent-Type: application/octet-stream\r\n"
                       b"X-Request-ID: cut-off-1\r\nContent-Length: 1200\r\n\r\n" + bytes(120))  # 10% of it
        time.sleep(0.5)  # the request is in the app, waiting for the rest of its body
        server.should_exit = True
        answer = _read_answer(client)
        client.close()
    finally:
        server.should_exit = True
        thread.join(30)
        sock.close()
        uv_log.removeHandler(catch)
    assert not thread.is_alive()
    # uvicorn says it cancelled the task (an ERROR), and would log the cancellation the app lets through (the ASGI
    # contract: a cancelled task raises CancelledError) as "Exception in ASGI application" with a traceback: the
    # service's filter makes that one WARNING line, once (docs/deploy.md)
    assert any("graceful shutdown exceeded" in r.getMessage() and r.levelno == logging.ERROR for r in errors)
    assert not any("Exception in ASGI application" in r.getMessage() or r.exc_info for r in errors)
    cut = [r for r in errors if "cut off at the graceful-shutdown timeout" in r.getMessage()]
    assert len(cut) == 1 and cut[0].levelno == logging.WARNING
    head, _, body = answer.partition(b"\r\n\r\n")
    assert head.startswith(b"HTTP/1.1 503"), answer[:300]
    assert b"x-request-id: cut-off-1" in head.lower() and b"application/json" in head.lower()
    assert b"retry-after: 7" in head.lower()  # PCS_RETRY_AFTER_S, as the other not_ready answers (it said 1)
    error = json.loads(body)["error"]
    assert error["code"] == "not_ready" and "shut down" in error["message"]


def test_the_cut_off_filter_rewrites_only_a_cancelled_request():
    """Only uvicorn's ``Exception in ASGI application`` for the CancelledError of its graceful-shutdown timeout
    becomes a WARNING line: a real crash of the app keeps its ERROR and its traceback, and so do a cancellation that
    is not the server's and any other record that carries one."""
    import asyncio

    from service.logs import CutOffFilter

    def record(msg: str, exc: BaseException) -> logging.LogRecord:
        return logging.LogRecord("uvicorn.error", logging.ERROR, __file__, 1, msg, None, (type(exc), exc, None))

    shutdown = "Task cancelled, timeout graceful shutdown exceeded"  # what uvicorn cancels the task with
    cut = record("Exception in ASGI application\n", asyncio.CancelledError(shutdown))
    crash = record("Exception in ASGI application\n", ValueError("boom"))
    leaked = record("Exception in ASGI application\n", asyncio.CancelledError())  # not the server's: a bug
    other = record("something else", asyncio.CancelledError(shutdown))
    assert all(CutOffFilter().filter(r) for r in (cut, crash, leaked, other))  # nothing is dropped
    assert cut.levelno == logging.WARNING and cut.exc_info is None and "cut off" in cut.getMessage()
    for kept in (crash, leaked, other):
        assert kept.levelno == logging.ERROR and kept.exc_info is not None
