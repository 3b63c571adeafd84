"""The FastAPI app (:func:`create_app`): its two worker pools, exception handlers and routes,
grouped by what they serve (meta, memory queries, image requests, observations, the viewer),
wrapped in :class:`~clipfields.server._guard.Guard`.

The memory served and what the server read from it (:class:`~clipfields.server._adapter._RunView`)
are one pair, ``app.state.served``: every request reads the pair once when it starts, and
``POST /observe`` replaces it with the updated memory's in one assignment, so a request in
flight answers from the memory it started with to its end."""

from __future__ import annotations

import functools
import json
import time
from collections.abc import Callable
from typing import Annotated

import anyio
import numpy as np
from fastapi import Depends, FastAPI, File, Form, HTTPException, Request, UploadFile
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, RedirectResponse, Response
from fastapi.routing import APIRoute
from fastapi.staticfiles import StaticFiles
from starlette.requests import ClientDisconnect

from clipfields._version import __version__
from clipfields.errors import ClipFieldsError
from clipfields.server._adapter import MemoryWatch, _RunView, folder_stamp, prepare_memory
from clipfields.server._batch import MAX_BATCH, QueryBatcher
from clipfields.server._decode import (
    _decode_image,
    _depth_from_png,
    _http_text,
    _parse_json_field,
    _parse_observe_npz,
    _parse_segment_body,
    _validation_detail,
)
from clipfields.server._encode import _segment_bytes, _to_json
from clipfields.server._guard import Guard, require_token
from clipfields.server._limits import (
    DEFAULT_MAX_BODY_BYTES,
    DEFAULT_MAX_JSON_BYTES,
    DEFAULT_MAX_OBSERVE_FRAMES,
    DEFAULT_MAX_OBSERVE_PIXELS,
    DEFAULT_MAX_PIXELS,
    DEFAULT_MAX_QUEUED,
    DEFAULT_QUEUE_TIMEOUT_S,
    DEFAULT_REQUEST_TIMEOUT_S,
    MAX_TOP_K,
)
from clipfields.server._pools import (
    CheckedField,
    RequestAbandoned,
    WorkPool,
    checkpoint,
    default_workers,
)
from clipfields.server._schemas import (
    GotoRequest,
    InfoResponse,
    Intrinsics,
    Labels,
    ObserveResponse,
    Pose,
    QueryRequest,
    QueryResponse,
    ScoresRequest,
    SegmentRequest,
    SegmentResponse,
)
from clipfields.viewer import DEFAULT_MAX_POINTS, STATIC_DIR, encode_scores, object_list


def create_app(
    memory,
    *,
    token: str | None = None,
    max_body_bytes: int = DEFAULT_MAX_BODY_BYTES,
    max_json_bytes: int = DEFAULT_MAX_JSON_BYTES,
    max_pixels: int = DEFAULT_MAX_PIXELS,
    workers: int | None = None,
    heavy_workers: int | None = None,
    max_queued: int = DEFAULT_MAX_QUEUED,
    request_timeout: float | None = DEFAULT_REQUEST_TIMEOUT_S,
    max_viewer_points: int = DEFAULT_MAX_POINTS,
    run_name: str | None = None,
    batch_queries: bool = False,
    max_observe_frames: int = DEFAULT_MAX_OBSERVE_FRAMES,
    max_observe_pixels: int = DEFAULT_MAX_OBSERVE_PIXELS,
    queue_timeout: float | None = DEFAULT_QUEUE_TIMEOUT_S,
    watch_folder=None,
):
    """The ASGI app serving ``memory`` (a :class:`clipfields.memory.Memory` or look-alike).

    Args:
        memory: the loaded memory; shared by all requests (read-only); ``POST /observe``
            replaces it by its :meth:`~clipfields.memory.Memory.update` (a memory of a run
            folder only).
        token: bearer token every endpoint but ``/health`` (and the static viewer files,
            schema and docs) requires; None for none. Checked before the body is read.
        max_body_bytes: upload bodies (``/segment/upload``, ``/localize``, ``/observe``) over
            this get 413.
        max_json_bytes: JSON bodies over this get 413.
        max_pixels: images/depth maps with more pixels get 413 (checked on the image header,
            before decoding).
        workers: worker threads for text queries, goals and viewer scores (default
            :func:`default_workers`).
        heavy_workers: worker threads for image requests (decoding, segmentation, localize);
            default ``max(1, workers // 2)``. A separate pool: uploads never hold the threads
            small queries need.
        max_queued: requests that may wait for a worker of each pool; more get 429. With
            ``batch_queries``, text queries wait in batches (up to 64 a batch):
            ``max_queued`` x 64 of them may wait.
        request_timeout: seconds of work a request may take once a worker starts it (checked
            between chunks of work); past it the request is abandoned with 503. None: no limit.
        max_viewer_points: cap on the points sent to the viewer.
        run_name: the run's name shown in ``/info`` and the viewer.
        batch_queries: answer concurrent text queries in batches
            (:class:`~clipfields.server._batch.QueryBatcher`): 50 clients are served without
            429s at ~1.6x the rate, but the server's RSS after a mixed soak varied more (up to
            +19% against +6% one by one, not a leak by a 600-request run), so it is off by
            default until that is understood.
        max_observe_frames: frames one ``/observe`` upload may carry; more get 413.
        max_observe_pixels: pixels of all frames of one ``/observe`` upload together; more
            get 413 (each frame also within ``max_pixels``).
        queue_timeout: seconds a request may wait for a worker of its pool; past it 503 with
            ``Retry-After`` (None: no limit).
        watch_folder: the folder ``memory`` was loaded from (:func:`~clipfields.server.serve`
            gives it): every request first checks its files are still those
            (:class:`~clipfields.server._adapter.MemoryWatch`); once they changed (an
            export with ``overwrite=True`` onto it, a ``cp`` into it) requests get 503 while
            the folder is loaded again, whole, on a heavy worker, and then the new memory is
            served. None: not watched.

    Returns:
        The app, wrapped in :class:`Guard` (token and body-size checks before the body is read;
        an ASGI callable with ``.fastapi`` holding the FastAPI app and ``.state`` its state).
    """
    if token is not None and not token.strip():
        raise ClipFieldsError("the bearer token is empty: give a non-empty token or none")
    workers = workers or default_workers()
    heavy_workers = heavy_workers or max(1, workers // 2)
    light = WorkPool("light", workers, max_queued, trim="idle", queue_timeout=queue_timeout)
    heavy = WorkPool("heavy", heavy_workers, max_queued, trim="each", queue_timeout=queue_timeout)
    _check_field(memory)
    run = _RunView(memory, max_viewer_points, run_name)

    app = FastAPI(
        title="clipfields",
        version=__version__,
        description=(
            "A CLIP-Fields semantic spatial memory: ask where things are, get 3D points "
            "(metres, world frame). Errors are JSON `{detail}` with a 4xx status (503 when a "
            "request passed the server's time limit)."
        ),
    )
    app.router.route_class = _json_route_class(light)  # before any route is added
    app.state.memory = memory
    app.state.run = run
    app.state.served = (memory, run)  # swapped as one by /observe
    app.state.updating = False  # one /observe at a time (set and read on the event loop)
    app.state.viewer = {"max_points": max_viewer_points, "run_name": run_name}
    app.state.token = token
    app.state.pools = {"light": light, "heavy": heavy}
    app.state.limits = {
        "max_body_bytes": int(max_body_bytes),
        "max_json_bytes": int(max_json_bytes),
        "max_pixels": int(max_pixels),
        "request_timeout_s": request_timeout,
        "queue_timeout_s": queue_timeout,
        "max_observe_frames": int(max_observe_frames),
        "max_observe_pixels": int(max_observe_pixels),
    }

    watch = None if watch_folder is None else MemoryWatch(watch_folder, memory)
    app.state.watch = watch
    app.state.reload_task = None

    def reload_work():
        import clipfields

        before = folder_stamp(watch.root)
        new = prepare_memory(clipfields.load(watch.root, progress=False))
        if folder_stamp(watch.root) != before:
            raise ClipFieldsError("its files changed again while it was loaded")
        _check_field(new)
        view = _RunView(new, app.state.viewer["max_points"], app.state.viewer["run_name"])
        app.state.served = (new, view)  # the swap: one assignment
        app.state.memory, app.state.run = new, view
        watch.served_as(new)

    async def reload_job():
        try:
            await heavy.run(None, reload_work, None)
        except Exception as e:  # noqa: BLE001 - said in the next 503s; retried on a request
            watch.problem = f"{type(e).__name__}: {e}"[:300]
        finally:
            watch.reloading = False

    def start_reload():
        import asyncio

        app.state.reload_task = asyncio.get_running_loop().create_task(reload_job())

    def served(check: bool = True):
        """``(memory, run view)`` being served now (one read: a consistent pair); on the event
        loop (``check``) 503 while the memory's files changed (``watch_folder``)."""
        if check and watch is not None:
            watch.check(start_reload)
        return app.state.served

    app.state.batcher = None
    if batch_queries and hasattr(memory, "query_many"):  # (a look-alike may answer one by one)

        def answer(key, texts):
            mode, top_k = key
            mem = served(check=False)[0]  # (a worker thread: checked when the query came)
            return [_to_json(r) for r in mem.query_many(texts, mode=mode, top_k=top_k)]

        app.state.batcher = QueryBatcher(light, answer, max_waiting=max_queued * MAX_BATCH,
                                         timeout=request_timeout)  # fmt: skip
    cpu = _runner(light, request_timeout)
    _error_handlers(app)
    _meta_routes(app, served)
    _query_routes(app, served, cpu)
    _image_routes(app, served, cpu, heavy, max_pixels)
    _observe_routes(app, served, heavy)
    _viewer_routes(app, served, cpu)

    wrapped = Guard(app, max_body_bytes, max_json_bytes, token=token)
    wrapped.fastapi = app
    wrapped.state = app.state
    return wrapped


class _ClientGone(Exception):
    """The client of a request disconnected while its work waited or ran."""


#: Every endpoint that touches the run depends on the token (documented in the schema; the
#: check itself happens earlier, in :class:`Guard`).
_AUTH = [Depends(require_token)]


def _check_field(memory) -> None:
    """Wrap ``memory``'s field so every forward pass checks for abandonment (lazily)."""
    if hasattr(memory, "wrap_field"):
        memory.wrap_field(lambda f: f if isinstance(f, CheckedField) else CheckedField(f))


#: JSON bodies at least this long (bytes) are parsed on a light worker thread, not the loop.
_JSON_OFF_LOOP_BYTES = 64 * 1024


def _json_route_class(light: WorkPool) -> type[APIRoute]:
    """A FastAPI route class whose JSON bodies of :data:`_JSON_OFF_LOOP_BYTES` or more are
    parsed on one of ``light``'s threads: parsing a 4 MB body takes ~0.1-0.4 s and holds the
    interpreter lock, but in a thread it yields the lock every few milliseconds, so
    ``/health`` and the other requests on the event loop go on meanwhile. (FastAPI then finds
    the parsed body in Starlette's cache; a body that does not parse is left to FastAPI,
    which refuses it as before.)"""

    class OffLoopJSONRoute(APIRoute):
        def get_route_handler(self):
            handler = super().get_route_handler()
            if self.body_field is None:  # no body FastAPI parses (e.g. /segment parses its own)
                return handler

            async def parse_then_handle(request: Request):
                ctype = request.headers.get("content-type", "")
                if request.method == "POST" and "json" in ctype:
                    body = await request.body()
                    if len(body) >= _JSON_OFF_LOOP_BYTES:
                        try:
                            value = await anyio.to_thread.run_sync(
                                json.loads, body, limiter=light.limiter
                            )
                        except Exception:  # noqa: BLE001 - FastAPI parses it again and says why
                            pass
                        else:
                            request._json = value  # Starlette's cache of request.json()
                return await handler(request)

            return parse_then_handle

    return OffLoopJSONRoute


def _runner(light: WorkPool, request_timeout: float | None):
    """The app's ``cpu(request, fn, *args, pool=light, **kwargs)``."""

    async def cpu(request: Request, fn: Callable, *args, pool: WorkPool = light, **kwargs):
        """``fn(*args, **kwargs)`` on a worker of ``pool``; abandoned on disconnect/timeout."""
        try:
            return await pool.run(request, functools.partial(fn, *args, **kwargs), request_timeout)
        except RequestAbandoned:
            raise _ClientGone() from None

    return cpu


def _need_visual(run: _RunView, mode: str):
    """409 when ``mode`` needs CLIP and the run has no visual head."""
    if mode != "semantic" and not run.visual:
        reason = run.info.get("visual_disabled_reason")
        raise HTTPException(
            409,
            f"mode {mode!r} needs CLIP, but this run has no visual head"
            + (f" ({reason})" if reason else "")
            + "; use mode 'semantic'",
        )


def _error_handlers(app: FastAPI) -> None:
    """A user error from the memory -> 422; a client gone (while its work waited or ran, or
    before its body arrived) -> 499; validation -> 422 + errors."""

    @app.exception_handler(ClipFieldsError)
    async def _user_error(request: Request, exc: ClipFieldsError):
        return JSONResponse({"detail": str(exc)}, status_code=422)

    @app.exception_handler(_ClientGone)
    @app.exception_handler(ClientDisconnect)  # mid-body, or its body's deadline passed
    async def _gone(request: Request, exc: Exception):
        return Response(status_code=499)  # nobody reads it: the client left

    @app.exception_handler(RequestValidationError)
    async def _validation_error(request: Request, exc: RequestValidationError):
        detail, errors = _validation_detail(exc.errors())
        return JSONResponse({"detail": detail, "errors": errors}, status_code=422)


def _meta_routes(app: FastAPI, served) -> None:
    """``GET /health`` and ``GET /info``."""

    @app.get("/health", tags=["meta"])
    async def health() -> dict:
        """Liveness probe (no token needed): ``status``, and per worker pool its threads,
        running and queued requests, and counts of finished / abandoned (client gone) /
        timed-out / refused (queue full) requests; ``query_batches``: text queries waiting
        for a batch, batches running, and counts of batches, queries, the largest batch and
        the queries refused."""
        out = {"status": "ok", "pools": {k: p.snapshot() for k, p in app.state.pools.items()}}
        if app.state.batcher is not None:
            out["query_batches"] = app.state.batcher.snapshot()
        return out

    @app.get("/info", tags=["meta"], dependencies=_AUTH, response_model=InfoResponse)
    async def info():
        """Run metadata: vocabulary, encoders, bounds, point count, available modes."""
        return {**served()[1].info, "limits": app.state.limits}


def _query_routes(app: FastAPI, served, cpu) -> None:
    """``POST /query`` and ``POST /goto`` (light pool)."""

    batcher = app.state.batcher

    @app.post("/query", tags=["memory"], dependencies=_AUTH, response_model=QueryResponse)
    async def query(req: QueryRequest, request: Request):
        """Where is ``text``? The best point (metres, world frame), its score and the top k.
        Concurrent queries are answered in batches (one pass over the store for a batch)."""
        memory, run = served()
        _need_visual(run, req.mode)
        if batcher is not None:
            return await batcher.submit((req.mode, req.top_k), req.text)
        result = await cpu(request, memory.query, req.text, mode=req.mode, top_k=req.top_k)
        return _to_json(result)

    @app.post("/goto", tags=["memory"], dependencies=_AUTH)
    async def goto(req: GotoRequest, request: Request) -> dict:
        """Where to stand to look at ``text`` (or ``xyz``): the memory's look-at goal."""
        memory, run = served()
        target = req.text if req.text is not None else np.asarray(req.xyz, dtype=np.float64)
        if req.text is not None:
            _need_visual(run, req.mode)
        up = None if req.up is None else np.asarray(req.up, dtype=np.float64)
        return _to_json(await cpu(request, memory.look_at, target, up=up, mode=req.mode))


def _segment_work(memory, depth_fn, pose, K, labels) -> bytes:
    """Decode, segment and encode in one worker call; checkpoints between the stages."""
    depth = depth_fn()
    checkpoint()
    result = memory.segment(
        depth,
        np.asarray(pose, dtype=np.float64),
        np.asarray(K, dtype=np.float64),
        labels=None if labels is None else list(labels),
    )  # the memory validates the view (rigid pose, pinhole K that fits the image): 422
    checkpoint()
    return _segment_bytes(result)


_SEGMENT_SCHEMA = {
    "requestBody": {
        "required": True,
        "content": {"application/json": {"schema": SegmentRequest.model_json_schema()}},
    }
}


def _image_routes(app: FastAPI, served, cpu, heavy: WorkPool, max_pixels: int):
    """``POST /segment``, ``POST /segment/upload`` and ``POST /localize`` (heavy pool)."""

    @app.post(
        "/segment",
        tags=["memory"],
        dependencies=_AUTH,
        response_model=SegmentResponse,
        openapi_extra=_SEGMENT_SCHEMA,
    )
    async def segment(request: Request):
        """Label every pixel of a depth frame (body: :class:`SegmentRequest`, depth in metres
        as a JSON array). Parsed and checked in a worker thread, not on the event loop."""
        memory = served()[0]
        body = await request.body()

        def work():
            d, p, k, lab = _parse_segment_body(body, max_pixels)
            return _segment_work(memory, lambda: d, p, k, lab)

        return Response(await cpu(request, work, pool=heavy), media_type="application/json")

    @app.post(
        "/segment/upload", tags=["memory"], dependencies=_AUTH, response_model=SegmentResponse
    )
    async def segment_upload(
        request: Request,
        depth: Annotated[UploadFile, File(description="16-bit PNG, millimetres (0 invalid).")],
        pose: Annotated[str, Form(description="JSON [4][4] camera-to-world.")],
        intrinsics: Annotated[str, Form(description="JSON [3][3] pinhole, pixels.")],
        labels: Annotated[str | None, Form(description="JSON list of labels (optional).")] = None,
    ):
        """Label every pixel of a depth frame uploaded as a 16-bit PNG (millimetres)."""
        memory = served()[0]
        p = _parse_json_field(pose, "pose", Pose)
        k = _parse_json_field(intrinsics, "intrinsics", Intrinsics)
        lab = None
        if labels is not None and labels.strip():
            lab = _parse_json_field(labels, "labels", Labels)
            lab = None if lab is None else [_http_text(s, "labels") for s in lab]
        data = await depth.read()
        body = await cpu(
            request,
            _segment_work,
            memory,
            lambda: _depth_from_png(data, max_pixels),
            p,
            k,
            lab,
            pool=heavy,
        )
        return Response(body, media_type="application/json")

    @app.post("/localize", tags=["memory"], dependencies=_AUTH)
    async def localize(
        request: Request,
        image: Annotated[UploadFile, File(description="An RGB image (PNG or JPEG).")],
        top_k: Annotated[int, Form(ge=1, le=MAX_TOP_K)] = 5,
    ) -> dict:
        """Where was this picture taken / what does it show? Best matching points (needs CLIP)."""
        memory, run = served()
        _need_visual(run, "visual")
        data = await image.read()

        def work():
            rgb = np.asarray(_decode_image(data, "image", max_pixels).convert("RGB"))
            checkpoint()
            return _to_json(memory.localize(rgb, top_k=top_k))

        return await cpu(request, work, pool=heavy)


_OBSERVE_FILE = (
    "An .npz archive (numpy.savez or savez_compressed; nothing is unpickled) of the new "
    "frames: rgb [N,H,W,3] uint8; depth [N,H,W] float metres (0 invalid) or uint16 "
    "millimetres; K [3,3] pinhole intrinsics (pixels) of all frames; pose [N,4,4] "
    "camera-to-world (metres, OpenCV camera axes); labels [N,H,W] integer ids into "
    "label_names [L] (strings; id 0: the everything-else class)."
)


def _observe_routes(app: FastAPI, served, heavy: WorkPool) -> None:
    """``POST /observe`` (heavy pool, one at a time)."""

    @app.post("/observe", tags=["memory"], dependencies=_AUTH, response_model=ObserveResponse)
    async def observe(
        request: Request,
        frames: Annotated[UploadFile, File(description=_OBSERVE_FILE)],
    ):
        """Add observations: new posed, labelled frames of the served run's place are folded
        into it (:meth:`clipfields.memory.Memory.update`: what they see gone is carved away,
        what is new added, the field fine-tuned; the run folder gains ``updates/NNN``), then
        the updated memory is served in place of the old one, at once for every new request
        (requests in flight finish on the old one). The upload is checked whole before
        anything is written (4xx naming the frame). One update at a time: 409 while one runs;
        409 for a memory that cannot be updated (an exported one). Not bounded by the
        server's ``request_timeout`` (an update takes seconds to minutes); once started it
        finishes, and is served, even if the client leaves."""
        memory = served()[0]
        if not getattr(memory, "can_update", False):
            raise HTTPException(409, "this memory cannot be updated: the server serves an "
                                     "exported memory (or one built in RAM), not a run "
                                     "folder; serve the run to add observations")  # fmt: skip
        if app.state.updating:
            raise HTTPException(409, "an update is already running (one /observe at a time); "
                                     "retry when it is done")  # fmt: skip
        app.state.updating = True
        try:
            data = await frames.read()
            limits = app.state.limits

            def work():
                t0 = time.perf_counter()
                fr, names = _parse_observe_npz(data, limits["max_observe_frames"],
                                               limits["max_pixels"],
                                               limits["max_observe_pixels"])  # fmt: skip
                checkpoint()  # the client left while it was parsed: nothing written yet
                import torch

                with torch.inference_mode(False), torch.enable_grad():  # it trains
                    new = served(check=False)[0].update(fr, label_names=names,
                                                        progress=False)  # fmt: skip
                prepare_memory(new)  # encoders shared (already serialised), KD-tree built
                _check_field(new)
                view = _RunView(new, app.state.viewer["max_points"],
                                app.state.viewer["run_name"])  # fmt: skip
                app.state.served = (new, view)  # the swap: one assignment
                app.state.memory, app.state.run = new, view
                if app.state.watch is not None:
                    app.state.watch.served_as(new)
                res = new.last_update
                return {"update": res.update, "seen": res.seen, "carved": res.carved,
                        "kept": res.kept, "added": res.added, "relabelled": res.relabelled,
                        "new_labels": list(res.new_labels), "steps": int(res.train.step),
                        "seconds": round(time.perf_counter() - t0, 3),
                        "point_count": view.point_count}  # fmt: skip

            try:
                return await heavy.run(request, work, None)
            except RequestAbandoned:
                raise _ClientGone() from None
        finally:
            app.state.updating = False


def _viewer_routes(app: FastAPI, served, cpu) -> None:
    """The viewer's page (``/``, ``/viewer``, ``/viewer/``), its data (``/viewer/points``,
    ``/viewer/scores``, ``/viewer/objects``) and static files (``/viewer/static/``)."""

    @app.get("/", include_in_schema=False)
    async def root():
        return RedirectResponse("/viewer/")

    @app.get("/viewer", include_in_schema=False)
    async def viewer_slash():
        return RedirectResponse("/viewer/")

    @app.get("/viewer/", include_in_schema=False)
    async def viewer_page():
        return Response((STATIC_DIR / "index.html").read_bytes(), media_type="text/html")

    @app.get(
        "/viewer/points",
        tags=["viewer"],
        dependencies=_AUTH,
        response_class=Response,
        responses={200: {"content": {"application/octet-stream": {}}}},
    )
    async def viewer_points():
        """The scene cloud for the viewer (binary; see :func:`clipfields.viewer.encode_points`)."""
        return Response(served()[1].viewer_payload, media_type="application/octet-stream")

    @app.post(
        "/viewer/scores",
        tags=["viewer"],
        dependencies=_AUTH,
        response_class=Response,
        responses={200: {"content": {"application/octet-stream": {}}}},
    )
    async def viewer_scores(req: ScoresRequest, request: Request):
        """Per-point scores of a query for the viewer's points (binary float32)."""
        memory, run = served()
        _need_visual(run, req.mode)

        def work():
            result = memory.query(req.text, mode=req.mode, top_k=1)
            return encode_scores(np.asarray(result.scores)[run.viewer_index])

        return Response(await cpu(request, work), media_type="application/octet-stream")

    @app.get("/viewer/objects", tags=["viewer"], dependencies=_AUTH)
    async def viewer_objects(request: Request) -> dict:
        """The scene's objects (label, point count, box, first and last capture seen) and what
        the latest update changed (new, moved, gone): :func:`clipfields.viewer.object_list`."""
        return await cpu(request, object_list, served()[0])

    app.mount("/viewer/static", StaticFiles(directory=STATIC_DIR), name="viewer-static")
