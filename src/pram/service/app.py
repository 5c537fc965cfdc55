"""The ASGI app of `pram serve` (Starlette): routes, request checks, answers.

Every localization runs on the WorkerPool, never on the event loop. A request is admitted only while
fewer than workers + queue_size localize requests are in the service (uploading, waiting or
running); past that it gets 503 with Retry-After before its body is read, so memory stays bounded
under any offered load.
"""
from __future__ import annotations

import asyncio
import hmac
import io
import logging
import signal
import threading
import time
from contextlib import asynccontextmanager
from dataclasses import dataclass, field
from typing import Any, Awaitable, Callable

import numpy as np
from starlette.applications import Starlette
from starlette.datastructures import UploadFile
from starlette.formparsers import MultiPartException, MultiPartParser
from starlette.requests import ClientDisconnect, Request
from starlette.responses import HTMLResponse, JSONResponse, Response
from starlette.routing import Route

from .. import PramError
from ..config import ServeConfig
from ..geometry import Camera, parse_camera
from ..io_utils import decode_image
from ..localization.base import LocalizationResult
from .maps import MapRegistry, ServedMap
from .metrics import CONTENT_TYPE_LATEST, ServiceMetrics
from .tracks import TRACK_ID, ServedTrack, TrackRegistry
from .workers import Overloaded, ShuttingDown, WorkerPool, default_workers

logger = logging.getLogger("pram")

BODY_TIMEOUT_S = 60.0  # a client that takes longer to upload one image is dropped (408)
TRACK_TURN_TIMEOUT_S = 120.0  # a frame waits at most this long for the previous frame of its track


class RequestError(Exception):
    """An answer other than 200: status, a short machine-readable kind, a one-line message."""

    def __init__(self, status: int, kind: str, message: str, headers: dict[str, str] | None = None):
        super().__init__(message)
        self.status, self.kind, self.message, self.headers = status, kind, message, headers or {}


@dataclass
class ServiceState:
    maps: MapRegistry
    pool: WorkerPool
    cfg: ServeConfig
    token: str | None
    metrics: ServiceMetrics = field(default_factory=ServiceMetrics)
    torch_threads: int | None = None  # per worker, as `serve` set it (None: left as the process had it)
    admitted: int = 0  # localize and track requests in the service (event-loop thread only)
    closing: bool = False
    figures: dict[tuple[str, int], str] = field(default_factory=dict)  # (map, generation) -> plotly JSON
    tracks: TrackRegistry = field(default_factory=lambda: TrackRegistry(  # POST /v1/track
        ServeConfig.max_tracks, ServeConfig.track_idle_timeout_s))


# ------------------------------------------------------------------------------------------------
# pieces of a localize request


def pose_answer(served: ServedMap, res: LocalizationResult, image_size: tuple[int, int],
                timings: dict[str, float]) -> dict[str, Any]:
    """The fields /v1/localize and /v1/track answer alike from a localized image, tracked or not (pose
    None when not localized); timings: the service's own, besides the result's stages."""
    ok = bool(res.success)
    return {
        "success": ok,
        "map": served.name,
        "map_generation": served.generation,
        "landmark": None if res.landmark is None else int(res.landmark),
        "qvec": None if not ok else [float(v) for v in res.qvec],  # world->camera, w x y z
        "tvec": None if not ok else [float(v) for v in np.asarray(res.t, np.float64).reshape(3)],
        "center": None if not ok else [float(v) for v in res.center],  # camera centre in the map
        "num_inliers": int(res.num_inliers),
        "num_matches": int(res.num_matches),
        "image_size": list(image_size),
        "timings_ms": {**{k: float(v) for k, v in res.timings_ms.items()}, **timings},
    }


def result_json(res: LocalizationResult, served: ServedMap, image_size: tuple[int, int],
                timings: dict[str, float]) -> dict[str, Any]:
    ok = bool(res.success)
    return {
        **pose_answer(served, res, image_size, timings),
        "scene": res.scene,
        "confidence": float(res.confidence),  # LocalizationResult.confidence
        "candidates": [int(c) for c in res.candidates],
        "reason": None if ok else (res.reason or "not localized"),
    }


def image_pixels(data: bytes) -> int | None:
    """Width x height from the image header, without decoding (None: not a format PIL reads)."""
    import warnings
    from PIL import Image
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)
            with Image.open(io.BytesIO(data)) as im:
                w, h = im.size
        return int(w) * int(h)
    except Image.DecompressionBombError:
        return 1 << 62
    except Exception:  # noqa: BLE001 - not recognisable: decode_image gives the real answer
        return None


def decode_checked(data: bytes, camera: Camera, max_pixels: int) -> tuple[np.ndarray, tuple[int, int], float]:
    """On a worker: decode and check the upload as `pram localize` reads an image. Returns (image,
    (w, h), decode ms)."""
    t0 = time.perf_counter()
    try:
        image = decode_image(data, "the uploaded 'image'")
    except PramError as e:
        raise RequestError(400, "bad_image", str(e)) from None
    h, w = image.shape[:2]
    if w * h > max_pixels:
        raise RequestError(413, "too_many_pixels", f"the image is {w}x{h} = {w * h:,} pixels, more than the "
                                                   f"{max_pixels:,} this service accepts")
    if (camera.width, camera.height) != (w, h):
        raise RequestError(400, "camera_mismatch", f"the camera is for {camera.width}x{camera.height} images "
                                                   f"but the image is {w}x{h}")
    return image, (w, h), (time.perf_counter() - t0) * 1000


def localize_job(served: ServedMap, data: bytes, camera: Camera, max_pixels: int):
    """On a worker: decode, check, localize (as `pram localize` does: same decoding, same Localizer)."""
    image, size, decode_ms = decode_checked(data, camera, max_pixels)
    return served.localize(image, camera), size, decode_ms


def track_job(served: ServedMap, track: ServedTrack, ticket: int, data: bytes, camera: Camera, max_pixels: int):
    """On a worker: decode, check, and run the track's next frame. Frames of one track run one at a
    time in the order they came in (`ticket`, drawn when the request was handed to the pool); frames
    of other tracks and localizations run beside them on the map's shared Localizer."""
    try:
        image, size, decode_ms = decode_checked(data, camera, max_pixels)
        if not track.wait_turn(ticket, TRACK_TURN_TIMEOUT_S):
            raise RequestError(503, "track_busy", f"the previous frame of track {track.track_id!r} did not finish "
                                                  f"in {TRACK_TURN_TIMEOUT_S:.0f} s", {"Retry-After": "5"})
        frame = track.tracker.track(image, camera, f"{track.track_id}/{track.tracker.num_frames}")
    finally:
        track.release(ticket)
    return frame, track, size, decode_ms


def frame_json(frame: LocalizationResult, track: ServedTrack, served: ServedMap, image_size: tuple[int, int],
               timings: dict[str, float]) -> dict[str, Any]:
    ok = frame.success
    return {
        **pose_answer(served, frame, image_size, timings),
        "track": track.track_id,
        "frame_index": frame.frame_index,
        "mode": frame.mode,  # tracked | relocalized | lost
        "num_keypoints": int(frame.num_keypoints),
        "reason": None if ok else (frame.reason or "lost"),
        "note": frame.note or None,  # why a localized frame was relocalized, or its tracked pose kept
    }


async def read_body(request: Request, limit: int) -> bytes:
    """The body, at most `limit` bytes (413 past it). An oversized body is still read and dropped up
    to 4 x limit, so that a plain client that sends it all before reading gets the 413, not a reset."""
    declared = request.headers.get("content-length")
    too_large = None
    if declared is not None:
        try:
            n = int(declared)
        except ValueError:
            raise RequestError(400, "bad_request", "invalid Content-Length header") from None
        if n > limit:
            too_large = RequestError(413, "upload_too_large", f"the upload is {n:,} bytes, more than the "
                                                              f"{limit:,} this service accepts")
            if n > 4 * limit:
                raise too_large
    chunks, size = [], 0

    async def collect():
        nonlocal size, too_large
        async for chunk in request.stream():
            size += len(chunk)
            if size > limit and too_large is None:
                too_large = RequestError(413, "upload_too_large", f"the upload is more than the {limit:,} "
                                                                  f"bytes this service accepts")
            if too_large is not None:
                chunks.clear()
                if size > 4 * limit:
                    break
            else:
                chunks.append(chunk)
    try:
        await asyncio.wait_for(collect(), BODY_TIMEOUT_S)
    except asyncio.TimeoutError:
        raise RequestError(408, "upload_timeout", f"the upload took longer than {BODY_TIMEOUT_S:.0f} s") from None
    if too_large is not None:
        raise too_large
    return b"".join(chunks)


async def discard_body(request: Request, limit: int, timeout_s: float = 5.0) -> None:
    async def drop():
        size = 0
        async for chunk in request.stream():
            size += len(chunk)
            if size > 4 * limit:
                return
    try:
        await asyncio.wait_for(drop(), timeout_s)
    except (asyncio.TimeoutError, ClientDisconnect):
        pass


async def parse_form(request: Request, body: bytes) -> dict[str, Any]:
    ctype = request.headers.get("content-type", "")
    if not ctype.lower().startswith("multipart/form-data"):
        raise RequestError(400, "bad_form", "expected a multipart/form-data body with an 'image' file and a "
                                            "'camera' field")

    async def stream():
        yield body
        yield b""
    try:
        form = await MultiPartParser(request.headers, stream(), max_files=2, max_fields=8,
                                     max_part_size=64 * 1024).parse()
    except MultiPartException as e:
        raise RequestError(400, "bad_form", f"malformed multipart body: {e.message}") from None
    out: dict[str, Any] = {}
    for key, value in form.multi_items():
        if key in out:
            raise RequestError(400, "bad_form", f"the field {key!r} is given twice")
        out[key] = value
    return out


# ------------------------------------------------------------------------------------------------
# endpoints


Handler = Callable[[Request, ServiceState], Awaitable[Response]]


@dataclass
class Job:
    """What a request runs on the pool: fn(*args); `refused` is called when the pool refuses it."""
    fn: Callable[..., Any]
    args: tuple
    refused: Callable[[], None] | None = None


def endpoint(name: str, protected: bool = True) -> Callable[[Handler], Callable[[Request], Awaitable[Response]]]:
    """Auth, error answers and request counting around a handler."""
    def wrap(fn: Handler):
        async def run(request: Request) -> Response:
            state: ServiceState = request.app.state.pram
            try:
                if protected and state.token is not None:
                    check_token(request, state.token)
                response = await fn(request, state)
            except RequestError as e:
                response = error_response(state, e)
            except ClientDisconnect:
                response = error_response(state, RequestError(400, "client_disconnected", "the client went away"))
            except Exception as e:  # noqa: BLE001 - one JSON line for the client, the traceback in the log
                logger.exception("%s failed", name)
                response = error_response(state, RequestError(500, "internal", f"{type(e).__name__}: {e}"))
            state.metrics.requests.labels(name, str(response.status_code)).inc()
            return response
        return run
    return wrap


def check_token(request: Request, token: str) -> None:
    auth = request.headers.get("authorization", "")
    scheme, _, given = auth.partition(" ")
    if scheme.lower() != "bearer" or not given:
        raise RequestError(401, "unauthorized", "this service needs 'Authorization: Bearer <token>'",
                           {"WWW-Authenticate": "Bearer"})
    if not hmac.compare_digest(given.strip().encode(), token.encode()):
        raise RequestError(401, "unauthorized", "wrong bearer token", {"WWW-Authenticate": "Bearer"})


def error_response(state: ServiceState, e: RequestError) -> JSONResponse:
    state.metrics.errors.labels(e.kind).inc()
    if e.status >= 500:
        logger.warning("%d %s: %s", e.status, e.kind, e.message)
    else:
        logger.info("%d %s: %s", e.status, e.kind, e.message)
    return JSONResponse({"error": e.kind, "detail": e.message}, status_code=e.status, headers=e.headers)


def lookup_map(state: ServiceState, name: str | None) -> ServedMap:
    try:
        return state.maps.get(name)
    except KeyError:
        raise RequestError(404, "unknown_map", f"unknown map {name!r} (served: "
                                               f"{', '.join(state.maps.names())})") from None


async def run_query(request: Request, state: ServiceState,
                    make_job: Callable[[dict[str, Any], ServedMap, Camera, bytes], "Job"]) -> tuple:
    """Admission, upload and form checks shared by /v1/localize and /v1/track; then the job
    `make_job(form, served, camera, data)` gives runs on the pool. Returns (its result, queue ms,
    served map, seconds since the request came in)."""
    t0 = time.perf_counter()
    overloaded = RequestError(503, "overloaded", "the service is at capacity; retry later",
                              {"Retry-After": str(state.pool.retry_after_s())})
    if state.closing or state.admitted >= state.pool.capacity:
        # read and drop the body (nothing is kept) so a client that sends it all first gets the 503
        await discard_body(request, int(state.cfg.max_upload_mb * 1024 * 1024))
        if state.closing:
            raise RequestError(503, "shutting_down", "the service is shutting down", {"Retry-After": "5"})
        raise overloaded
    state.admitted += 1
    try:
        body = await read_body(request, int(state.cfg.max_upload_mb * 1024 * 1024))
        form = await parse_form(request, body)
        del body
        upload = form.get("image")
        if not isinstance(upload, UploadFile):
            raise RequestError(400, "missing_image", "missing the 'image' file field")
        cam_text = form.get("camera")
        if not isinstance(cam_text, str) or not cam_text.strip():
            raise RequestError(400, "missing_camera", "missing the 'camera' field ('MODEL W H PARAMS...')")
        map_name = form.get("map")
        if map_name is not None and not isinstance(map_name, str):
            raise RequestError(400, "bad_form", "the 'map' field must be text")
        served = lookup_map(state, map_name.strip() if map_name and map_name.strip() else None)
        try:
            camera = parse_camera(cam_text)
        except PramError as e:
            raise RequestError(400, "bad_camera", f"camera: {e}") from None
        data = await upload.read()
        await upload.close()
        if not data:
            raise RequestError(400, "bad_image", "the uploaded 'image' is empty")
        pixels = image_pixels(data)
        if pixels is not None and pixels > state.cfg.max_pixels:
            raise RequestError(413, "too_many_pixels", f"the image has {pixels:,} pixels, more than the "
                                                       f"{state.cfg.max_pixels:,} this service accepts")
        job = make_job(form, served, camera, data)  # no await from here to submit: jobs keep their order
        try:
            fut = state.pool.submit(job.fn, *job.args)
        except (Overloaded, ShuttingDown) as e:
            if job.refused is not None:
                job.refused()
            if isinstance(e, Overloaded):
                raise overloaded from None
            raise RequestError(503, "shutting_down", "the service is shutting down", {"Retry-After": "5"}) from None
        del data, job
        result, queue_ms = await fut
    finally:
        state.admitted -= 1
    return result, queue_ms, served, time.perf_counter() - t0


@endpoint("localize")
async def localize(request: Request, state: ServiceState) -> Response:
    (res, size, decode_ms), queue_ms, served, elapsed = await run_query(
        request, state, lambda form, served, camera, data: Job(localize_job, (served, data, camera,
                                                                              state.cfg.max_pixels)))
    state.metrics.latency.observe(elapsed)
    state.metrics.localizations.labels(served.name, "success" if res.success else "failure").inc()
    return JSONResponse(result_json(res, served, size, {"decode": decode_ms, "queue": queue_ms,
                                                        "server": elapsed * 1000}))


def _track_job(state: ServiceState, form: dict[str, Any], served: ServedMap, camera: Camera, data: bytes) -> Job:
    """The frame's job; its ticket is drawn here, on the event loop, in the order frames are handed to
    the pool."""
    track = _track_of(state, form, served)
    ticket = track.ticket()
    return Job(track_job, (served, track, ticket, data, camera, state.cfg.max_pixels),
               refused=lambda: track.release(ticket))


def _track_of(state: ServiceState, form: dict[str, Any], served: ServedMap) -> ServedTrack:
    track_id = form.get("track")
    if not isinstance(track_id, str) or not TRACK_ID.fullmatch(track_id.strip()):
        raise RequestError(400, "bad_track", "the 'track' field must be 1-64 characters of A-Z a-z 0-9 . _ : - "
                                             "(one id per video stream)")
    reset = form.get("reset", "")
    reset = reset.strip().lower() if isinstance(reset, str) else None
    if reset not in ("", "0", "1", "true", "false"):
        raise RequestError(400, "bad_form", "the 'reset' field must be 0 / 1 / true / false")
    return state.tracks.get(served, track_id.strip(), reset=reset in ("1", "true"))


@endpoint("track")
async def track(request: Request, state: ServiceState) -> Response:
    (frame, served_track, size, decode_ms), queue_ms, served, elapsed = await run_query(
        request, state, lambda form, served, camera, data: _track_job(state, form, served, camera, data))
    state.metrics.latency.observe(elapsed)
    state.metrics.localizations.labels(served.name, "success" if frame.success else "failure").inc()
    return JSONResponse(frame_json(frame, served_track, served, size, {"decode": decode_ms, "queue": queue_ms,
                                                                        "server": elapsed * 1000}))


@endpoint("maps")
async def list_maps(request: Request, state: ServiceState) -> Response:
    maps = [{**m.info, "generation": m.generation, "loaded_at": m.loaded_at} for m in state.maps.all()]
    return JSONResponse({"maps": maps, "default": state.maps.default})


@endpoint("reload")
async def reload_map(request: Request, state: ServiceState) -> Response:
    name = request.path_params["name"]
    lookup_map(state, name)
    try:
        served = await asyncio.to_thread(state.maps.reload, name)
    except PramError as e:
        state.metrics.reloads.labels(name, "refused").inc()
        raise RequestError(422, "reload_refused", f"reload refused, the loaded map keeps serving: {e}") from None
    state.metrics.reloads.labels(name, "ok").inc()
    return JSONResponse({"map": {**served.info, "generation": served.generation, "loaded_at": served.loaded_at}})


@endpoint("figure")
async def map_figure(request: Request, state: ServiceState) -> Response:
    served = lookup_map(state, request.path_params["name"])
    key = (served.name, served.generation)
    if key not in state.figures:
        def build() -> str:
            from ..landmarks.viz import landmark_figure
            return landmark_figure(served.localizer.map).to_json()
        state.figures = {k: v for k, v in state.figures.items() if k[0] != served.name}
        state.figures[key] = await asyncio.to_thread(build)
    return Response(state.figures[key], media_type="application/json")


@endpoint("healthz", protected=False)
async def healthz(request: Request, state: ServiceState) -> Response:
    if state.closing:
        return JSONResponse({"status": "shutting down"}, status_code=503)
    return JSONResponse({"status": "ok", "maps": state.maps.names(), "workers": state.pool.num_workers,
                         "queue_size": state.pool.queue_size, "torch_threads": state.torch_threads})


@endpoint("metrics")
async def metrics(request: Request, state: ServiceState) -> Response:
    state.metrics.queue_depth.set(state.pool.depth)
    state.metrics.busy_workers.set(state.pool.running)
    return Response(state.metrics.render(), media_type=CONTENT_TYPE_LATEST)


@endpoint("page", protected=False)
async def page(request: Request, state: ServiceState) -> Response:
    from .page import PAGE
    return HTMLResponse(PAGE)


_PLOTLY_JS: list[bytes] = []


@endpoint("static", protected=False)
async def plotly_js(request: Request, state: ServiceState) -> Response:
    if not _PLOTLY_JS:
        from plotly.offline import get_plotlyjs
        _PLOTLY_JS.append(get_plotlyjs().encode())
    return Response(_PLOTLY_JS[0], media_type="application/javascript",
                    headers={"Cache-Control": "public, max-age=86400"})


# ------------------------------------------------------------------------------------------------


def reload_all(state: ServiceState) -> None:
    """SIGHUP: reload every map; each one that fails keeps its old version."""
    for name in state.maps.names():
        try:
            state.maps.reload(name)
            state.metrics.reloads.labels(name, "ok").inc()
        except PramError as e:
            state.metrics.reloads.labels(name, "refused").inc()
            logger.warning("SIGHUP reload refused, the loaded map keeps serving: %s", e)


def create_app(maps: MapRegistry, cfg: ServeConfig | None = None, token: str | None = None,
               torch_threads: int | None = None) -> Starlette:
    """The app over loaded maps. torch_threads: set on each worker thread (process-wide in torch: `serve`
    sets it once at start; None leaves the process's setting alone, as an app made in a test does)."""
    cfg = cfg or ServeConfig()
    init = None
    if torch_threads is not None:
        def init() -> None:
            import torch
            torch.set_num_threads(torch_threads)
    pool = WorkerPool(cfg.workers or default_workers(), cfg.queue_size, initializer=init)
    state = ServiceState(maps, pool, cfg, token, torch_threads=torch_threads,
                         tracks=TrackRegistry(cfg.max_tracks, cfg.track_idle_timeout_s))

    @asynccontextmanager
    async def lifespan(app):
        loop = asyncio.get_running_loop()
        hup = False
        if hasattr(signal, "SIGHUP") and threading.current_thread() is threading.main_thread():
            loop.add_signal_handler(signal.SIGHUP, lambda: loop.run_in_executor(None, reload_all, state))
            hup = True
        try:
            yield
        finally:
            # uvicorn has already stopped listening and let the in-flight requests finish
            state.closing = True
            if hup:
                loop.remove_signal_handler(signal.SIGHUP)
            await asyncio.to_thread(pool.close, cfg.graceful_timeout_s)

    routes = [
        Route("/", page, methods=["GET"]),
        Route("/static/plotly.min.js", plotly_js, methods=["GET"]),
        Route("/healthz", healthz, methods=["GET"]),
        Route("/metrics", metrics, methods=["GET"]),
        Route("/v1/localize", localize, methods=["POST"]),
        Route("/v1/track", track, methods=["POST"]),
        Route("/v1/maps", list_maps, methods=["GET"]),
        Route("/v1/maps/{name}/figure", map_figure, methods=["GET"]),
        Route("/v1/maps/{name}/reload", reload_map, methods=["POST"]),
    ]
    app = Starlette(routes=routes, lifespan=lifespan)
    app.state.pram = state
    return app
