-- Each sample chunk's overview (src/store/codec.rs, `overview`): the extremes of every
-- signal the dashboard plots over the chunk and the union of its flags, so a view of a long
-- run reads one small row per chunk instead of every sample. A table of its own, not a column
-- of sample_chunks: a column after the chunk's data would be read through the data's
-- overflow pages. Chunks stored before this migration have none (readers use their
-- samples); the fixups of store/fixups.rs only ever split chunks older than this table.
CREATE TABLE chunk_overviews (
    run_id    TEXT    NOT NULL REFERENCES runs (id),
    first_seq INTEGER NOT NULL,
    count     INTEGER NOT NULL,
    overview  BLOB    NOT NULL,
    PRIMARY KEY (run_id, first_seq)
);
