"""The client's file queryable: its recordings listed (size, checksum, how each closed) and read in chunks.

The coordinator collects a session's files through it. A mixin of
:class:`acq_clients.client.AcqClient`, whose ``__init__`` sets the state used here.
"""

from __future__ import annotations

import hashlib
import logging
import os
from typing import Any

from acq_common import messages
from acq_common.errors import HandleError, RecorderError
from acq_common.folders import run_number
from formats import open_reader

from .client_state import ClientState

log = logging.getLogger("handle.client")


class FileService(ClientState):
    """The file queryable of :class:`~acq_clients.client.AcqClient`."""

    def _on_files(self, query) -> None:
        messages.serve(query, self._files, messages.FILE_OPS, log)

    def _files(self, msg: dict[str, Any]):
        session = messages.check_name(msg.get("session"), "session")
        folder = os.path.join(os.path.realpath(self.opt.data_dir), session)
        if msg["op"] == "list":
            return messages.ok(files=self._list_files(session, folder))
        rel = messages.check_relpath(msg.get("path"))
        if not os.path.basename(rel).startswith(self.id + "."):
            raise messages.ProtocolError(f"{rel} is not a file of client {self.id}")
        offset = messages.check_int(msg.get("offset", 0), "offset", lo=0)
        size = messages.check_int(msg.get("size", messages.CHUNK_BYTES), "size", lo=1, hi=messages.MAX_CHUNK_BYTES)
        path = os.path.join(folder, rel)
        try:
            with open(path, "rb") as f:
                total = os.fstat(f.fileno()).st_size
                f.seek(offset)
                data = f.read(size)
        except FileNotFoundError:
            raise messages.ProtocolError(f"{session}/{rel}: no such file on {self.id}") from None
        except OSError as exc:
            raise RecorderError(f"{session}/{rel}: cannot read: {exc.strerror}") from exc
        return data, messages.encode({"offset": offset, "n": len(data), "size": total})

    def _list_files(self, session: str, folder: str) -> list[dict[str, Any]]:
        with self._lock:
            rec = self.recorder
            busy = set(rec.summary.files) if rec is not None and rec.summary.session == session else set()
        out: list[dict[str, Any]] = []
        try:
            runs = sorted(d for d in os.listdir(folder) if run_number(d) is not None)
        except FileNotFoundError:
            return out
        for d in runs:
            for sfx in (".xml", ".mcap"):
                rel = f"{d}/{self.id}{sfx}"
                path = os.path.join(folder, rel)
                if not os.path.isfile(path):
                    continue
                entry = {"path": rel, "size": os.path.getsize(path), "complete": rel not in busy}
                if entry["complete"]:
                    entry["sha256"] = self._sha256(path)
                    entry["closed"] = self._closed_state(path)
                out.append(entry)
        return out

    def _closed_state(self, path: str) -> str:
        """How a finished file closed, from its footer: clean, error, disk_full, aborted, or ``cut``
        (no footer: the client was killed or the machine went down while it was recording)."""
        st = os.stat(path)
        cached = self._closed_cache.get(path)
        if cached and cached[:2] == (st.st_size, st.st_mtime_ns):
            return cached[2]
        try:
            with open_reader(path, strict=False) as reader:
                for _ in reader.blocks():
                    pass
                state = reader.footer.closed if reader.footer is not None else "cut"
        except (OSError, HandleError):
            state = "cut"
        self._closed_cache[path] = (st.st_size, st.st_mtime_ns, state)
        return state

    def _sha256(self, path: str) -> str:
        st = os.stat(path)
        cached = self._sha_cache.get(path)
        if cached and cached[:2] == (st.st_size, st.st_mtime_ns):
            return cached[2]
        h = hashlib.sha256()
        with open(path, "rb") as f:
            for chunk in iter(lambda: f.read(1 << 20), b""):
                h.update(chunk)
        self._sha_cache[path] = (st.st_size, st.st_mtime_ns, h.hexdigest())
        return h.hexdigest()
