"""The operator console in the browser: ``handle console --connect EP --http HOST:PORT``.

A small HTTP server (standard library only) serving one page and its script and
style from the package (nothing from the internet), and a JSON API:

| request | does |
|---|---|
| ``GET /api/state`` | the lab as :meth:`LabWatch.snapshot` sees it |
| ``GET /api/events`` | Server-Sent Events: ``state`` (about 1 Hz and after every command) and ``live`` (the newest samples, at most ``rate_hz`` per stream) |
| ``POST /api/run/start`` ``{name, at}`` | the coordinator's ``run_start`` (``at`` as ``handle run start --at``) |
| ``POST /api/run/stop`` ``{at}`` | ``run_stop`` |
| ``POST /api/note`` ``{text}`` | ``note`` |

The commands go to the coordinator's command queryable with the same ops and
fields as ``handle run``, over a session that logs in with the operator's
credentials: the console is one more operator tool, not a second way in.
POSTs must be JSON and, when the browser names an origin, come from this
console's own page (a page elsewhere cannot drive the lab through the operator's
browser).
"""

from __future__ import annotations

import base64
import json
import math
import threading
import time
from collections import deque
from http import HTTPStatus
from http.server import ThreadingHTTPServer
from typing import Any

from acq_common import messages
from acq_common.errors import HandleError
from acq_server.commands import parse_at

from .feed import LabFeed, LiveSample
from .http_page import PageHandler, Refused
from .views import IMAGE_STREAMS, PICTURE_STREAMS, image_of
from .watch import LabWatch

STATIC = {"index.html": "text/html; charset=utf-8", "console.js": "text/javascript; charset=utf-8",
          "console.css": "text/css; charset=utf-8"}
VIEWER_BACKLOG = 2000  # samples queued for one browser before the oldest are dropped
STATE_PERIOD_S = 1.0
MIN_WRITE_GAP_S = 1 / 60  # samples arriving closer than this go out in one event


def sample_json(s: LiveSample) -> dict[str, Any]:
    """One live sample as the page draws it: a camera's thumbnail as its JPEG (base64), grey taxel
    maps as images, other streams as values."""
    out: dict[str, Any] = {"c": s.cid, "s": s.stream, "t": s.t_ns, "q": s.seq}
    if s.picture is not None:
        out["jpg"] = base64.b64encode(s.picture.jpeg).decode("ascii")
    elif s.stream in IMAGE_STREAMS:
        img = image_of(s.stream, s.values)
        out["img"] = {"w": img.width, "h": img.height, "d": list(img.data)}
    else:
        out["v"] = [None if isinstance(x, float) and math.isnan(x) else x for x in s.values.reshape(-1).tolist()]
    return out


class _Viewer:
    """One open event stream: samples waiting for it, newest kept when it falls behind."""

    def __init__(self) -> None:
        self.samples: deque[dict[str, Any]] = deque(maxlen=VIEWER_BACKLOG)
        self.wake = threading.Event()
        self.state_due = True
        self.dropped = 0


class Console:
    """The console's state and its HTTP server; ``serve_forever()`` in a thread, ``close()`` to end."""

    def __init__(self, make_feed, host: str = "127.0.0.1", port: int = 8080) -> None:
        self.watch = LabWatch()
        self._viewers: set[_Viewer] = set()
        self._lock = threading.Lock()
        self.httpd = ThreadingHTTPServer((host, port), self._handler_class())
        self.httpd.daemon_threads = True
        self._stop = threading.Event()
        try:
            self.feed: LabFeed = make_feed(on_samples=self._on_samples, on_status=self.watch.on_status,
                                           on_presence=self._on_presence, on_coord=self._on_coord)
            self.feed.start()
        except BaseException:
            self.httpd.server_close()
            raise
        self._thread: threading.Thread | None = None

    @property
    def port(self) -> int:
        return self.httpd.server_address[1]

    @property
    def url(self) -> str:
        host = self.httpd.server_address[0]
        shown = "127.0.0.1" if host in ("0.0.0.0", "") else host
        return f"http://{shown}:{self.port}/"  # type: ignore[str-bytes-safe]  # a bound AF_INET address is a str

    def start(self) -> "Console":
        self._thread = threading.Thread(target=self.httpd.serve_forever, name="console-http", daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        with self._lock:
            for v in self._viewers:
                v.wake.set()
        self.httpd.shutdown() if self._thread is not None else None
        self.httpd.server_close()
        self.feed.close()

    def __enter__(self) -> "Console":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    # -- feed callbacks ---------------------------------------------------------------------
    def _on_samples(self, samples: list[LiveSample]) -> None:
        with self._lock:
            if not self._viewers:
                return
            encoded = [sample_json(s) for s in samples]
            for v in self._viewers:
                over = len(v.samples) + len(encoded) - VIEWER_BACKLOG
                if over > 0:
                    v.dropped += over
                v.samples.extend(encoded)
                v.wake.set()

    def _on_presence(self, cid: str, alive: bool) -> None:
        self.watch.on_presence(cid, alive)
        self._state_changed()

    def _on_coord(self, st, error: str) -> None:
        self.watch.on_coord(st, error)
        self._state_changed()

    def _state_changed(self) -> None:
        with self._lock:
            for v in self._viewers:
                v.state_due = True
                v.wake.set()

    # -- commands (the ops and fields of `handle run`) --------------------------------------
    def command(self, path: str, body: dict[str, Any]) -> dict[str, Any]:
        if path == "/api/run/start":
            name = str(body.get("name") or "").strip()
            if name:
                messages.check_name(name, "run name")
            return self.feed.command("run_start", name=name, at_s=parse_at(str(body.get("at") or "+0.5s")),
                                     clients=None)
        if path == "/api/run/stop":
            return self.feed.command("run_stop", at_s=parse_at(str(body.get("at") or "+0.5s")))
        if path == "/api/note":
            text = str(body.get("text") or "").strip()
            if not text:
                raise messages.ProtocolError("the note is empty")
            return self.feed.command("note", text=messages.check_text(text, "note"))
        raise LookupError(path)

    # -- event streams ---------------------------------------------------------------------
    def stream_events(self, write) -> None:
        """Write Server-Sent Events with ``write(bytes)`` until the browser leaves or the console closes."""
        v = _Viewer()
        with self._lock:
            self._viewers.add(v)
        next_state = 0.0
        try:
            while not self._stop.is_set():
                v.wake.wait(max(0.0, min(1.0, next_state - time.monotonic())))
                v.wake.clear()
                now = time.monotonic()
                out = []
                if v.state_due or now >= next_state:
                    v.state_due = False
                    next_state = now + STATE_PERIOD_S
                    snap = self.watch.snapshot()
                    snap["viewer_dropped"] = v.dropped
                    snap["picture_streams"] = PICTURE_STREAMS  # shown as thumbnails, not plots
                    out.append(_event("state", snap))
                with self._lock:
                    batch = list(v.samples)
                    v.samples.clear()
                if batch:
                    out.append(_event("live", batch))
                if out:
                    write(b"".join(out))
                self._stop.wait(MIN_WRITE_GAP_S)
        finally:
            with self._lock:
                self._viewers.discard(v)

    # -- HTTP --------------------------------------------------------------------------------
    def _handler_class(self):
        console = self

        class Handler(PageHandler):
            server_version = "handle-console"
            STATIC = STATIC
            PAGE = "this console's page"

            def do_GET(self):
                path = self.path_only()
                if path in ("/", "/index.html"):
                    return self.static("index.html")
                if self.static_path(path):
                    return self.static(self.static_path(path))
                if path == "/api/state":
                    return self.json(HTTPStatus.OK, console.watch.snapshot())
                if path == "/api/events":
                    return self._events()
                self.json(HTTPStatus.NOT_FOUND, {"ok": False, "error": f"no such page: {path}"})

            def do_POST(self):
                path = self.path_only()
                try:
                    body = self.json_body()
                    res = console.command(path, body)
                except LookupError:
                    return self.json(HTTPStatus.NOT_FOUND, {"ok": False, "error": f"no such command: {path}"})
                except Refused as exc:
                    return self.json(exc.status, {"ok": False, "error": str(exc)})
                except messages.NoReplyError as exc:
                    return self.json(HTTPStatus.GATEWAY_TIMEOUT, {"ok": False, "error": str(exc)})
                except messages.RemoteError as exc:
                    return self.json(HTTPStatus.CONFLICT, {"ok": False, "error": str(exc)})
                except HandleError as exc:
                    return self.json(HTTPStatus.BAD_REQUEST, {"ok": False, "error": str(exc)})
                self.json(HTTPStatus.OK, res)

            def _events(self):
                self.send_response(HTTPStatus.OK)
                self.send_header("Content-Type", "text/event-stream")
                self.send_header("Cache-Control", "no-store")
                self.send_header("Connection", "close")
                self.end_headers()
                self.close_connection = True

                def write(data: bytes) -> None:
                    self.wfile.write(data)
                    self.wfile.flush()
                try:
                    console.stream_events(write)
                except (BrokenPipeError, ConnectionResetError):
                    pass  # the page was closed

        return Handler


def _event(name: str, doc: Any) -> bytes:
    return f"event: {name}\ndata: {json.dumps(doc, separators=(',', ':'), allow_nan=False)}\n\n".encode()
