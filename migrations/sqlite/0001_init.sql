-- flexstate store, schema 1.
--
-- Configurations (robots and banks) are immutable revisions; a run records the exact
-- revisions it used. Samples and estimates are stored as compact little-endian chunks
-- keyed by (run_id, first_seq) (layout in src/store/codec.rs); events, moves and summaries
-- are ordinary rows for SQL analysis.

CREATE TABLE configs (
    kind            TEXT    NOT NULL CHECK (kind IN ('robot', 'bank')),
    id              TEXT    NOT NULL,
    latest_revision INTEGER NOT NULL,
    created_at_ms   INTEGER NOT NULL,
    updated_at_ms   INTEGER NOT NULL,
    deleted         INTEGER NOT NULL DEFAULT 0,
    PRIMARY KEY (kind, id)
);

CREATE TABLE config_revisions (
    kind          TEXT    NOT NULL,
    id            TEXT    NOT NULL,
    revision      INTEGER NOT NULL,
    body          TEXT    NOT NULL,
    created_at_ms INTEGER NOT NULL,
    PRIMARY KEY (kind, id, revision),
    FOREIGN KEY (kind, id) REFERENCES configs (kind, id)
);

CREATE TABLE runs (
    id                TEXT    PRIMARY KEY,
    robot_id          TEXT    NOT NULL,
    robot_revision    INTEGER NOT NULL,
    bank_id           TEXT    NOT NULL,
    bank_revision     INTEGER NOT NULL,
    label             TEXT    NOT NULL,
    sample_rate_hz    REAL    NOT NULL,
    -- JSON array of sensor ids, the order of every sample's accelerations.
    sensor_layout     TEXT    NOT NULL,
    state_dim         INTEGER NOT NULL,
    -- Estimates are sent for every k-th sample (kept for a resumed stream).
    reply_every       INTEGER NOT NULL DEFAULT 1,
    -- open | finished | interrupted
    status            TEXT    NOT NULL,
    started_at_ms     INTEGER NOT NULL,
    ended_at_ms       INTEGER,
    -- Highest seq committed, or NULL before the first commit.
    durable_seq       INTEGER,
    samples           INTEGER NOT NULL DEFAULT 0,
    duplicates        INTEGER NOT NULL DEFAULT 0,
    time_gaps         INTEGER NOT NULL DEFAULT 0,
    -- JSON RunSummary once finalized.
    summary           TEXT
);
CREATE INDEX runs_robot_started ON runs (robot_id, started_at_ms);
CREATE INDEX runs_started ON runs (started_at_ms);

CREATE TABLE sample_chunks (
    run_id    TEXT    NOT NULL REFERENCES runs (id),
    first_seq INTEGER NOT NULL,
    count     INTEGER NOT NULL,
    data      BLOB    NOT NULL,
    PRIMARY KEY (run_id, first_seq)
);

CREATE TABLE estimate_chunks (
    run_id    TEXT    NOT NULL REFERENCES runs (id),
    first_seq INTEGER NOT NULL,
    count     INTEGER NOT NULL,
    data      BLOB    NOT NULL,
    PRIMARY KEY (run_id, first_seq)
);

CREATE TABLE events (
    run_id  TEXT    NOT NULL REFERENCES runs (id),
    seq     INTEGER NOT NULL,
    -- pick | drop | marker
    kind    TEXT    NOT NULL,
    mass_kg REAL,
    text    TEXT,
    PRIMARY KEY (run_id, seq, kind)
);

CREATE TABLE moves (
    run_id            TEXT    NOT NULL REFERENCES runs (id),
    idx               INTEGER NOT NULL,
    start_seq         INTEGER NOT NULL,
    end_seq           INTEGER NOT NULL,
    from_m            REAL    NOT NULL,
    to_m              REAL    NOT NULL,
    motion_time_s     REAL    NOT NULL,
    settle_time_s     REAL,
    residual_peak_m_s2 REAL   NOT NULL,
    residual_rms_m_s2 REAL    NOT NULL,
    payload_at_end_kg REAL    NOT NULL,
    PRIMARY KEY (run_id, idx)
);
