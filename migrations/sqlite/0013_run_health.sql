-- Drive health (issue 20 §4): the modes and belt stiffness identified from a finished run's
-- settle windows, one row per run, listed per robot in the order the runs finished.
-- `figures` is the JSON of `service::health::RunHealth`.
CREATE TABLE run_health (
    run_id TEXT PRIMARY KEY REFERENCES runs (id),
    robot_id TEXT NOT NULL,
    finished_at_ms BIGINT NOT NULL,
    figures TEXT NOT NULL
);
CREATE INDEX run_health_by_robot ON run_health (robot_id, finished_at_ms);
