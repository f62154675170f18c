-- codemerge's metadata in PostgreSQL, version 1: the records the embedded index keeps under
-- its keys (migrations/0001-initial.md), as tables. Applied in one transaction at start when
-- `schema_migrations` does not list it (src/pg/migrate.rs).

-- One row per codebook: its record (resolved config, next seq, schema and base chunks,
-- stored bytes) as JSON, and a version that every commit to it increments.
CREATE TABLE codebooks (
    name    text PRIMARY KEY,
    record  jsonb NOT NULL,
    version bigint NOT NULL DEFAULT 0
);

-- Entries: the record (metadata, sizes, manifest chunk, the chunks it references) and the
-- fingerprint (little-endian f32), by codebook and seq. Seqs are never reused.
CREATE TABLE entries (
    codebook    text NOT NULL REFERENCES codebooks (name) ON DELETE CASCADE,
    seq         bigint NOT NULL CHECK (seq > 0),
    record      jsonb NOT NULL,
    fingerprint bytea NOT NULL,
    PRIMARY KEY (codebook, seq)
);

-- Idempotency keys: the entry each made and the digest of its content. They go with it.
CREATE TABLE idempotency_keys (
    codebook text NOT NULL,
    key      text NOT NULL,
    seq      bigint NOT NULL,
    digest   text NOT NULL,
    PRIMARY KEY (codebook, key),
    FOREIGN KEY (codebook, seq) REFERENCES entries (codebook, seq) ON DELETE CASCADE
);

-- Chunks by BLAKE3 hash: references over all codebooks and the size. A chunk without a row
-- is garbage: the chunk store may delete it. A count reaches 0 only inside the commit that
-- deletes its row; below 0 is a bug, and the commit fails.
CREATE TABLE chunks (
    id    bytea PRIMARY KEY CHECK (length(id) = 32),
    refs  bigint NOT NULL CHECK (refs >= 0),
    bytes bigint NOT NULL CHECK (bytes >= 0)
);

-- References each codebook holds: what its deletion releases, and what its stored bytes
-- count.
CREATE TABLE codebook_chunks (
    codebook text NOT NULL REFERENCES codebooks (name) ON DELETE CASCADE,
    chunk    bytea NOT NULL,
    refs     bigint NOT NULL CHECK (refs >= 0),
    PRIMARY KEY (codebook, chunk)
);

-- Settings of the whole store: `chunks`, where the chunks are (`files` or s3://BUCKET/PREFIX).
CREATE TABLE meta (
    key   text PRIMARY KEY,
    value text NOT NULL
);
