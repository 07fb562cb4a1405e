-- Version 3: tokens get a short id, an optional expiry, the time of last use and of
-- revocation. The table is rebuilt (SQLite cannot add a NOT NULL column); every existing
-- token keeps working, its id being the first 12 hex digits of its sha256.
CREATE TABLE tokens_v3 (
    hash TEXT PRIMARY KEY,
    id TEXT NOT NULL UNIQUE,
    user_name TEXT NOT NULL,
    created INTEGER NOT NULL,
    expires INTEGER,
    last_used INTEGER,
    revoked INTEGER
);
INSERT INTO tokens_v3 (hash, id, user_name, created)
    SELECT hash, substr(hash, 1, 12), user_name, created FROM tokens;
DROP TABLE tokens;
ALTER TABLE tokens_v3 RENAME TO tokens;
CREATE INDEX tokens_user ON tokens (user_name);
