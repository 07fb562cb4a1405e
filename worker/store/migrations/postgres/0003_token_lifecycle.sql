-- Version 3: tokens get a short id, an optional expiry, the time of last use and of
-- revocation. Every existing token keeps working, its id being the first 12 hex digits of
-- its sha256.
ALTER TABLE tokens
    ADD COLUMN id TEXT,
    ADD COLUMN expires TIMESTAMPTZ,
    ADD COLUMN last_used TIMESTAMPTZ,
    ADD COLUMN revoked TIMESTAMPTZ;
UPDATE tokens SET id = substr(hash, 1, 12);
ALTER TABLE tokens
    ALTER COLUMN id SET NOT NULL,
    ADD CONSTRAINT tokens_id_key UNIQUE (id);
