"""Receiving one tus chunk: the body streamed into the upload's part file under an exclusive
lock, hashed block by block, fsynced before the offset is acknowledged, and truncated away
when it fails its checksum, overflows the declared length or is cut off while carrying a
checksum (so the offset never covers bytes that were not verified)."""

import asyncio
import base64
import contextlib
import errno
import fcntl
import hashlib
import logging
import os
from pathlib import Path
from typing import Any

from fastapi import Request
from starlette.requests import ClientDisconnect

from service.deps import off_loop
from service.state import ServiceState
from service.tus import CHECKSUM_MISMATCH, parse_checksum, parse_int_header, tus_problem
from worker.store import Upload

__all__ = ["open_locked", "receive_chunk"]

_log = logging.getLogger("icgd.service")


def open_locked(path: Path) -> int:
    """Open a part file for writing with an exclusive lock, or raise 409 when another request
    holds it (404 when it is gone)."""
    try:
        fd = os.open(path, os.O_WRONLY)
    except FileNotFoundError as exc:
        raise tus_problem(404, "the upload's bytes are gone; create the upload again") from exc
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError as exc:
        os.close(fd)
        raise tus_problem(
            409, "another request is writing this upload; wait for it, then HEAD the offset"
        ) from exc
    return fd


class _Part:
    """Blocking writes into an open part file, hashing what is written."""

    def __init__(self, fd: int, start: int, hashers: list[Any]) -> None:
        self.fd = fd
        self.start = start
        self.end = start
        self.hashers = hashers

    def reset(self) -> None:
        os.ftruncate(self.fd, self.start)

    def write(self, blocks: list[bytes]) -> None:
        data = blocks[0] if len(blocks) == 1 else b"".join(blocks)
        view = memoryview(data)
        while view:
            n = os.pwrite(self.fd, view, self.end)
            view = view[n:]
            self.end += n
        for h in self.hashers:
            h.update(data)
        # Flush block by block while the next one arrives, so that the fsync before the
        # offset is acknowledged has little left to do (disk and network overlap).
        os.fdatasync(self.fd)

    def discard(self) -> None:
        os.ftruncate(self.fd, self.start)
        os.fsync(self.fd)

    def sync(self) -> None:
        os.fsync(self.fd)


class _TooLarge(Exception):
    """The body runs past the bytes the upload may still take."""


async def _stream(request: Request, part: _Part, limit: int, block_bytes: int) -> bool:
    """Copy the body into ``part`` (at most ``limit`` bytes); False if the client went away.

    Raises :class:`_TooLarge` past ``limit`` and ``OSError`` from the disk; every write that
    was started has finished when this returns or raises.
    """
    blocks: list[bytes] = []
    size = received = 0
    pending: asyncio.Future | None = None
    connected = True
    try:
        try:
            async for chunk in request.stream():
                if not chunk:
                    continue
                received += len(chunk)
                if received > limit:
                    raise _TooLarge
                blocks.append(chunk)
                size += len(chunk)
                if size >= block_bytes:
                    if pending is not None:
                        await pending
                    pending = asyncio.ensure_future(off_loop(part.write, blocks))
                    blocks, size = [], 0
        except ClientDisconnect:
            connected = False
        if pending is not None:
            await pending
            pending = None
        if blocks:
            await off_loop(part.write, blocks)
    finally:
        if pending is not None:
            with contextlib.suppress(Exception):
                await pending
    return connected


async def receive_chunk(request: Request, state: ServiceState, upload: Upload, offset: int) -> int:
    """Receive one chunk of ``upload`` at ``offset``; the new durable offset."""
    if offset != upload.offset:
        raise tus_problem(
            409,
            f"Upload-Offset {offset} does not match the server's offset {upload.offset}; "
            "send the bytes from there (HEAD tells the offset)",
            headers={"Upload-Offset": str(upload.offset)},
        )
    if upload.completed is not None:
        return upload.offset
    declared = parse_int_header(request, "content-length")
    room = upload.length - offset
    if declared is not None and declared > room:
        raise tus_problem(
            413,
            f"the chunk of {declared} bytes at offset {offset} runs past Upload-Length "
            f"{upload.length} ({room} bytes remain)",
        )
    checksum = parse_checksum(request.headers.get("upload-checksum"))
    fd = await off_loop(open_locked, Path(upload.path))
    try:
        current = await off_loop(state.store.get_upload, upload.id)
        if current is None or current.offset != offset:
            now = None if current is None else current.offset
            raise tus_problem(
                409,
                f"the upload moved on to offset {now} meanwhile; HEAD it and resume from there",
                headers={} if now is None else {"Upload-Offset": str(now)},
            )
        cached = state.running_hashes.get(upload.id)
        if cached is not None and cached[0] == offset:
            file_hash = cached[1].copy()
        elif offset == 0:
            file_hash = hashlib.sha256()
        else:
            file_hash = None
        chunk_hash = hashlib.new(checksum[0]) if checksum else None
        hashers = [h for h in (file_hash, chunk_hash) if h is not None]
        part = _Part(fd, offset, hashers)
        await off_loop(part.reset)
        try:
            connected = await _stream(request, part, room, state.settings.write_buffer_bytes)
        except _TooLarge:
            await off_loop(part.discard)
            raise tus_problem(
                413,
                f"the chunk at offset {offset} runs past Upload-Length {upload.length}; nothing "
                "of it was kept",
                headers={"Upload-Offset": str(offset)},
            ) from None
        except OSError as exc:
            await off_loop(part.discard)
            full = exc.errno in (errno.ENOSPC, errno.EDQUOT)
            if not full:
                _log.error("writing upload %s failed", upload.id, exc_info=exc)
            raise tus_problem(
                507 if full else 500,
                ("the server's disk is full" if full else "the server could not write the chunk")
                + f"; nothing of the chunk at offset {offset} was kept, retry later",
                headers={"Upload-Offset": str(offset)},
            ) from exc
        if checksum is not None and chunk_hash is not None:  # both or neither (above)
            if not connected:  # an unverifiable partial chunk is not kept
                await off_loop(part.discard)
                return offset
            if chunk_hash.digest() != checksum[1]:
                await off_loop(part.discard)
                raise tus_problem(
                    CHECKSUM_MISMATCH,
                    f"Upload-Checksum mismatch: the {checksum[0]} of the {part.end - offset} "
                    f"bytes received at offset {offset} is "
                    f"{base64.b64encode(chunk_hash.digest()).decode()}, not "
                    f"{base64.b64encode(checksum[1]).decode()}; nothing was kept, resend the chunk",
                    headers={"Upload-Offset": str(offset)},
                )
        await off_loop(part.sync)
        new_offset = part.end
        if new_offset != offset:
            if not await off_loop(state.store.advance_upload, upload.id, offset, new_offset):
                raise tus_problem(409, "the upload moved on meanwhile; HEAD it and resume")
            if file_hash is not None:
                state.running_hashes[upload.id] = (new_offset, file_hash)
        if new_offset == upload.length:
            await off_loop(state.store.complete_upload, upload.id)
            entry = state.running_hashes.pop(upload.id, None)
            if entry is not None and entry[0] == upload.length:
                state.digests[upload.id] = entry[1].hexdigest()
        return new_offset
    finally:
        os.close(fd)
