-- Joint angles with the samples (issue 21 §3): a chain robot's run stores one angle per
-- joint after each sample's readings, so a resume or a replay moves a pose-scheduled bank
-- through the same poses. Every run stored before has none.
ALTER TABLE runs ADD COLUMN joint_count BIGINT NOT NULL DEFAULT 0;
