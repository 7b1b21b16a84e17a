-- The earliest and latest sample time (t_ns, the client's clock) in each sample chunk, so a
-- time range resolves to seqs without decoding every chunk of a run. A clock that jumps
-- backwards is accepted (and flagged time_gap), so these are a min and max, not the first
-- and last sample. Chunks stored before this migration are filled in by Store::open.
ALTER TABLE sample_chunks ADD COLUMN t_min_ns INTEGER;
ALTER TABLE sample_chunks ADD COLUMN t_max_ns INTEGER;
