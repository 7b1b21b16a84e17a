-- Run leases (issue 19): the node that streams a run holds it. The lease is the node's id,
-- an epoch raised by every takeover, and an expiry on the database's clock (ms since the
-- Unix epoch) that the node's commits renew. Every write into a run checks the epoch in its
-- own transaction, so a node that lost the lease cannot write into the run again.
ALTER TABLE runs ADD COLUMN lease_node TEXT;
ALTER TABLE runs ADD COLUMN lease_epoch INTEGER NOT NULL DEFAULT 0;
ALTER TABLE runs ADD COLUMN lease_expires_ms INTEGER;
