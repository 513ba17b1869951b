//! Real photos as artwork sources, split by a hash of the file name so Train and Test never share one
//! (and adding photos does not move the others between splits).

use std::path::Path;

use anyhow::{Context, Result};
use image::imageops::FilterType;

use super::texture::Texture;
use super::Split;

/// Share of photos that go to the Test split.
const TEST_SHARE: u64 = 30;
/// Photos are downscaled to at most this long side: artwork is sampled at a few hundred texels.
const MAX_SIDE: u32 = 384;
/// At most this many photos per split are kept in memory.
const MAX_PHOTOS: usize = 400;

fn fnv1a(s: &str) -> u64 {
    s.bytes().fold(0xcbf2_9ce4_8422_2325u64, |h, b| {
        (h ^ b as u64).wrapping_mul(0x0100_0000_01b3)
    })
}

/// Which split a photo file belongs to.
pub fn split_of(file_name: &str) -> Split {
    if fnv1a(file_name) % 100 < TEST_SHARE {
        Split::Test
    } else {
        Split::Train
    }
}

/// Opens an image and shrinks it to at most `max_side` a side (aspect kept); an unreadable file is
/// skipped with a warning.
pub fn open_downscaled(path: &Path, max_side: u32) -> Option<image::DynamicImage> {
    match image::open(path) {
        Ok(img) if img.width().max(img.height()) > max_side => {
            Some(img.resize(max_side, max_side, FilterType::Triangle))
        }
        Ok(img) => Some(img),
        Err(e) => {
            tracing::warn!(path = %path.display(), error = %e, "skipping unreadable image");
            None
        }
    }
}

/// Loads the photos of `split` from `dir` (PNG/JPEG; unreadable files are skipped with a warning).
pub fn load(dir: &Path, split: Split) -> Result<Vec<Texture>> {
    let mut names: Vec<String> = std::fs::read_dir(dir)
        .with_context(|| format!("listing photos in {}", dir.display()))?
        .filter_map(|e| e.ok())
        .filter(|e| e.file_type().map(|t| t.is_file()).unwrap_or(false))
        .filter_map(|e| e.file_name().into_string().ok())
        .filter(|n| {
            let l = n.to_ascii_lowercase();
            l.ends_with(".png") || l.ends_with(".jpg") || l.ends_with(".jpeg")
        })
        .filter(|n| split_of(n) == split)
        .collect();
    names.sort();
    names.truncate(MAX_PHOTOS);
    let mut out = Vec::with_capacity(names.len());
    for n in names {
        let path = dir.join(&n);
        if let Some(img) = open_downscaled(&path, MAX_SIDE) {
            if img.width() >= 16 && img.height() >= 16 {
                out.push(Texture::from_image(&img.to_rgb8()));
            }
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn photos_split_both_ways_and_stably() {
        let names: Vec<String> = (0..200).map(|i| format!("photo_{i}.jpg")).collect();
        let test = names.iter().filter(|n| split_of(n) == Split::Test).count();
        assert!((30..=90).contains(&test), "{test} of 200 in test");
        assert_eq!(split_of("photo_3.jpg"), split_of("photo_3.jpg"));
    }

    #[test]
    fn load_takes_each_readable_photo_into_exactly_one_split() {
        let dir = tempfile::tempdir().unwrap();
        for i in 0..12 {
            let img = image::RgbImage::from_fn(500, 40 + i, |x, y| {
                image::Rgb([x as u8, y as u8, i as u8])
            });
            img.save(dir.path().join(format!("p{i}.png"))).unwrap();
        }
        std::fs::write(dir.path().join("broken.jpg"), b"not a jpeg").unwrap();
        std::fs::write(dir.path().join("notes.txt"), b"ignored").unwrap();
        let train = load(dir.path(), Split::Train).unwrap();
        let test = load(dir.path(), Split::Test).unwrap();
        assert_eq!(train.len() + test.len(), 12);
        // Downscaled to the long-side limit, aspect kept.
        assert!(train
            .iter()
            .chain(&test)
            .all(|t| t.w == MAX_SIDE as usize && t.h < 40));
        assert!(load(&dir.path().join("missing"), Split::Train).is_err());
    }
}
