"""The daemon's FastAPI app: WebSocket /ws for sensor frames; HTTP for health, pose, metrics, map, page.

Every route reads or drives the one ``Daemon`` (server.py) held as ``app.state.daemon``; a token,
when set, guards them all.
"""

from __future__ import annotations

import asyncio
import hmac
import json
import time

from fastapi import FastAPI, HTTPException, Request, WebSocket, WebSocketDisconnect
from fastapi.responses import HTMLResponse, JSONResponse, PlainTextResponse

from .protocol import RelocalizationError
from .server import Daemon, DaemonSettings, _Client

__all__ = ["create_app", "run_server", "serve_app"]


def _unprocessable(field: str, reason: str, message: str) -> JSONResponse:
    return JSONResponse({"detail": {"field": field, "reason": reason, "message": message}}, status_code=422)


def create_app(settings: DaemonSettings):
    """The FastAPI app for one daemon (the Daemon object is ``app.state.daemon``)."""
    from contextlib import asynccontextmanager

    daemon = Daemon(settings)

    @asynccontextmanager
    async def lifespan(app):
        await daemon.start()
        yield
        await daemon.stop()

    app = FastAPI(title="graphloc daemon", lifespan=lifespan)
    app.state.daemon = daemon

    def authorised(headers, query) -> bool:
        if not settings.token:
            return True
        got = query.get("token") or ""
        auth = headers.get("authorization", "")
        if auth.lower().startswith("bearer "):
            got = auth[7:]
        return hmac.compare_digest(got.encode(), settings.token.encode())

    def guard(request: Request) -> None:
        if not authorised(request.headers, request.query_params):
            raise HTTPException(401, "missing or wrong token")

    @app.get("/health")
    def health(request: Request):
        guard(request)
        return daemon.health()

    @app.get("/pose")
    def pose(request: Request):
        guard(request)
        if daemon.last_pose is None:
            return JSONResponse({"detail": "no pose yet", "health": daemon.health()["status"]}, status_code=503)
        return daemon.last_pose.to_json()

    @app.get("/metrics")
    def metrics(request: Request):
        guard(request)
        return PlainTextResponse(daemon.metrics_text(), media_type="text/plain; version=0.0.4")

    @app.get("/map")
    def map_(request: Request, step: int = 1, format: str = "json"):
        guard(request)
        if format == "tum":
            a = daemon.trajectory.array()
            lines = [" ".join(f"{v:.9f}" if j == 0 else f"{v:.6f}" for j, v in enumerate(r)) for r in a]
            return PlainTextResponse("\n".join(lines) + ("\n" if lines else ""))
        if format != "json":
            raise HTTPException(400, "format must be json or tum")
        return daemon.map_json(step)

    @app.post("/map/export")
    def map_export(request: Request, mcap: bool = False):
        """``?mcap=true``: results.mcap too (Foxglove's schemas, docs/foxglove.md)."""
        guard(request)
        try:
            return {"folder": str(daemon.export_map(mcap=mcap))}
        except ValueError as exc:
            raise HTTPException(409, str(exc)) from None

    @app.get("/live")
    def live(request: Request, since: int = 0):
        guard(request)
        return daemon.live_json(since)

    @app.post("/relocalize")
    async def relocalize(request: Request):
        """Body ``{"pose": 16 numbers (4x4 world_T_body, row-major), "sigmas"?: 6 numbers [rot rad x3, trans m x3]}``.

        422 with ``detail: {"field", "reason", "message"}`` unless the pose is a finite rigid transform
        (rotation orthonormal within 1e-6, det +1, last row 0 0 0 1) and the sigmas 6 finite positive numbers;
        an accepted one is journaled before the answer, so a restart replays it."""
        guard(request)
        try:
            body = json.loads(await request.body())
        except ValueError as exc:
            return _unprocessable("body", "not_json", f"the body is not JSON: {exc}")
        if not isinstance(body, dict):
            return _unprocessable("body", "not_an_object", "the body must be a JSON object {pose, sigmas?}")
        if "pose" not in body:
            return _unprocessable("pose", "missing", "pose (16 numbers, 4x4 world_T_body row-major) is required")
        try:
            after = daemon.relocalize(body["pose"], body.get("sigmas"))
        except RelocalizationError as exc:
            return _unprocessable(exc.field, exc.reason, exc.message)
        return {"status": "queued", "journaled": True, "after_seq": after}

    @app.get("/", response_class=HTMLResponse)
    def page(request: Request):
        guard(request)
        from .page import live_page_html

        return live_page_html(token=request.query_params.get("token"))

    @app.websocket("/ws")
    async def ws_endpoint(ws: WebSocket):
        if not authorised(ws.headers, ws.query_params):
            await ws.close(code=1008, reason="missing or wrong token")
            return
        await ws.accept()
        client = _Client(ws, producer=ws.query_params.get("role", "producer") == "producer")
        daemon.clients.add(client)
        sender = asyncio.create_task(_sender(daemon, client))
        try:
            await daemon.ready.wait()
            daemon._reply(client, {"type": "welcome", "last_seq": daemon.journal.last_seq, "status": daemon.state,
                                   "max_message_bytes": daemon.online.max_message_bytes})
            while True:
                msg = await ws.receive()
                if msg["type"] == "websocket.disconnect":
                    break
                if msg.get("bytes") is not None:
                    if not client.producer:
                        daemon._reject(client, None, "not_a_producer", journal=False)
                        continue
                    await daemon.space.wait()
                    await daemon.on_frame(client, msg["bytes"])
                elif msg.get("text") is not None:
                    await _on_text(daemon, client, msg["text"])
        except WebSocketDisconnect:
            pass
        finally:
            daemon.clients.discard(client)
            sender.cancel()

    return app


async def _on_text(daemon: Daemon, client: _Client, text: str) -> None:
    try:
        obj = json.loads(text)
        op = obj["type"]
    except (ValueError, KeyError, TypeError):
        daemon._reject(client, None, "bad_control_message", text[:60], journal=False)
        return
    if op == "hello":
        daemon._reply(client, {"type": "welcome", "last_seq": daemon.journal.last_seq, "status": daemon.state})
    elif op == "flush":
        # answered once the estimator has processed everything sent so far
        while daemon.in_flight > 0 and daemon._proc is not None and daemon._proc.is_alive():
            await asyncio.sleep(0.01)
        daemon._reply(client, {"type": "flushed", "last_seq": daemon.journal.last_seq})
    else:
        daemon._reject(client, None, "unknown_control_message", str(op)[:40], journal=False)


async def _sender(daemon: Daemon, client: _Client) -> None:
    from starlette.websockets import WebSocketState

    try:
        while True:
            text, rec = await client.outbox.get()
            if rec is not None and client.producer:
                daemon.latency.add(rec[1], time.perf_counter() - rec[0])
            if client.ws.client_state != WebSocketState.CONNECTED:
                return
            await client.ws.send_text(text)
    except (asyncio.CancelledError, RuntimeError):
        return
    except Exception:  # noqa: BLE001 - a peer gone mid-send ends only its sender
        return


def run_server(settings: DaemonSettings, log_level: str = "warning") -> None:
    """Serve until interrupted (uvicorn; frames over twice max_message_bytes close the connection)."""
    serve_app(create_app(settings), log_level)


def serve_app(app, log_level: str = "warning") -> None:
    """Serve an app ``create_app`` made (its Daemon already holds the state folder's lock)."""
    import uvicorn

    daemon = app.state.daemon
    hard = 2 * daemon.online.max_message_bytes
    from .events import uvicorn_log_config

    extra = {}
    cfg = uvicorn_log_config(daemon.settings.log_format)
    if cfg is not None:
        extra["log_config"] = cfg
    uvicorn.run(app, host=daemon.settings.host, port=daemon.settings.port, log_level=log_level, ws_max_size=hard,
                ws="websockets-sansio", lifespan="on", **extra)
