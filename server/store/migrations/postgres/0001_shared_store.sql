-- The shared store: the SQLite schema's tables, plus what lets any node serve any result and
-- any worker run any job: leases on jobs and shards, step logs, recordings and uploaded
-- maps as rows.
CREATE TABLE jobs (
    id TEXT PRIMARY KEY, kind TEXT NOT NULL, status TEXT NOT NULL,
    request TEXT NOT NULL, result TEXT, error TEXT,
    progress DOUBLE PRECISION NOT NULL DEFAULT 0, steps BIGINT NOT NULL DEFAULT 0,
    created DOUBLE PRECISION NOT NULL, updated DOUBLE PRECISION NOT NULL,
    -- The models a worker must hold to run it.
    needs TEXT[] NOT NULL DEFAULT '{}',
    cancel BOOLEAN NOT NULL DEFAULT false,
    -- A mission's worker and until when (the database's clock, epoch seconds) it holds it.
    lease_owner TEXT, lease_until DOUBLE PRECISION,
    -- An evaluation's shards, and how many are done.
    shards INTEGER NOT NULL DEFAULT 0, shards_done INTEGER NOT NULL DEFAULT 0);
CREATE INDEX jobs_kind_created ON jobs(kind, created);
CREATE INDEX jobs_waiting ON jobs(kind, status, created);
CREATE TABLE maps (
    id TEXT PRIMARY KEY, width INTEGER NOT NULL, height INTEGER NOT NULL,
    bytes BIGINT NOT NULL, created DOUBLE PRECISION NOT NULL, png BYTEA NOT NULL);
CREATE TABLE settings (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE datasets (name TEXT PRIMARY KEY, summary TEXT NOT NULL, created DOUBLE PRECISION NOT NULL);
-- A mission's step log: one JSON line per step, the text its event stream sends.
CREATE TABLE steps (
    job TEXT NOT NULL REFERENCES jobs(id) ON DELETE CASCADE, t INTEGER NOT NULL, line TEXT NOT NULL,
    PRIMARY KEY (job, t));
CREATE TABLE recordings (job TEXT PRIMARY KEY REFERENCES jobs(id) ON DELETE CASCADE, rrd BYTEA NOT NULL);
-- An evaluation's shards: what each runs (eval::Shard as JSON), who holds it, its counts.
CREATE TABLE shards (
    job TEXT NOT NULL REFERENCES jobs(id) ON DELETE CASCADE, k INTEGER NOT NULL,
    spec TEXT NOT NULL, status TEXT NOT NULL DEFAULT 'queued',
    lease_owner TEXT, lease_until DOUBLE PRECISION, attempts INTEGER NOT NULL DEFAULT 0,
    result TEXT,
    PRIMARY KEY (job, k));
CREATE INDEX shards_waiting ON shards(status, job, k);
