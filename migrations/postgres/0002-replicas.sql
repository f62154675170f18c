-- codemerge's metadata in PostgreSQL, version 2: several servers on one database.
--
-- Each server keeps a codebook in memory as a cache of its rows and catches up by version
-- (src/pg/replica.rs): the entries above the seqs it knows, and the seqs the commits since
-- removed. Chunks that no reference holds keep their row for a grace period, and uploads
-- lease theirs before writing them, so that no server deletes a chunk another one still
-- reads or is about to reference (src/pg/leases.rs).

-- A codebook deleted and created again under its name is a new incarnation: a server's
-- cache of the old one is dropped, not caught up. `removals_from`: the removals of every
-- version after it are in `removed_entries` (older ones were pruned).
ALTER TABLE codebooks ADD COLUMN incarnation bigserial;
ALTER TABLE codebooks ADD COLUMN removals_from bigint NOT NULL DEFAULT 0;
UPDATE codebooks SET removals_from = version;

-- The seqs each commit removed (evictions, deletes), by the codebook version it made.
CREATE TABLE removed_entries (
    codebook text NOT NULL REFERENCES codebooks (name) ON DELETE CASCADE,
    version  bigint NOT NULL,
    seq      bigint NOT NULL,
    PRIMARY KEY (codebook, version, seq)
);

-- A chunk's row now outlives its last reference: at 0 references it is kept until
-- `keep_until` (its release plus the grace) and while an upload's lease holds it, then a
-- sweep marks it `deleting_since`, deletes the object and then the row. Neither a lease nor
-- a reference may take a row being deleted. A chunk without a row is garbage.
ALTER TABLE chunks ADD COLUMN keep_until timestamptz;
ALTER TABLE chunks ADD COLUMN deleting_since timestamptz;
CREATE INDEX chunks_unreferenced ON chunks (keep_until) WHERE refs = 0;

-- Uploads' leases on the chunks they write or find stored, by server (the id in its data
-- directory, so a server restarted on it drops the leases of the uploads it was killed in):
-- how many of its uploads hold one (0: none any more; the sweep deletes the row), until when
-- at the latest.
CREATE TABLE chunk_leases (
    chunk  bytea NOT NULL REFERENCES chunks (id) ON DELETE CASCADE,
    holder text NOT NULL,
    uploads integer NOT NULL CHECK (uploads >= 0),
    until  timestamptz NOT NULL,
    PRIMARY KEY (chunk, holder)
);
