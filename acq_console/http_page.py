"""What the browser pages' HTTP handlers share (the console and the annotation page).

A handler serves its page's files from ``acq_console/static/`` (nothing from the
internet), answers JSON, and takes a POST only as a JSON object, of bounded size and,
when the browser names an origin, from its own page (a page elsewhere cannot drive it
through the user's browser).
"""

from __future__ import annotations

import json
import logging
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler
from importlib import resources
from typing import Any

from acq_common.errors import HandleError

log = logging.getLogger("handle.console")

MAX_BODY = 64 * 1024


class Refused(HandleError):
    """A request refused with an HTTP status and the reason."""

    def __init__(self, status: HTTPStatus, text: str) -> None:
        super().__init__(text)
        self.status = status


class PageHandler(BaseHTTPRequestHandler):
    """The base of a page's handler: ``STATIC`` names its files (name -> content type)."""

    STATIC: dict[str, str] = {}
    PAGE = "this page"  # what the refusal of another origin names
    protocol_version = "HTTP/1.1"
    # Headers and body go out in two writes; with Nagle's algorithm the body would wait for the
    # browser's delayed ACK of the headers (40 ms on Linux) on a kept-alive connection.
    disable_nagle_algorithm = True

    def log_message(self, fmt, *args):  # requests are not news; errors are answered to the page
        log.debug("%s " + fmt, self.address_string(), *args)

    def path_only(self) -> str:
        return self.path.split("?", 1)[0]

    def static(self, name: str) -> None:
        data = resources.files("acq_console").joinpath("static", name).read_bytes()
        self.send(HTTPStatus.OK, data, self.STATIC[name])

    def static_path(self, path: str) -> str | None:
        """The static file a path names (``/static/NAME``), or None."""
        name = path[len("/static/"):] if path.startswith("/static/") else ""
        return name if name in self.STATIC else None

    def json_body(self) -> dict[str, Any]:
        """The request's JSON object, refused when it comes from another origin, is not JSON or is too big."""
        origin = self.headers.get("Origin")
        if origin is not None and origin != f"http://{self.headers.get('Host', '')}":
            raise Refused(HTTPStatus.FORBIDDEN, f"commands are taken only from {self.PAGE}, not {origin}")
        if (self.headers.get("Content-Type") or "").split(";")[0].strip() != "application/json":
            raise Refused(HTTPStatus.UNSUPPORTED_MEDIA_TYPE, "a command must be sent as application/json")
        n = int(self.headers.get("Content-Length") or 0)
        if n > MAX_BODY:
            raise Refused(HTTPStatus.REQUEST_ENTITY_TOO_LARGE, f"a command of {n} bytes is over {MAX_BODY}")
        try:
            body = json.loads(self.rfile.read(n) or b"{}")
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise Refused(HTTPStatus.BAD_REQUEST, f"malformed JSON: {exc}") from exc
        if not isinstance(body, dict):
            raise Refused(HTTPStatus.BAD_REQUEST, "a command must be a JSON object")
        return body

    def json(self, status: HTTPStatus, doc: Any) -> None:
        self.send(status, json.dumps(doc, separators=(",", ":"), allow_nan=False).encode(), "application/json")

    def send(self, status: HTTPStatus, data: bytes, ctype: str, headers: dict[str, str] | None = None) -> None:
        self.send_response(status)
        self.send_header("Content-Type", ctype)
        self.send_header("Content-Length", str(len(data)))
        for k, v in (headers or {"Cache-Control": "no-store"}).items():
            self.send_header(k, v)
        self.end_headers()
        self.wfile.write(data)
