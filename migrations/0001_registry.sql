-- SKU registry: SKUs, their encoded patch images, and cached embeddings per (SKU, model).

-- One-row counter: every change of a patch set takes a fresh, globally increasing patches_version,
-- so a version number is never reused (not even after delete + re-register) and a cached embedding
-- tagged with an old version can never match a newer patch set.
CREATE TABLE version_seq (
    id   INTEGER PRIMARY KEY CHECK (id = 0),
    last INTEGER NOT NULL
);
INSERT INTO version_seq (id, last) VALUES (0, 0);

CREATE TABLE skus (
    sku_id          TEXT    PRIMARY KEY NOT NULL,
    display_name    TEXT    NOT NULL,
    patches_version INTEGER NOT NULL,
    created_at_ms   INTEGER NOT NULL,
    updated_at_ms   INTEGER NOT NULL
);

CREATE TABLE patches (
    sku_id TEXT    NOT NULL REFERENCES skus (sku_id) ON DELETE CASCADE,
    seq    INTEGER NOT NULL,
    data   BLOB    NOT NULL,
    PRIMARY KEY (sku_id, seq)
);

CREATE TABLE embeddings (
    sku_id          TEXT    NOT NULL REFERENCES skus (sku_id) ON DELETE CASCADE,
    model_id        TEXT    NOT NULL,
    patches_version INTEGER NOT NULL,
    data            BLOB    NOT NULL,
    created_at_ms   INTEGER NOT NULL,
    PRIMARY KEY (sku_id, model_id)
);

-- skus_missing_embedding scans per model.
CREATE INDEX embeddings_by_model ON embeddings (model_id, sku_id, patches_version);
