"""API-token records of the SQL store: only each token's sha256 is kept, never the token."""

from __future__ import annotations

import hashlib
import math
import secrets
from collections.abc import Mapping
from datetime import datetime, timedelta
from typing import Any

from ._contract import NotFound, StoreUnavailable, TokenInfo, TokenStatus
from ._sqlbase import SqlBase, _check_text

__all__ = ["TokenRecords"]

_TOKEN_PREFIX = "icgd_"
_TOKEN_ID_DIGITS = 12  # a token's id: this many hex digits of its sha256 (migration 0003)


def _token_hash(token: str) -> str:
    return hashlib.sha256(token.encode("utf-8")).hexdigest()


class TokenRecords(SqlBase):
    """The `tokens` table."""

    def _token_info(self, row: Mapping[str, Any], now: datetime) -> TokenInfo:
        expires, revoked = self._dec_time(row["expires"]), self._dec_time(row["revoked"])
        if revoked is not None:
            status = TokenStatus.REVOKED
        elif expires is not None and expires <= now:
            status = TokenStatus.EXPIRED
        else:
            status = TokenStatus.LIVE
        return TokenInfo(
            id=row["id"],
            user=row["user_name"],
            created=self._need_time(row["created"]),
            expires=expires,
            last_used=self._dec_time(row["last_used"]),
            revoked=revoked,
            status=status,
        )

    def create_token(self, user: str, expires_in_s: float | None = None) -> str:
        _check_text("user", user)
        if expires_in_s is not None:
            expires_in_s = float(expires_in_s)
            if not (math.isfinite(expires_in_s) and expires_in_s > 0):
                raise ValueError(f"expires_in_s must be a positive number, got {expires_in_s!r}")
        token = _TOKEN_PREFIX + secrets.token_urlsafe(32)
        with self._tx(write=True) as tx:
            now = self._now(tx)
            expires = None if expires_in_s is None else now + timedelta(seconds=expires_in_s)
            tx.run(
                "INSERT INTO tokens (hash, id, user_name, created, expires) VALUES (?, ?, ?, ?, ?)",
                (
                    _token_hash(token),
                    self.token_id(token),
                    user,
                    self._enc_time(now),
                    self._enc_time(expires),
                ),
            )
        return token

    def token_id(self, token: str) -> str:
        return _token_hash(token)[:_TOKEN_ID_DIGITS]

    def user_for_token(self, token: str) -> str | None:
        if not isinstance(token, str) or not token:
            return None
        with self._tx(write=False) as tx:
            row = tx.one("SELECT * FROM tokens WHERE hash = ?", (_token_hash(token),))
            now = self._now(tx)
        if row is None or self._token_info(row, now).status is not TokenStatus.LIVE:
            return None
        return str(row["user_name"])

    def authenticate(self, token: str, touch_every_s: float = 60.0) -> TokenInfo | None:
        if not isinstance(token, str) or not token:
            return None
        digest = _token_hash(token)  # an indexed lookup by hash: no comparison of secrets
        with self._tx(write=False) as tx:
            row = tx.one("SELECT * FROM tokens WHERE hash = ?", (digest,))
            now = self._now(tx)
        if row is None:
            return None
        info = self._token_info(row, now)
        every = timedelta(seconds=max(0.0, float(touch_every_s)))
        if info.status is not TokenStatus.LIVE or (
            info.last_used is not None and now - info.last_used < every
        ):
            return info
        try:
            with self._tx(write=True) as tx:
                now = self._now(tx)
                tx.run(
                    "UPDATE tokens SET last_used = ? WHERE hash = ?"
                    " AND (last_used IS NULL OR last_used <= ?)",
                    (self._enc_time(now), digest, self._enc_time(now - every)),
                )
        except StoreUnavailable:  # recording the use is best effort; the token is valid
            return info
        return self._token_info({**row, "last_used": self._enc_time(now)}, now)

    def list_tokens(self, user: str | None = None) -> list[TokenInfo]:
        where, params = ("", []) if user is None else (" WHERE user_name = ?", [user])
        with self._tx(write=False) as tx:
            rows = tx.rows(f"SELECT * FROM tokens{where} ORDER BY created, id", params)
            now = self._now(tx)
        return [self._token_info(r, now) for r in rows]

    def revoke_token(self, token_id: str) -> TokenInfo:
        _check_text("token_id", token_id)
        with self._tx(write=True) as tx:
            row = tx.one(f"SELECT * FROM tokens WHERE id = ?{self._for_update}", (token_id,))
            if row is None:
                raise NotFound(f"there is no token {token_id!r}; 'icgd token list' shows the ids")
            now = self._now(tx)
            if row["revoked"] is None:
                tx.run(
                    "UPDATE tokens SET revoked = ? WHERE id = ?", (self._enc_time(now), token_id)
                )
                row = {**row, "revoked": self._enc_time(now)}
        return self._token_info(row, now)

    def count_tokens(self) -> int:
        """Every token ever created counts, revoked and expired ones too (see the contract)."""
        with self._tx(write=False) as tx:
            row = tx.one("SELECT COUNT(*) AS n FROM tokens")
        return int(row["n"]) if row else 0
