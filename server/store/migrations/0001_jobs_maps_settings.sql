-- The first schema: jobs (missions and evaluations), uploaded maps, settings. IF NOT EXISTS
-- so that a database made before migrations were numbered takes this one unchanged.
CREATE TABLE IF NOT EXISTS jobs (
    id TEXT PRIMARY KEY, kind TEXT NOT NULL, status TEXT NOT NULL,
    request TEXT NOT NULL, result TEXT, error TEXT,
    progress REAL NOT NULL DEFAULT 0, steps INTEGER NOT NULL DEFAULT 0,
    created REAL NOT NULL, updated REAL NOT NULL);
CREATE INDEX IF NOT EXISTS jobs_kind_created ON jobs(kind, created);
CREATE TABLE IF NOT EXISTS maps (
    id TEXT PRIMARY KEY, width INTEGER NOT NULL, height INTEGER NOT NULL,
    bytes INTEGER NOT NULL, created REAL NOT NULL);
CREATE TABLE IF NOT EXISTS settings (key TEXT PRIMARY KEY, value TEXT NOT NULL);
