-- An event is the same event when its seq, kind and text are: a resent one (after a
-- reconnect) is ignored, but two different markers at one seq are both kept. Schema 1 keyed
-- events by (run_id, seq, kind) and silently dropped the second marker. SQLite cannot change
-- a primary key in place, so the table is rebuilt; every stored event is kept.
CREATE TABLE events_new (
    run_id  TEXT    NOT NULL REFERENCES runs (id),
    seq     INTEGER NOT NULL,
    -- pick | drop | marker
    kind    TEXT    NOT NULL,
    mass_kg REAL,
    text    TEXT
);
INSERT INTO events_new (run_id, seq, kind, mass_kg, text)
    SELECT run_id, seq, kind, mass_kg, text FROM events;
DROP TABLE events;
ALTER TABLE events_new RENAME TO events;
CREATE UNIQUE INDEX events_once ON events (run_id, seq, kind, coalesce(text, ''));
