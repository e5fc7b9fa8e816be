-- Uploaded datasets (their images are files under datasets/NAME/); trainings are jobs.
CREATE TABLE datasets (name TEXT PRIMARY KEY, summary TEXT NOT NULL, created REAL NOT NULL);
