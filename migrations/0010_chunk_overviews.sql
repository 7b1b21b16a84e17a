-- Each sample chunk's overview (src/store/codec.rs, `overview`): the extremes of every
-- signal the dashboard plots over the chunk and the union of its flags, so a view of a long
-- run reads one small row per chunk instead of every sample. NULL for chunks stored before
-- this migration (and chunks split by a fixup): readers fall back to the chunk's samples.
ALTER TABLE sample_chunks ADD COLUMN overview BLOB;
