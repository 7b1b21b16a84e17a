-- flexstate store on PostgreSQL, schema 10: the same tables, columns and keys as the SQLite
-- migrations 1 to 10 produce (migrations/sqlite), so both backends give the same answers.
-- PostgreSQL support starts at schema 10; later migrations are added to both folders.
--
-- Types: every integer is BIGINT (SQLite's INTEGER is 64-bit), every real DOUBLE
-- PRECISION, every blob BYTEA. Samples and estimates stay compact chunks (src/store/codec.rs).

CREATE TABLE configs (
    kind            TEXT    NOT NULL CHECK (kind IN ('robot', 'bank')),
    id              TEXT    NOT NULL,
    latest_revision BIGINT  NOT NULL,
    created_at_ms   BIGINT  NOT NULL,
    updated_at_ms   BIGINT  NOT NULL,
    deleted         BIGINT  NOT NULL DEFAULT 0,
    PRIMARY KEY (kind, id)
);

CREATE TABLE config_revisions (
    kind          TEXT    NOT NULL,
    id            TEXT    NOT NULL,
    revision      BIGINT  NOT NULL,
    body          TEXT    NOT NULL,
    created_at_ms BIGINT  NOT NULL,
    PRIMARY KEY (kind, id, revision),
    FOREIGN KEY (kind, id) REFERENCES configs (kind, id)
);

CREATE TABLE runs (
    id                TEXT    PRIMARY KEY,
    robot_id          TEXT    NOT NULL,
    robot_revision    BIGINT  NOT NULL,
    bank_id           TEXT    NOT NULL,
    bank_revision     BIGINT  NOT NULL,
    label             TEXT    NOT NULL,
    sample_rate_hz    DOUBLE PRECISION NOT NULL,
    sensor_layout     TEXT    NOT NULL,
    state_dim         BIGINT  NOT NULL,
    reply_every       BIGINT  NOT NULL DEFAULT 1,
    status            TEXT    NOT NULL,
    started_at_ms     BIGINT  NOT NULL,
    ended_at_ms       BIGINT,
    durable_seq       BIGINT,
    samples           BIGINT  NOT NULL DEFAULT 0,
    duplicates        BIGINT  NOT NULL DEFAULT 0,
    time_gaps         BIGINT  NOT NULL DEFAULT 0,
    summary           TEXT,
    unusable_samples  BIGINT  NOT NULL DEFAULT 0
);
CREATE INDEX runs_robot_started ON runs (robot_id, started_at_ms);
CREATE INDEX runs_started ON runs (started_at_ms);

CREATE TABLE sample_chunks (
    run_id    TEXT    NOT NULL REFERENCES runs (id),
    first_seq BIGINT  NOT NULL,
    count     BIGINT  NOT NULL,
    data      BYTEA   NOT NULL,
    t_min_ns  BIGINT,
    t_max_ns  BIGINT,
    unusable  BYTEA,
    PRIMARY KEY (run_id, first_seq)
);
CREATE INDEX sample_chunks_untimed ON sample_chunks (run_id, first_seq) WHERE t_min_ns IS NULL;

CREATE TABLE estimate_chunks (
    run_id    TEXT    NOT NULL REFERENCES runs (id),
    first_seq BIGINT  NOT NULL,
    count     BIGINT  NOT NULL,
    data      BYTEA   NOT NULL,
    PRIMARY KEY (run_id, first_seq)
);

-- `ord` keeps the order events came in (SQLite's rowid).
CREATE TABLE events (
    run_id  TEXT    NOT NULL REFERENCES runs (id),
    seq     BIGINT  NOT NULL,
    kind    TEXT    NOT NULL,
    mass_kg DOUBLE PRECISION,
    text    TEXT,
    ord     BIGINT  GENERATED ALWAYS AS IDENTITY
);
CREATE UNIQUE INDEX events_once ON events (run_id, seq, kind, coalesce(text, ''));

CREATE TABLE moves (
    run_id             TEXT    NOT NULL REFERENCES runs (id),
    idx                BIGINT  NOT NULL,
    start_seq          BIGINT  NOT NULL,
    end_seq            BIGINT  NOT NULL,
    from_m             DOUBLE PRECISION NOT NULL,
    to_m               DOUBLE PRECISION NOT NULL,
    motion_time_s      DOUBLE PRECISION NOT NULL,
    settle_time_s      DOUBLE PRECISION,
    residual_peak_m_s2 DOUBLE PRECISION NOT NULL,
    residual_rms_m_s2  DOUBLE PRECISION NOT NULL,
    payload_at_end_kg  DOUBLE PRECISION NOT NULL,
    PRIMARY KEY (run_id, idx)
);

CREATE TABLE store_probe (
    id    BIGINT PRIMARY KEY CHECK (id = 1),
    at_ms BIGINT NOT NULL
);

CREATE TABLE store_fixups (
    name       TEXT PRIMARY KEY,
    done_at_ms BIGINT NOT NULL
);

CREATE TABLE tokens (
    name          TEXT    PRIMARY KEY,
    role          TEXT    NOT NULL CHECK (role IN ('reader', 'operator', 'admin')),
    secret_sha256 BYTEA   NOT NULL UNIQUE,
    created_at_ms BIGINT  NOT NULL,
    last_used_ms  BIGINT
);

CREATE TABLE audit (
    id         BIGINT  GENERATED ALWAYS AS IDENTITY PRIMARY KEY,
    at_ms      BIGINT  NOT NULL,
    actor      TEXT    NOT NULL,
    address    TEXT    NOT NULL,
    action     TEXT    NOT NULL CHECK (action IN ('create', 'update', 'delete', 'revoke')),
    kind       TEXT    NOT NULL CHECK (kind IN ('robot', 'bank', 'token')),
    target     TEXT    NOT NULL,
    revision   BIGINT
);

CREATE TABLE chunk_overviews (
    run_id    TEXT    NOT NULL REFERENCES runs (id),
    first_seq BIGINT  NOT NULL,
    count     BIGINT  NOT NULL,
    overview  BYTEA   NOT NULL,
    PRIMARY KEY (run_id, first_seq)
);

-- The chunks are little-endian floats, which PostgreSQL's pglz barely compresses: trying
-- cost three quarters of the server's CPU on a write benchmark (perf: pglz_compress). They
-- are stored out of line uncompressed instead (SQLite never compresses).
ALTER TABLE sample_chunks ALTER COLUMN data SET STORAGE EXTERNAL;
ALTER TABLE sample_chunks ALTER COLUMN unusable SET STORAGE EXTERNAL;
ALTER TABLE estimate_chunks ALTER COLUMN data SET STORAGE EXTERNAL;
ALTER TABLE chunk_overviews ALTER COLUMN overview SET STORAGE EXTERNAL;
