-- SKU registry on PostgreSQL: the same tables and meaning as ../0001_registry.sql (SQLite).

-- Every change of a patch set takes a fresh, globally increasing patches_version from this sequence,
-- so a version is never reused (not even after delete + re-register) and a cached embedding tagged
-- with an old version can never match a newer patch set on any replica.
CREATE SEQUENCE patches_version_seq;

-- COLLATE "C": byte order, as SQLite compares TEXT, so ListSkus pages come in the same order.
CREATE TABLE skus (
    sku_id          TEXT COLLATE "C" PRIMARY KEY NOT NULL,
    display_name    TEXT   NOT NULL,
    patches_version BIGINT NOT NULL,
    created_at_ms   BIGINT NOT NULL,
    updated_at_ms   BIGINT NOT NULL
);

CREATE TABLE patches (
    sku_id TEXT COLLATE "C" NOT NULL REFERENCES skus (sku_id) ON DELETE CASCADE,
    seq    BIGINT NOT NULL,
    data   BYTEA  NOT NULL,
    PRIMARY KEY (sku_id, seq)
);

CREATE TABLE embeddings (
    sku_id          TEXT COLLATE "C" NOT NULL REFERENCES skus (sku_id) ON DELETE CASCADE,
    model_id        TEXT   NOT NULL,
    patches_version BIGINT NOT NULL,
    data            BYTEA  NOT NULL,
    created_at_ms   BIGINT NOT NULL,
    PRIMARY KEY (sku_id, model_id)
);

-- skus_missing_embedding scans per model.
CREATE INDEX embeddings_by_model ON embeddings (model_id, sku_id, patches_version);

-- Who is computing which embedding right now, so that after a checkpoint change one replica embeds a
-- SKU while the others wait for its row instead of all computing the same thing. A claim older than
-- the claim timeout is taken over (its holder died or stalled).
CREATE TABLE embedding_claims (
    sku_id          TEXT COLLATE "C" NOT NULL REFERENCES skus (sku_id) ON DELETE CASCADE,
    model_id        TEXT   NOT NULL,
    patches_version BIGINT NOT NULL,
    claimed_at_ms   BIGINT NOT NULL,
    PRIMARY KEY (sku_id, model_id)
);
