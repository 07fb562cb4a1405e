-- Version 4: a dataset may be `verifying` (a worker scans its values) and holds that
-- worker's claim: verifier_id, the claim's lease and the number of claims so far.
ALTER TABLE datasets DROP CONSTRAINT datasets_status_check;
ALTER TABLE datasets
    ADD CONSTRAINT datasets_status_check
        CHECK (status IN ('uploading', 'probing', 'verifying', 'ready', 'invalid')),
    ADD COLUMN verifier_id TEXT,
    ADD COLUMN verify_lease_expires TIMESTAMPTZ,
    ADD COLUMN verify_attempt INTEGER NOT NULL DEFAULT 0 CHECK (verify_attempt >= 0);
CREATE INDEX datasets_status_seq ON datasets (status, seq);
