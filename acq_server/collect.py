"""Pulling a client's recorded files into the coordinator's session folder.

Each client serves its files on ``<prefix>/clients/<id>/files`` (``list``
gives path, size and SHA-256 of every finished file of a session; ``read``
gives a chunk). A file is fetched into ``<name>.part`` (resuming from its size
after an interruption), hashed while it streams, verified by SHA-256 and only
then renamed into place. A file that already exists with the same checksum is
left alone; one with a different checksum is never overwritten, it is reported.

A client is not trusted to be honest: a file larger than ``max_file_bytes``
or than the free disk space is refused before a byte is written, and the
transfer stops (and the partial file is removed) as soon as the client sends
more than its own list said, or a chunk that is not the one asked for.
"""

from __future__ import annotations

import hashlib
import logging
import os
import shutil
from typing import Any

from acq_common import messages
from acq_common.errors import TransferRefused

log = logging.getLogger("handle.collect")
CLOSED_STATES = ("clean", "error", "disk_full", "aborted", "cut")  # footers' close states, and "cut" (none)
MAX_FILE_BYTES = 64 * 1024**3  # one run's file of one device: far below this
FREE_MARGIN_BYTES = 256 * 1024**2  # left free on the coordinator's disk


def sha256_file(path: str) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def collect_client(zsession, keys: messages.Keys, cid: str, session: str, data_dir: str, *,
                   timeout: float = 10.0, chunk: int = messages.CHUNK_BYTES,
                   max_file_bytes: int = MAX_FILE_BYTES) -> dict[str, Any]:
    """Fetch every finished file of ``session`` from client ``cid``; a result per file."""
    key = keys.client_files(cid)
    listing = messages.call(zsession, key, "list", timeout=timeout, session=session)
    files = listing.get("files")
    if not isinstance(files, list) or len(files) > 100_000:
        raise messages.ProtocolError(f"{cid}: file list reply has no 'files' list")
    results = []
    for entry in files:
        results.append(_collect_one(zsession, key, cid, session, data_dir, entry, timeout, chunk, max_file_bytes))
    return {"files": results, "ok": all(r["status"] in ("copied", "present") for r in results),
            "unclean": [r["path"] for r in results if r["status"] in ("copied", "present") and r.get("closed") != "clean"]}


def _collect_one(zsession, key, cid, session, data_dir, entry, timeout, chunk, max_file_bytes) -> dict[str, Any]:
    try:
        rel = messages.check_relpath(entry.get("path"))
        if not os.path.basename(rel).startswith(cid + "."):
            raise messages.ProtocolError(f"{cid} offered {rel}, which is not its file")
        size = messages.check_int(entry.get("size"), "size", lo=0)
    except (messages.ProtocolError, AttributeError) as exc:
        return {"path": str(entry)[:100], "status": "error", "error": f"rejected: {exc}"}
    closed = entry.get("closed")  # how the client says the file closed; anything else is "unknown"
    out = {"path": rel, "size": size, "closed": closed if closed in CLOSED_STATES else "unknown"}
    if not entry.get("complete", False):
        return {**out, "status": "skipped", "error": "still being recorded"}
    digest = entry.get("sha256")
    if not isinstance(digest, str) or len(digest) != 64 or any(c not in "0123456789abcdef" for c in digest):
        return {**out, "status": "error", "error": "no valid sha256 offered"}
    if size > max_file_bytes:
        return {**out, "status": "error",
                "error": f"refused: {size} bytes is more than the limit of {max_file_bytes} bytes a file"}
    final = os.path.join(data_dir, session, rel)
    if os.path.exists(final):
        if sha256_file(final) == digest:
            return {**out, "status": "present", "sha256": digest}
        return {**out, "status": "error",
                "error": f"{session}/{rel} exists on the coordinator with different content; not overwritten"}
    part = final + ".part"
    try:
        resumed, got = _fetch(zsession, key, session, rel, part, size, timeout, chunk)
    except TransferRefused as exc:
        _remove(part)
        return {**out, "status": "error", "error": f"refused, nothing kept: {exc}"}
    except OSError as exc:  # its own message would name the temporary <file>.part (and the server's path)
        return {**out, "status": "error",
                "error": f"cannot write DATA/{session}/{rel}: {exc.strerror} (run collect again to resume)"}
    except (messages.RemoteError, messages.NoReplyError, messages.ProtocolError) as exc:
        return {**out, "status": "error", "error": f"transfer interrupted (run collect again to resume): {exc}"}
    if got != digest:
        _remove(part)
        return {**out, "status": "error", "error": f"checksum mismatch (got {got[:12]}, expected {digest[:12]}); removed"}
    os.replace(part, final)
    log.info("collected %s/%s from %s (%d bytes%s)", session, rel, cid, size, ", resumed" if resumed else "")
    return {**out, "status": "copied", "sha256": digest, "resumed_from": resumed}


def _fetch(zsession, key, session, rel, part, size, timeout, chunk) -> tuple[int, str]:
    """Stream the file into ``part``, never past ``size``; (bytes resumed from, SHA-256 of the whole)."""
    os.makedirs(os.path.dirname(part), exist_ok=True)
    have = os.path.getsize(part) if os.path.exists(part) else 0
    if have > size:
        have = 0
    free = shutil.disk_usage(os.path.dirname(part)).free
    if size - have > free - FREE_MARGIN_BYTES:
        raise TransferRefused(f"{size - have} bytes to fetch but only {free} free on the coordinator's disk")
    h = hashlib.sha256()
    resumed = have
    with open(part, "r+b" if have else "w+b") as f:
        f.truncate(have)
        for block in iter(lambda: f.read(1 << 20), b""):  # what an earlier attempt fetched
            h.update(block)
        f.seek(have)
        while have < size:
            want = min(chunk, size - have)
            data, info = messages.call(zsession, key, "read", timeout=timeout, raw=True,
                                session=session, path=rel, offset=have, size=want)
            if info.get("size") != size:
                raise TransferRefused(f"{rel}: the client serves a file of {info.get('size')!r} bytes, "
                                      f"its own list says {size}")
            if len(data) > want:
                raise TransferRefused(f"{rel}: {len(data)} bytes sent where {want} were asked at offset {have}")
            if info.get("offset") != have or len(data) != info.get("n") or not data:
                raise TransferRefused(f"{rel}: bad chunk at {have} ({len(data)} bytes, {str(info)[:200]})")
            f.write(data)
            h.update(data)
            have += len(data)
        f.flush()
        os.fsync(f.fileno())
    return resumed, h.hexdigest()


def _remove(path: str) -> None:
    try:
        os.remove(path)
    except FileNotFoundError:
        pass
