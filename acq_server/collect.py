"""Pulling a client's recorded files into the coordinator's session folder.

Each client serves its files on ``<prefix>/clients/<id>/files`` (``list``
gives path, size and SHA-256 of every finished file of a session; ``read``
gives a chunk). A file is fetched into ``<name>.part`` (resuming from its size
after an interruption), verified by SHA-256 and renamed into place. A file
that already exists with the same checksum is left alone; one with a
different checksum is never overwritten, it is reported.
"""

from __future__ import annotations

import hashlib
import logging
import os
from typing import Any

from acq_common import protocol as P

log = logging.getLogger("handle.collect")


def sha256_file(path: str) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def collect_client(zsession, keys: P.Keys, cid: str, session: str, data_dir: str, *,
                   timeout: float = 10.0, chunk: int = P.CHUNK_BYTES) -> dict[str, Any]:
    """Fetch every finished file of ``session`` from client ``cid``; a result per file."""
    key = keys.client_files(cid)
    listing = P.call(zsession, key, "list", timeout=timeout, session=session)
    files = listing.get("files")
    if not isinstance(files, list):
        raise P.ProtocolError(f"{cid}: file list reply has no 'files' list")
    results = []
    for entry in files:
        results.append(_collect_one(zsession, key, cid, session, data_dir, entry, timeout, chunk))
    return {"files": results, "ok": all(r["status"] in ("copied", "present") for r in results)}


def _collect_one(zsession, key, cid, session, data_dir, entry, timeout, chunk) -> dict[str, Any]:
    try:
        rel = P.check_relpath(entry.get("path"))
        if not os.path.basename(rel).startswith(cid + "."):
            raise P.ProtocolError(f"{cid} offered {rel}, which is not its file")
        size = P.check_int(entry.get("size"), "size", lo=0)
    except (P.ProtocolError, AttributeError) as exc:
        return {"path": str(entry)[:100], "status": "error", "error": f"rejected: {exc}"}
    out = {"path": rel, "size": size}
    if not entry.get("complete", False):
        return {**out, "status": "skipped", "error": "still being recorded"}
    digest = entry.get("sha256")
    if not isinstance(digest, str) or len(digest) != 64:
        return {**out, "status": "error", "error": "no valid sha256 offered"}
    final = os.path.join(data_dir, session, rel)
    if os.path.exists(final):
        if sha256_file(final) == digest:
            return {**out, "status": "present", "sha256": digest}
        return {**out, "status": "error",
                "error": f"{final} exists with different content; not overwritten"}
    try:
        resumed = _fetch(zsession, key, session, rel, final + ".part", size, timeout, chunk)
    except OSError as exc:  # its own message would name the temporary <file>.part
        return {**out, "status": "error", "error": f"cannot write {final}: {exc.strerror} (run collect again to resume)"}
    except (P.RemoteError, P.NoReplyError, P.ProtocolError) as exc:
        return {**out, "status": "error", "error": f"transfer interrupted (run collect again to resume): {exc}"}
    got = sha256_file(final + ".part")
    if got != digest:
        os.remove(final + ".part")
        return {**out, "status": "error", "error": f"checksum mismatch (got {got[:12]}, expected {digest[:12]}); removed"}
    os.replace(final + ".part", final)
    log.info("collected %s/%s from %s (%d bytes%s)", session, rel, cid, size, ", resumed" if resumed else "")
    return {**out, "status": "copied", "sha256": digest, "resumed_from": resumed}


def _fetch(zsession, key, session, rel, part, size, timeout, chunk) -> int:
    os.makedirs(os.path.dirname(part), exist_ok=True)
    have = os.path.getsize(part) if os.path.exists(part) else 0
    if have > size:
        have = 0
    resumed = have
    with open(part, "r+b" if have else "wb") as f:
        f.truncate(have)
        f.seek(have)
        while have < size:
            data, info = P.call(zsession, key, "read", timeout=timeout, raw=True,
                                session=session, path=rel, offset=have, size=min(chunk, size - have))
            if info.get("offset") != have or len(data) != info.get("n") or not data:
                raise P.ProtocolError(f"{rel}: bad chunk at {have} ({len(data)} bytes, {info})")
            f.write(data)
            have += len(data)
        f.flush()
        os.fsync(f.fileno())
    return resumed
