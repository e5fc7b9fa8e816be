-- What the PostgreSQL store has had since its first migrations, so both backends implement
-- the whole interface: leases on jobs (`needs` and the models a worker holds are JSON
-- arrays), step lines, recordings in chunks, evaluation shards, the registry of workers,
-- artifacts by content hash, and map PNGs as rows.
ALTER TABLE jobs ADD COLUMN needs TEXT NOT NULL DEFAULT '[]';
ALTER TABLE jobs ADD COLUMN cancel INTEGER NOT NULL DEFAULT 0;
ALTER TABLE jobs ADD COLUMN lease_owner TEXT;
ALTER TABLE jobs ADD COLUMN lease_until REAL;
ALTER TABLE jobs ADD COLUMN shards INTEGER NOT NULL DEFAULT 0;
ALTER TABLE jobs ADD COLUMN shards_done INTEGER NOT NULL DEFAULT 0;
CREATE INDEX jobs_waiting ON jobs(kind, status, created);
ALTER TABLE maps ADD COLUMN png BLOB;
CREATE TABLE steps (
    job TEXT NOT NULL REFERENCES jobs(id) ON DELETE CASCADE, t INTEGER NOT NULL, line TEXT NOT NULL,
    PRIMARY KEY (job, t));
CREATE TABLE recording_chunks (
    job TEXT NOT NULL REFERENCES jobs(id) ON DELETE CASCADE, k INTEGER NOT NULL, bytes BLOB NOT NULL,
    PRIMARY KEY (job, k));
CREATE TABLE shards (
    job TEXT NOT NULL REFERENCES jobs(id) ON DELETE CASCADE, k INTEGER NOT NULL,
    spec TEXT NOT NULL, status TEXT NOT NULL DEFAULT 'queued',
    lease_owner TEXT, lease_until REAL, attempts INTEGER NOT NULL DEFAULT 0,
    result TEXT,
    PRIMARY KEY (job, k));
CREATE INDEX shards_waiting ON shards(status, job, k);
CREATE TABLE workers (
    id TEXT PRIMARY KEY, host TEXT NOT NULL, pid INTEGER NOT NULL, threads INTEGER NOT NULL,
    models TEXT NOT NULL, started REAL NOT NULL, seen REAL NOT NULL);
CREATE TABLE blobs (hash TEXT PRIMARY KEY, size INTEGER NOT NULL, created REAL NOT NULL);
CREATE TABLE blob_chunks (
    hash TEXT NOT NULL REFERENCES blobs(hash) ON DELETE CASCADE, k INTEGER NOT NULL, bytes BLOB NOT NULL,
    PRIMARY KEY (hash, k));
CREATE TABLE artifact_files (
    owner TEXT NOT NULL, path TEXT NOT NULL, hash TEXT NOT NULL REFERENCES blobs(hash),
    PRIMARY KEY (owner, path));
CREATE INDEX artifact_files_hash ON artifact_files(hash);
CREATE TABLE models (name TEXT PRIMARY KEY, card TEXT NOT NULL, origin TEXT NOT NULL, created REAL NOT NULL);
CREATE TABLE checkpoints (
    job TEXT PRIMARY KEY REFERENCES jobs(id) ON DELETE CASCADE, epochs INTEGER NOT NULL, lines INTEGER NOT NULL);
