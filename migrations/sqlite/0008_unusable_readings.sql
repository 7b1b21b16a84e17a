-- Samples a glitch cannot kill (issue 17): a reading that is non-finite or at the sensor's
-- range is stored as it came; which readings of a chunk were unusable is a list beside the
-- chunk (NULL for a clean chunk: almost all), and the run counts such samples.
ALTER TABLE sample_chunks ADD COLUMN unusable BLOB;
ALTER TABLE runs ADD COLUMN unusable_samples INTEGER NOT NULL DEFAULT 0;
