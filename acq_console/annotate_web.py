"""The annotation page: ``handle annotate SESSION_DIR --http HOST:PORT``.

A small HTTP server (standard library only, as the console's) serving one page and its
script and style from the package, the session's data as JSON and its frames as recorded:

| request | answers |
|---|---|
| ``GET /api/session`` | the session's runs (cameras, clients), the label dictionary with its keys, the default annotator |
| ``GET /api/run/N`` | run N: its camera views (each frame's instant), signals, notes, markers, labels, problems |
| ``GET /api/run/N/frame?view=V&i=I`` | frame I of view V, its recorded JPEG/PNG bytes (H.264: decoded to PNG) |
| ``GET /api/run/N/frame?view=V&t=T`` | the frame showing instant T: the last taken at or before it |
| ``GET /api/run/N/labels`` | the run's labels |
| ``GET /api/run/N/agreement`` | the annotators' agreement on run N (``handle annotate agreement``) |
| ``POST /api/run/N/labels`` ``{key or label, start, end, annotator, note}`` | store a label (``handle annotate add``) |

Instants are nanoseconds from the run's scheduled start on the coordinator clock.
Frame responses carry ``X-Frame-Index``, ``X-Frame-Seq`` and ``X-Frame-T``.
"""

from __future__ import annotations

import re
import threading
from http import HTTPStatus
from http.server import ThreadingHTTPServer
from typing import Any
from urllib.parse import parse_qs, urlsplit

from acq_common.errors import HandleError

from .annotate_data import AnnotationSession, label_json
from .http_page import PageHandler, Refused

STATIC = {"annotate.html": "text/html; charset=utf-8", "annotate.js": "text/javascript; charset=utf-8",
          "annotate.css": "text/css; charset=utf-8", "console.css": "text/css; charset=utf-8"}
FRAME_CACHE = "max-age=3600"  # a frame by its index never changes: a recording is never rewritten
_RUN = re.compile(r"^/api/run/(\d+)(?:/(frame|labels|agreement))?$")


class AnnotationServer:
    """The page's HTTP server over one session; ``start()``, then ``close()``."""

    def __init__(self, session: AnnotationSession, host: str = "127.0.0.1", port: int = 8090) -> None:
        self.session = session
        self.httpd = ThreadingHTTPServer((host, port), self._handler_class())
        self.httpd.daemon_threads = True
        self._thread: threading.Thread | None = None

    @property
    def port(self) -> int:
        return self.httpd.server_address[1]

    def start(self) -> "AnnotationServer":
        self._thread = threading.Thread(target=self.httpd.serve_forever, name="annotate-http", daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        if self._thread is not None:
            self.httpd.shutdown()
        self.httpd.server_close()

    def __enter__(self) -> "AnnotationServer":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    # -- answers ---------------------------------------------------------------------------
    def frame(self, number: int, query: dict[str, list[str]]) -> tuple[bytes, str, dict[str, str]]:
        r = self.session.run(number)
        v_index = _int(query, "view")
        if not 0 <= v_index < len(r.views):
            raise Refused(HTTPStatus.NOT_FOUND, f"run {number} has no camera view {v_index} "
                                                f"(it has {len(r.views)})")
        view = r.views[v_index]
        if "i" in query:
            i = _int(query, "i")
            if not 0 <= i < len(view.t_ns):
                raise Refused(HTTPStatus.NOT_FOUND, f"{view.client} {view.stream} has no frame {i} "
                                                    f"(it has {len(view.t_ns)})")
            cache = FRAME_CACHE
        else:
            i = view.index_at(r.t0_ns + _int(query, "t"))
            if i < 0:
                raise Refused(HTTPStatus.NOT_FOUND, f"{view.client} {view.stream}: no frame yet at that instant")
            cache = "no-store"
        data, ctype = view.picture(i)
        return data, ctype, {"Cache-Control": cache, "X-Frame-Index": str(i),
                             "X-Frame-Seq": str(int(view.series.seq[i])), "X-Frame-T": str(int(view.t_ns[i]) - r.t0_ns)}

    def add_label(self, number: int, body: dict[str, Any]) -> dict[str, Any]:
        from importers.annotate_cli import add_annotation

        annotator = str(body.get("annotator") or "").strip()
        if not annotator:
            raise Refused(HTTPStatus.BAD_REQUEST, "who labels? type the annotator's name first")
        try:
            start, end = int(body["start"]), int(body["end"])
        except (KeyError, TypeError, ValueError) as exc:
            raise Refused(HTTPStatus.BAD_REQUEST, "a label needs start and end (ns from the run's start)") from exc
        key, name = body.get("key"), body.get("label")
        with self.session.label_lock:
            lab = add_annotation(self.session.folder, number, self.session.dictionary,
                                 key=str(key) if key is not None else None, label=str(name) if name else None,
                                 start_ns=min(start, end), end_ns=max(start, end), annotator=annotator,
                                 note=str(body.get("note") or ""))
        return label_json(lab, self.session.run(number).t0_ns)

    def agreement(self, number: int) -> dict[str, Any]:
        from importers.agreement import session_agreement

        r = self.session.run(number)
        frames_of = r.views[0].client if r.views else None
        rows = session_agreement(self.session.folder, run=number, frames_of=frames_of)
        return {"grid_of": frames_of or "", "pairs": [row.to_json() for row in rows]}

    # -- HTTP ------------------------------------------------------------------------------
    def _handler_class(self):
        server = self

        class Handler(PageHandler):
            server_version = "handle-annotate"
            STATIC = STATIC
            PAGE = "this annotation page"

            def do_GET(self):
                url = urlsplit(self.path)
                path = url.path
                if path in ("/", "/index.html"):
                    return self.static("annotate.html")
                if self.static_path(path):
                    return self.static(self.static_path(path))
                self._answer(lambda: self._get(path, parse_qs(url.query)))

            def do_POST(self):
                m = _RUN.match(self.path_only())
                if not m or m.group(2) != "labels":
                    return self.json(HTTPStatus.NOT_FOUND, {"ok": False, "error": f"no such command: {self.path}"})
                self._answer(lambda: self.json(HTTPStatus.OK, {"ok": True, "label": server.add_label(
                    int(m.group(1)), self.json_body())}))

            def _get(self, path: str, query: dict[str, list[str]]) -> None:
                if path == "/api/session":
                    return self.json(HTTPStatus.OK, server.session.session_json())
                m = _RUN.match(path)
                if not m:
                    raise Refused(HTTPStatus.NOT_FOUND, f"no such page: {path}")
                number, what = int(m.group(1)), m.group(2)
                if what == "frame":
                    data, ctype, headers = server.frame(number, query)
                    return self.send(HTTPStatus.OK, data, ctype, headers)
                doc = (server.session.run_json(number) if what is None else
                       {"labels": server.session.labels_json(number)} if what == "labels" else server.agreement(number))
                self.json(HTTPStatus.OK, doc)

            def _answer(self, act) -> None:
                try:
                    act()
                except Refused as exc:
                    self.json(exc.status, {"ok": False, "error": str(exc)})
                except HandleError as exc:
                    self.json(HTTPStatus.BAD_REQUEST, {"ok": False, "error": str(exc)})
                except LookupError as exc:
                    self.json(HTTPStatus.NOT_FOUND, {"ok": False, "error": str(exc.args[0] if exc.args else exc)})
                except (BrokenPipeError, ConnectionResetError):
                    pass  # the page went away (a seek replaced the image it was loading)

        return Handler


def _int(query: dict[str, list[str]], name: str) -> int:
    try:
        return int(query[name][0])
    except (KeyError, IndexError, ValueError) as exc:
        raise Refused(HTTPStatus.BAD_REQUEST, f"give {name}= as an integer") from exc
