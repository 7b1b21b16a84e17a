-- One row the store writer rewrites to find out whether the database takes commits again
-- after a failure (a full or read-only disk), when no run is streaming.
CREATE TABLE store_probe (
    id INTEGER PRIMARY KEY CHECK (id = 1),
    at_ms INTEGER NOT NULL
);
