-- A recording in bounded chunks: no row, message or buffer ever holds a whole recording
-- (PostgreSQL refuses a message over 1 GiB, and a long mission's recording is larger).
CREATE TABLE recording_chunks (
    job TEXT NOT NULL REFERENCES jobs(id) ON DELETE CASCADE, k INTEGER NOT NULL, bytes BYTEA NOT NULL,
    PRIMARY KEY (job, k));
INSERT INTO recording_chunks (job, k, bytes) SELECT job, 0, rrd FROM recordings;
DROP TABLE recordings;
