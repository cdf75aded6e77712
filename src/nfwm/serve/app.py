"""The viewer's web app (Starlette, served by uvicorn): the page, and one WebSocket per viewer.

    GET /, /app.js, /style.css   the page (static/, fixed names: no path comes from the client)
    WS  /ws                      one `Session` per connection

Each connection runs three tasks over its own session (`Connection`): the receiver validates
and applies every message (a bad one is answered with an error; nothing else happens), the
ticker steps the episode at the session's speed while it plays, and the sender sends. Steps run
in the event loop itself (a few milliseconds each: bench/serve.py), so a session is only ever
touched by one task at a time; a GIF, which takes longer, is drawn in a thread from a copy. What waits
to be sent is bounded whatever the client does: replies in a deque that drops its oldest, and
the latest frame only, sent once the client has acknowledged the previous one (frames in
between are dropped; the episode and its GIF keep every step).
"""

from __future__ import annotations

import asyncio
import logging
import socket
import traceback
from collections import deque
from importlib import resources
from urllib.parse import urlsplit

from starlette.applications import Starlette
from starlette.responses import Response
from starlette.routing import Route, WebSocketRoute
from starlette.websockets import WebSocket, WebSocketDisconnect

from .catalog import Catalog
from .session import MessageError, Session, render_gif, validate

STATIC = {
    "/": ("index.html", "text/html"),
    "/app.js": ("app.js", "text/javascript"),
    "/style.css": ("style.css", "text/css"),
}
HEADERS = {
    # Everything the page uses is served here: no script, style, font or image from elsewhere.
    "Content-Security-Policy": "default-src 'self'; img-src 'self' data: blob:; connect-src 'self'",
    "Cache-Control": "no-store",
    "X-Content-Type-Options": "nosniff",
}
REPLY_QUEUE = 16
"""Replies waiting for a slow client; older ones are dropped."""
MAX_WS_BYTES = 64 * 1024
"""The socket's own limit: a message over it closes the connection (1009); over MAX_MESSAGE_BYTES, an error."""
log = logging.getLogger("nfwm.serve")


class Connection:
    """One viewer: its session and the bounded queues towards the client."""

    def __init__(self, ws: WebSocket, session: Session):
        self.ws, self.session = ws, session
        self.replies: deque = deque(maxlen=REPLY_QUEUE)  # dicts (JSON) and bytes (a GIF)
        self.frame: bytes | None = None  # the latest frame not yet sent
        self.acked = True  # the client has drawn the last frame sent
        self.wake, self.playing = asyncio.Event(), asyncio.Event()
        self.gif_task: asyncio.Task | None = None

    async def run(self) -> None:
        self.push(self.session.hello())
        self.refresh()
        tasks = [asyncio.create_task(c) for c in (self.receive(), self.send(), self.tick())]
        try:
            done, _ = await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
            for task in done:
                exc = task.exception()
                if exc is not None and not isinstance(exc, (WebSocketDisconnect, OSError, RuntimeError)):
                    log.error("viewer connection failed: %s", "".join(traceback.format_exception(exc)))
        finally:
            for task in [*tasks, self.gif_task]:
                if task is not None:
                    task.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)

    def push(self, reply) -> None:
        self.replies.append(reply)
        self.wake.set()

    def refresh(self) -> None:
        """Take the session's new frame, if any, as the one to send."""
        frame = self.session.take_frame()
        if frame is not None:
            self.frame = frame
            self.wake.set()
        (self.playing.set if self.session.playing else self.playing.clear)()

    async def receive(self) -> None:
        while True:
            message = await self.ws.receive()
            if message["type"] == "websocket.disconnect":
                return
            try:
                msg = validate(message.get("text"))
                if msg["type"] == "ack":
                    self.acked = True
                    self.wake.set()
                elif msg["type"] == "gif":
                    await self.start_gif()
                else:
                    for reply in self.session.handle(msg):
                        self.push(reply)
                    self.refresh()
            except MessageError as exc:
                self.push({"type": "error", "message": str(exc)})
            except Exception as exc:  # a bug must not end the viewer: say so and carry on
                log.error("message failed: %s", "".join(traceback.format_exception(exc)))
                self.push({"type": "error", "message": f"the server failed on that message ({type(exc).__name__})"})

    async def start_gif(self) -> None:
        if self.gif_task is not None and not self.gif_task.done():
            raise MessageError("a GIF is being made: wait for it")
        episode = self.session.episode()  # a copy, so the episode can go on meanwhile

        async def make():
            try:
                self.push(await asyncio.to_thread(render_gif, episode))
            except Exception as exc:
                log.error("GIF failed: %s", "".join(traceback.format_exception(exc)))
                self.push({"type": "error", "message": f"the GIF could not be made ({type(exc).__name__})"})

        self.gif_task = asyncio.create_task(make())

    async def tick(self) -> None:
        loop = asyncio.get_running_loop()
        while True:
            await self.playing.wait()
            start = loop.time()
            if self.session.playing:
                self.session.advance()
            self.refresh()
            await asyncio.sleep(max(0.0, 1.0 / self.session.speed - (loop.time() - start)))

    async def send(self) -> None:
        while True:
            await self.wake.wait()
            self.wake.clear()
            while self.replies:
                reply = self.replies.popleft()
                await (self.ws.send_bytes(reply) if isinstance(reply, bytes) else self.ws.send_json(reply))
            if self.frame is not None and self.acked:
                frame, self.frame, self.acked = self.frame, None, False
                await self.ws.send_bytes(frame)


def same_origin(ws: WebSocket) -> bool:
    """A browser's socket must come from this server's own page (no other site may drive it)."""
    origin = ws.headers.get("origin")
    return origin is None or urlsplit(origin).netloc == ws.headers.get("host")


def build_app(catalog: Catalog, seed: int = 0) -> Starlette:
    """The Starlette app serving `catalog`: each connection gets its own Session(catalog, seed)."""
    files = {
        route: (resources.files("nfwm.serve") / "static" / name).read_bytes() for route, (name, _) in STATIC.items()
    }

    def page(request):
        _, media = STATIC[request.url.path]
        return Response(files[request.url.path], media_type=media, headers=HEADERS)

    async def viewer(ws: WebSocket):
        if not same_origin(ws):
            await ws.close(code=1008)
            return
        await ws.accept()
        await Connection(ws, Session(catalog, seed)).run()

    routes = [Route(path, page) for path in STATIC] + [WebSocketRoute("/ws", viewer)]
    return Starlette(routes=routes)


def listen(host: str, port: int) -> socket.socket:
    """A listening socket on host:port (port 0: a free one), so the URL printed is the one served."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.bind((host, port))
    sock.listen(128)
    return sock


def serve(catalog: Catalog, sock: socket.socket, seed: int = 0) -> None:
    """Serve the viewer on a listening socket until interrupted."""
    import uvicorn

    config = uvicorn.Config(
        build_app(catalog, seed), log_level="warning", access_log=False, lifespan="off", ws_max_size=MAX_WS_BYTES
    )
    uvicorn.Server(config).run(sockets=[sock])
