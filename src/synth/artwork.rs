//! Where a SKU's packaging face comes from: composed from the artwork library (`layout`, a share
//! `library_share` of the faces when a library is given) or drawn procedurally (`texture`), now and then
//! on a real photo.

use rand::Rng;

use super::art::ArtLibrary;
use super::layout;
use super::texture::{self, Texture};

/// What the artwork may borrow from: real photos of this split (may be empty), and the artwork
/// library that composes a share `library_share` of the faces.
pub struct ArtSources<'a> {
    pub photos: &'a [Texture],
    pub library: Option<&'a ArtLibrary>,
    pub library_share: f32,
}

impl<'a> ArtSources<'a> {
    /// Procedural artwork and `photos` only.
    pub fn photos(photos: &'a [Texture]) -> Self {
        Self {
            photos,
            library: None,
            library_share: 0.0,
        }
    }
}

/// Draws one packaging face of `w`x`h` texels.
pub fn face<R: Rng>(rng: &mut R, w: usize, h: usize, src: &ArtSources) -> Texture {
    if let Some(lib) = src.library {
        if rng.random_bool(src.library_share as f64) {
            return layout::compose(rng, w, h, lib);
        }
    }
    texture::packaging(rng, w, h, src.photos)
}
