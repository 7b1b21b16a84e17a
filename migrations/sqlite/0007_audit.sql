-- The audit trail (issue 17): every configuration and token change, who made it (a token's
-- name or a client certificate's subject), from which address, and which revision it made.
-- Written in the change's own transaction, so a change is never without its entry.
CREATE TABLE audit (
    id         INTEGER PRIMARY KEY AUTOINCREMENT,
    at_ms      INTEGER NOT NULL,
    actor      TEXT    NOT NULL,
    address    TEXT    NOT NULL,
    action     TEXT    NOT NULL CHECK (action IN ('create', 'update', 'delete', 'revoke')),
    kind       TEXT    NOT NULL CHECK (kind IN ('robot', 'bank', 'token')),
    target     TEXT    NOT NULL,
    revision   INTEGER
);
