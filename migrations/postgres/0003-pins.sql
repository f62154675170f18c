-- Pinned entries: a pin replaces an entry's record (its JSON gains "pinned": true). Servers
-- whose copy of a codebook is behind catch up on the entries whose record changed since their
-- version: `changed_at` is the codebook version of the commit that last replaced the record
-- (0: never, the record is as inserted).
ALTER TABLE entries ADD COLUMN changed_at bigint NOT NULL DEFAULT 0;
-- The catch-up's query (entries of one codebook changed after a version) reads only those.
CREATE INDEX entries_changed ON entries (codebook, changed_at) WHERE changed_at > 0;
