-- One-time repairs of data an older version stored, run by the server at open and
-- recorded here once done (`store::fixups`).
CREATE TABLE store_fixups (
    name TEXT PRIMARY KEY,
    done_at_ms INTEGER NOT NULL
);
