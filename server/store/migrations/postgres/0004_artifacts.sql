-- Artifacts by content: each file once (its SHA-256), in bounded chunks; what holds which
-- file is `artifact_files` (owner: `model:NAME`, `dataset:NAME`, `checkpoint:JOB`), so a
-- blob no owner names is dropped.
CREATE TABLE blobs (hash TEXT PRIMARY KEY, size BIGINT NOT NULL, created DOUBLE PRECISION NOT NULL);
CREATE TABLE blob_chunks (
    hash TEXT NOT NULL REFERENCES blobs(hash) ON DELETE CASCADE, k INTEGER NOT NULL, bytes BYTEA NOT NULL,
    PRIMARY KEY (hash, k));
CREATE TABLE artifact_files (
    owner TEXT NOT NULL, path TEXT NOT NULL, hash TEXT NOT NULL REFERENCES blobs(hash),
    PRIMARY KEY (owner, path));
CREATE INDEX artifact_files_hash ON artifact_files(hash);
-- Every model of the deployment, wherever it was trained or added: its card and the node
-- that published it; its files are `artifact_files` of owner `model:NAME`.
CREATE TABLE models (name TEXT PRIMARY KEY, card TEXT NOT NULL, origin TEXT NOT NULL, created DOUBLE PRECISION NOT NULL);
-- A training's last checkpoint: the epochs it holds and the progress lines written by then.
CREATE TABLE checkpoints (
    job TEXT PRIMARY KEY REFERENCES jobs(id) ON DELETE CASCADE, epochs INTEGER NOT NULL, lines BIGINT NOT NULL);
-- Trainings ran on API nodes before, without leases: one left running is queued for a worker.
UPDATE jobs SET status = 'queued' WHERE kind = 'training' AND status = 'running' AND lease_owner IS NULL;
