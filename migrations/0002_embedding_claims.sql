-- Who is computing which embedding right now (see migrations/postgres/0001_registry.sql). One SQLite
-- file has one process, so this only matters for parity with PostgreSQL; it costs nothing.
CREATE TABLE embedding_claims (
    sku_id          TEXT    NOT NULL REFERENCES skus (sku_id) ON DELETE CASCADE,
    model_id        TEXT    NOT NULL,
    patches_version INTEGER NOT NULL,
    claimed_at_ms   INTEGER NOT NULL,
    PRIMARY KEY (sku_id, model_id)
);
