"""Browser sessions of the job pages: a signed cookie made from an API token, ended with it.

Browsers cannot send bearer headers, so ``/ui/login`` exchanges an API token for a cookie
(``icgd_session``, ``HttpOnly``, ``SameSite=Strict``, ``Path=/ui``, ``Secure`` over https).
Its value is ``<payload>.<signature>``: the payload (base64url JSON) names the user, the id
of the token it was made from, when it was issued, when it expires (the session lifetime,
never beyond the token's own expiry) and a random nonce; the signature is HMAC-SHA256 with a
secret of the deployment (:class:`SessionKeeper`, a 0600 file generated at first use). The
server keeps no session table: every request checks the signature, the expiry, that the
nonce was not signed out, and (in :mod:`service.deps`) that the token is still live in the
job store, so revoking the token ends its sessions at once.

Signing out writes the nonce, with its session's expiry, to a small list in the storage
folder (``ui-sessions-ended``); entries are dropped once their session would have expired
anyway, so the list holds at most the sign-outs of one session lifetime. It survives
restarts and is shared by every server process of one storage folder, so a copied cookie
is useless after its owner signed out.

POSTs of the pages carry a CSRF token (a hidden form field: HMAC of the session's nonce)
and must come from the page's own origin (``Origin``, or ``Referer`` when a browser sent no
``Origin``): :meth:`SessionKeeper.csrf_ok`, :func:`same_origin`.

Cookies authenticate ``/ui`` only: the JSON API (``/v1``) takes bearer tokens alone.
"""

from __future__ import annotations

import base64
import contextlib
import hashlib
import hmac
import json
import logging
import os
import secrets
import stat
import sys
import threading
import time
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path
from urllib.parse import urlsplit

if sys.platform != "win32":  # POSIX: the ended-sessions list is locked while rewritten
    import fcntl

__all__ = [
    "COOKIE",
    "COOKIE_PATH",
    "ENDED_FILE",
    "KEY_FILE",
    "Session",
    "SessionKeeper",
    "same_origin",
]

COOKIE = "icgd_session"
COOKIE_PATH = "/ui"
KEY_FILE = "ui-session.key"
ENDED_FILE = "ui-sessions-ended"
_KEY_BYTES = 32
_MAX_COOKIE = 2048
_SKEW_S = 300
_SIGN = b"icgd-ui-session.v1."
_CSRF = b"icgd-ui-csrf.v1."
_log = logging.getLogger("icgd.service")


@dataclass(frozen=True)
class Session:
    """What a valid session cookie says (its token still has to be live in the store)."""

    user: str
    token_id: str
    issued: int
    """Unix seconds."""
    expires: int
    """Unix seconds; at most the token's own expiry."""
    nonce: str


def _b64(data: bytes) -> str:
    return base64.urlsafe_b64encode(data).rstrip(b"=").decode("ascii")


def _unb64(text: str) -> bytes:
    return base64.urlsafe_b64decode(text + "=" * (-len(text) % 4))


def load_key(path: Path) -> bytes:
    """The deployment's signing secret at ``path``, generated (mode 0600) when absent.

    The new key is written to a private temporary file and linked into place, so two server
    processes starting together agree on one key and neither reads a half-written file. A
    key file readable by others is made private again (and the fact logged).
    """
    path.parent.mkdir(parents=True, exist_ok=True)
    if not path.exists():
        tmp = path.with_name(f".{path.name}.{secrets.token_hex(8)}.tmp")
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        try:
            with os.fdopen(fd, "w", encoding="ascii") as out:
                out.write(secrets.token_hex(_KEY_BYTES) + "\n")
                out.flush()
                os.fsync(out.fileno())
            with contextlib.suppress(FileExistsError):  # another process was first: use its
                os.link(tmp, path)
        finally:
            tmp.unlink(missing_ok=True)
    info = path.lstat()
    if not stat.S_ISREG(info.st_mode):
        raise RuntimeError(f"the session key {path} is not a regular file")
    if info.st_mode & 0o077:
        _log.warning("the session key %s was readable by others; made it private (0600)", path)
        os.chmod(path, 0o600)
    try:
        key = bytes.fromhex(path.read_text("ascii").strip())
    except ValueError:
        key = b""
    if len(key) < _KEY_BYTES:
        raise RuntimeError(
            f"the session key {path} does not hold {_KEY_BYTES} hex-encoded bytes; delete it "
            "to have a new one generated (that ends every browser session)"
        )
    return key


class SessionKeeper:
    """Issues and checks session cookies and CSRF tokens; keeps the sign-out list.

    ``key_file`` holds the secret (see :func:`load_key`); ``ended_file`` the nonces of
    sessions that were signed out, one ``<nonce> <expires>`` a line.
    """

    def __init__(self, key_file: Path, ended_file: Path):
        self._key = load_key(key_file)
        self._ended_file = ended_file
        self._lock = threading.Lock()
        self._ended: dict[str, int] = {}
        self._ended_stamp: tuple[int, int, int] | None = None

    # -- cookies --------------------------------------------------------------------------
    def issue(
        self,
        user: str,
        token_id: str,
        lifetime_s: float,
        token_expires: datetime | None,
        now: float | None = None,
    ) -> tuple[str, Session]:
        """A new cookie value for ``user`` signed in with token ``token_id``, and what it
        says; it expires after ``lifetime_s`` or when the token does, whichever is first."""
        issued = int(time.time() if now is None else now)
        expires = issued + max(1, int(lifetime_s))
        if token_expires is not None:
            expires = min(expires, int(token_expires.timestamp()))
        session = Session(user, token_id, issued, expires, secrets.token_urlsafe(18))
        payload = {
            "v": 1,
            "u": session.user,
            "t": session.token_id,
            "iat": session.issued,
            "exp": session.expires,
            "n": session.nonce,
        }
        body = _b64(json.dumps(payload, separators=(",", ":"), sort_keys=True).encode())
        return f"{body}.{self._sign(body)}", session

    def _sign(self, body: str) -> str:
        return _b64(hmac.new(self._key, _SIGN + body.encode("ascii"), hashlib.sha256).digest())

    def read(self, value: str, now: float | None = None) -> tuple[Session | None, str]:
        """The session a cookie value carries, or None and why not (forged, expired, signed
        out). Blocks briefly (the sign-out list is re-read when its file changed)."""
        if len(value) > _MAX_COOKIE or value.count(".") != 1:
            return None, "the session cookie is malformed"
        body, signature = value.split(".")
        if not hmac.compare_digest(self._sign(body).encode(), signature.encode("ascii", "replace")):
            return None, "the session cookie is not one this server signed"
        try:
            payload = json.loads(_unb64(body))
            session = Session(
                user=payload["u"],
                token_id=payload["t"],
                issued=payload["iat"],
                expires=payload["exp"],
                nonce=payload["n"],
            )
        except (ValueError, KeyError, TypeError):
            return None, "the session cookie is malformed"
        if payload.get("v") != 1 or not all(
            isinstance(getattr(session, f), t)
            for f, t in (
                ("user", str),
                ("token_id", str),
                ("issued", int),
                ("expires", int),
                ("nonce", str),
            )
        ):
            return None, "the session cookie is malformed"
        moment = time.time() if now is None else now
        if session.expires <= moment:
            return None, f"the session expired on {_utc(session.expires)}"
        if session.issued > moment + _SKEW_S:
            return None, "the session cookie was issued in the future"
        if self.ended(session.nonce):
            return None, "the session was signed out"
        return session, ""

    # -- CSRF ----------------------------------------------------------------------------
    def csrf(self, subject: str) -> str:
        """The CSRF token of the pages' forms for ``subject`` (``session:<nonce>`` for a
        signed-in browser, ``user:<name>`` otherwise)."""
        return _b64(hmac.new(self._key, _CSRF + subject.encode(), hashlib.sha256).digest())

    def csrf_ok(self, subject: str, value: str | None) -> bool:
        """Whether a form's CSRF field is the one of ``subject`` (compared in constant time)."""
        if not value:
            return False
        return hmac.compare_digest(self.csrf(subject).encode(), value.encode("utf-8", "replace"))

    # -- sign-out list -------------------------------------------------------------------
    def ended(self, nonce: str) -> bool:
        """Whether the session with ``nonce`` was signed out (by any process)."""
        with self._lock:
            self._refresh()
            return nonce in self._ended

    def end(self, session: Session) -> None:
        """Sign ``session`` out for good: its cookie (and every copy) stops working."""
        now = int(time.time())
        with self._lock, self._file_lock():
            self._refresh(force=True)
            entries = {n: e for n, e in self._ended.items() if e > now}
            entries[session.nonce] = session.expires
            tmp = self._ended_file.with_name(f".{self._ended_file.name}.{secrets.token_hex(8)}")
            fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
            with os.fdopen(fd, "w", encoding="ascii") as out:
                out.writelines(f"{n} {e}\n" for n, e in sorted(entries.items()))
                out.flush()
                os.fsync(out.fileno())
            os.replace(tmp, self._ended_file)
            self._ended, self._ended_stamp = entries, None

    def _refresh(self, force: bool = False) -> None:
        try:
            info = self._ended_file.stat()
        except FileNotFoundError:
            self._ended, self._ended_stamp = {}, None
            return
        stamp = (info.st_ino, info.st_mtime_ns, info.st_size)
        if stamp == self._ended_stamp and not force:
            return
        entries: dict[str, int] = {}
        for line in self._ended_file.read_text("ascii", "replace").splitlines():
            nonce, _, expires = line.partition(" ")
            if nonce and expires.isdigit():
                entries[nonce] = int(expires)
        self._ended, self._ended_stamp = entries, stamp

    @contextlib.contextmanager
    def _file_lock(self) -> Iterator[None]:
        if sys.platform == "win32":  # pragma: no cover - no flock
            yield
            return
        lock = self._ended_file.with_name(self._ended_file.name + ".lock")
        fd = os.open(lock, os.O_RDWR | os.O_CREAT, 0o600)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX)
            yield
        finally:
            os.close(fd)


def _utc(seconds: int) -> str:
    return time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime(seconds))


_DEFAULT_PORTS = {"http": 80, "https": 443}


def same_origin(headers: Mapping[str, str]) -> bool:
    """Whether a state-changing request comes from the server's own pages: its ``Origin``
    (or, when the browser sent none, its ``Referer``) names the host (and port) of the
    request's ``Host``. A request with neither header is refused."""
    host = (headers.get("host") or "").strip().lower()
    source = headers.get("origin")
    if source is None:
        source = headers.get("referer")
    if not host or not source or source.strip().lower() == "null":
        return False
    try:
        origin = urlsplit(source.strip())
        expected = urlsplit(f"//{host}")
        origin_port = origin.port or _DEFAULT_PORTS.get(origin.scheme.lower())
        expected_port = expected.port
    except ValueError:
        return False
    if origin.scheme.lower() not in _DEFAULT_PORTS or not origin.hostname:
        return False
    if origin.hostname != expected.hostname:
        return False
    if expected_port is None:
        # "Host: name" (no port): the page was on the default port of its scheme, which
        # behind a TLS-terminating proxy is https although this request arrived over http
        return origin_port == _DEFAULT_PORTS[origin.scheme.lower()]
    return origin_port == expected_port
