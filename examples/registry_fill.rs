//! Fills a registry with synthetic SKUs for measuring backup and restore
//! (`scripts/backup_figures.sh`): `registry_fill --database URL --skus N --patches P` registers
//! SKU-000000 ... each with P distinct 128x128 PNG patches (noisy, so they compress like photos,
//! about 30-50 KB each), straight through the store: no model, no embeddings.

use std::io::Cursor;
use std::time::Instant;

use clap::Parser;
use image::{ImageFormat, Rgb, RgbImage};
use rand::rngs::SmallRng;
use rand::{Rng, SeedableRng};
use skupatch::store::{RegisterSku, Store, StoreConfig};

#[derive(Parser)]
struct Args {
    #[arg(long)]
    database: String,
    #[arg(long, default_value_t = 1000)]
    skus: usize,
    #[arg(long, default_value_t = 5)]
    patches: usize,
}

/// A textured product photo, different for every (sku, patch).
fn patch(rng: &mut SmallRng) -> Vec<u8> {
    let base: [u8; 3] = rng.random();
    let img = RgbImage::from_fn(128, 128, |x, y| {
        let stripe = ((x + 2 * y) / 16) % 2 == 0;
        Rgb(std::array::from_fn(|c| {
            let v = if stripe { base[c] } else { 255 - base[c] };
            v.saturating_add(rng.random_range(0..24))
        }))
    });
    let mut out = Vec::new();
    img.write_to(&mut Cursor::new(&mut out), ImageFormat::Png)
        .expect("PNG encoding");
    out
}

#[tokio::main(flavor = "current_thread")]
async fn main() -> anyhow::Result<()> {
    let a = Args::parse();
    let store = Store::open(&StoreConfig {
        url: a.database.clone(),
        max_connections: 2,
        embedding_cache_capacity: 0,
    })
    .await?;
    let mut rng = SmallRng::seed_from_u64(7);
    let t = Instant::now();
    let mut bytes = 0;
    for i in 0..a.skus {
        let patches: Vec<Vec<u8>> = (0..a.patches).map(|_| patch(&mut rng)).collect();
        bytes += patches.iter().map(Vec::len).sum::<usize>();
        store
            .register_sku(RegisterSku {
                sku_id: &format!("SKU-{i:06}"),
                display_name: &format!("Product {i}"),
                patches: &patches,
                embedding: None,
            })
            .await?;
    }
    store.close().await;
    println!(
        "registered {} SKUs x {} patches ({:.1} MB of PNG) in {} in {:.1} s",
        a.skus,
        a.patches,
        bytes as f64 / 1e6,
        a.database,
        t.elapsed().as_secs_f64()
    );
    Ok(())
}
