//! The packaging artwork library (`synth --art-dir`): photos, stickers (icons, emoji: RGBA) and font
//! families that `scripts/fetch_art.sh` lays out as `DIR/<train|test>/<kind>/<source>/...`. Each split
//! reads only its own folder, so Train and Test never share a *source* (a photo package, an icon
//! theme, a font family), not just a file: validation measures artwork the network has never seen
//! the like of. `docs/DATA.md` lists the sources and their licences.

use std::path::{Path, PathBuf};

use ab_glyph::FontVec;
use anyhow::{ensure, Context, Result};
use image::{RgbImage, RgbaImage};

use super::photos::open_downscaled;
use super::Split;

/// Photos are kept at most this long a side: a face is 256 texels wide.
const PHOTO_SIDE: u32 = 384;
/// Stickers are kept at most this long a side.
const STICKER_SIDE: u32 = 128;
/// Per split, at most this many photos and stickers are held in memory (an even subsample of the
/// sorted file list beyond it).
const MAX_PHOTOS: usize = 2500;
const MAX_STICKERS: usize = 6000;

pub struct ArtLibrary {
    pub photos: Vec<RgbImage>,
    pub stickers: Vec<RgbaImage>,
    pub fonts: Vec<FontVec>,
}

impl std::fmt::Debug for ArtLibrary {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ArtLibrary")
            .field("photos", &self.photos.len())
            .field("stickers", &self.stickers.len())
            .field("fonts", &self.fonts.len())
            .finish()
    }
}

/// Every file under `dir` (recursively) whose name ends in one of `exts`, sorted.
fn files_under(dir: &Path, exts: &[&str]) -> Vec<PathBuf> {
    let mut out = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        let Ok(entries) = std::fs::read_dir(&d) else {
            continue;
        };
        for e in entries.flatten() {
            let p = e.path();
            if p.is_dir() {
                stack.push(p);
            } else if let Some(n) = p.file_name().and_then(|n| n.to_str()) {
                let l = n.to_ascii_lowercase();
                if exts.iter().any(|x| l.ends_with(x)) {
                    out.push(p);
                }
            }
        }
    }
    out.sort();
    out
}

/// An even subsample of at most `max` items, in order.
fn thin<T>(v: Vec<T>, max: usize) -> Vec<T> {
    if v.len() <= max {
        return v;
    }
    let n = v.len();
    v.into_iter()
        .enumerate()
        .filter(|(i, _)| (i * max) / n != ((i + 1) * max) / n)
        .map(|(_, x)| x)
        .collect()
}

impl ArtLibrary {
    /// Loads `dir/<split>/`; unreadable files are skipped with a warning.
    pub fn load(dir: &Path, split: Split) -> Result<Self> {
        let root = dir.join(split.prefix());
        ensure!(
            root.is_dir(),
            "art library {} has no {}/ folder (run scripts/fetch_art.sh)",
            dir.display(),
            split.prefix()
        );
        let mut photos = Vec::new();
        for p in thin(
            files_under(&root.join("photos"), &[".jpg", ".jpeg", ".png"]),
            MAX_PHOTOS,
        ) {
            if let Some(img) = open_downscaled(&p, PHOTO_SIDE) {
                if img.width() >= 32 && img.height() >= 32 {
                    photos.push(img.to_rgb8());
                }
            }
        }
        let mut stickers = Vec::new();
        for p in thin(files_under(&root.join("stickers"), &[".png"]), MAX_STICKERS) {
            if let Some(img) = open_downscaled(&p, STICKER_SIDE) {
                let img = img.to_rgba8();
                // Skip near-empty icons (all transparent or a few stray pixels).
                let opaque = img.pixels().filter(|p| p[3] > 128).count();
                if img.width() >= 16 && opaque * 10 > (img.width() * img.height()) as usize {
                    stickers.push(img);
                }
            }
        }
        let mut fonts = Vec::new();
        for p in files_under(&root.join("fonts"), &[".ttf", ".otf"]) {
            let bytes = std::fs::read(&p).with_context(|| format!("reading {}", p.display()))?;
            match FontVec::try_from_vec(bytes) {
                // A font must draw Latin letters and digits to be any use on packaging.
                Ok(f) if super::text::covers_latin(&f) => fonts.push(f),
                Ok(_) => {}
                Err(e) => tracing::warn!(path = %p.display(), error = %e, "skipping font"),
            }
        }
        ensure!(
            !fonts.is_empty(),
            "art library {} has no usable font",
            root.display()
        );
        Ok(Self {
            photos,
            stickers,
            fonts,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn thin_keeps_an_even_subsample_in_order() {
        let v: Vec<usize> = (0..100).collect();
        let t = thin(v.clone(), 10);
        assert_eq!(t.len(), 10);
        assert!(t.windows(2).all(|w| w[1] - w[0] == 10));
        assert_eq!(thin(v, 200).len(), 100);
    }

    #[test]
    fn load_reads_only_its_own_split() {
        let dir = tempfile::tempdir().unwrap();
        let font = crate::synth::text::tests::system_font_path();
        for (split, n) in [("train", 3u32), ("test", 2)] {
            let photos = dir.path().join(split).join("photos").join("src");
            let stickers = dir.path().join(split).join("stickers").join("icons");
            let fonts = dir.path().join(split).join("fonts").join("fam");
            for d in [&photos, &stickers, &fonts] {
                std::fs::create_dir_all(d).unwrap();
            }
            for i in 0..n {
                RgbImage::from_fn(600, 400, |x, y| image::Rgb([x as u8, y as u8, i as u8]))
                    .save(photos.join(format!("{i}.jpg")))
                    .unwrap();
                RgbaImage::from_fn(48, 48, |x, _| image::Rgba([200, 10, 10, (x * 5) as u8]))
                    .save(stickers.join(format!("{i}.png")))
                    .unwrap();
            }
            std::fs::copy(&font, fonts.join("a.ttf")).unwrap();
        }
        let train = ArtLibrary::load(dir.path(), Split::Train).unwrap();
        let test = ArtLibrary::load(dir.path(), Split::Test).unwrap();
        assert_eq!((train.photos.len(), train.stickers.len()), (3, 3));
        assert_eq!((test.photos.len(), test.stickers.len()), (2, 2));
        assert_eq!(train.fonts.len(), 1);
        // Downscaled to the long-side limit, aspect kept.
        assert_eq!(train.photos[0].dimensions(), (PHOTO_SIDE, 256));
        assert!(ArtLibrary::load(&dir.path().join("missing"), Split::Train).is_err());
    }
}
