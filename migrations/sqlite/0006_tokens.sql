-- API tokens (issue 17): a random 256-bit secret is shown once; only its SHA-256 is kept,
-- with the name it is known by, its role, and when it was made and last used.
CREATE TABLE tokens (
    name          TEXT    PRIMARY KEY,
    role          TEXT    NOT NULL CHECK (role IN ('reader', 'operator', 'admin')),
    secret_sha256 BLOB    NOT NULL UNIQUE,
    created_at_ms INTEGER NOT NULL,
    last_used_ms  INTEGER
);
