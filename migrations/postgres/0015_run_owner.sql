-- Runs owned by the identity that started them (issue 34): a token's or client
-- certificate identity's name. Resume, samples and Finish from another identity are refused
-- unless it is an admin. NULL: started with authentication off (or a replay, which the
-- server computes), resumable by any operator.
ALTER TABLE runs ADD COLUMN owner TEXT;

-- The audit trail records who started a run and an admin's resume of another's run.
ALTER TABLE audit DROP CONSTRAINT audit_action_check;
ALTER TABLE audit ADD CONSTRAINT audit_action_check
    CHECK (action IN ('create', 'update', 'delete', 'revoke', 'start', 'resume'));
ALTER TABLE audit DROP CONSTRAINT audit_kind_check;
ALTER TABLE audit ADD CONSTRAINT audit_kind_check
    CHECK (kind IN ('robot', 'bank', 'token', 'run'));
