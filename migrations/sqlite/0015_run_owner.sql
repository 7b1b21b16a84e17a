-- Runs owned by the identity that started them (issue 34): a token's or client
-- certificate identity's name. Resume, samples and Finish from another identity are refused
-- unless it is an admin. NULL: started with authentication off (or a replay, which the
-- server computes), resumable by any operator.
ALTER TABLE runs ADD COLUMN owner TEXT;

-- The audit trail records who started a run and an admin's resume of another's run: its
-- CHECKs take the new action and kind (SQLite changes a CHECK by rebuilding the table).
CREATE TABLE audit_with_runs (
    id         INTEGER PRIMARY KEY AUTOINCREMENT,
    at_ms      INTEGER NOT NULL,
    actor      TEXT    NOT NULL,
    address    TEXT    NOT NULL,
    action     TEXT    NOT NULL CHECK (action IN ('create', 'update', 'delete', 'revoke', 'start', 'resume')),
    kind       TEXT    NOT NULL CHECK (kind IN ('robot', 'bank', 'token', 'run')),
    target     TEXT    NOT NULL,
    revision   INTEGER
);
INSERT INTO audit_with_runs (id, at_ms, actor, address, action, kind, target, revision)
    SELECT id, at_ms, actor, address, action, kind, target, revision FROM audit;
DROP TABLE audit;
ALTER TABLE audit_with_runs RENAME TO audit;
