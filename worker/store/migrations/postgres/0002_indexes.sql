-- Version 2: indexes for the claim, the lease sweep, per-owner listing and upload expiry.
CREATE INDEX jobs_status_seq ON jobs (status, seq);
CREATE INDEX jobs_lease ON jobs (status, lease_expires);
CREATE INDEX jobs_owner_seq ON jobs (owner, seq);
CREATE INDEX jobs_dataset ON jobs (dataset_id);
CREATE INDEX datasets_owner_seq ON datasets (owner, seq);
CREATE INDEX uploads_dataset ON uploads (dataset_id);
CREATE INDEX uploads_open_expires ON uploads (expires) WHERE completed IS NULL;
CREATE INDEX tokens_user ON tokens (user_name);
