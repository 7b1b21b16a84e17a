-- Replays (issue 20): a run derived from another by running its stored samples and events
-- through another configuration names its source. An inline bank (one not stored as a
-- configuration) is kept with the derived run, so its estimates can be explained later.
ALTER TABLE runs ADD COLUMN source_run_id TEXT REFERENCES runs (id);
ALTER TABLE runs ADD COLUMN bank_body TEXT;
CREATE INDEX runs_source ON runs (source_run_id);
