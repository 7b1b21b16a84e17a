-- Store::open fills in the time bounds of chunks stored before migration 2 (fill_chunk_times)
-- by looking for chunks whose t_min_ns is NULL. Without an index that look is a scan of every
-- chunk at every start (seconds on a store of a few GB); this partial index holds only such
-- chunks, so once they are filled it is empty and the look costs nothing.
CREATE INDEX sample_chunks_untimed ON sample_chunks (run_id, first_seq) WHERE t_min_ns IS NULL;
