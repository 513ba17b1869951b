//! Monochrome cameras. A bin seen by one has no colour, while its SKUs' photos were usually taken in
//! colour: the network would compare grey pixels with coloured ones, its colour match and colour
//! tokens disagreeing everywhere. A bin whose pixels are all grey is matched against grey copies of
//! the photos instead ([`PatchView::Luma`]), as that camera would have seen the product.

use std::borrow::Cow;

use image::RgbImage;

/// Largest channel spread (max - min of R, G, B) of a pixel that still counts as grey: a grey image
/// saved as colour JPEG comes back with a level or two of chroma rounding.
const GREY_SPREAD: u8 = 6;

/// Share of pixels above [`GREY_SPREAD`] a monochrome image may have (a coloured overlay or a few
/// hot pixels); a colour bin has far more.
const MAX_COLOURED_SHARE: f64 = 0.002;

/// How a SKU's photos are shown to the network.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum PatchView {
    /// As registered.
    Colour,
    /// Converted to grey ([`luma`]), for monochrome bins.
    Luma,
}

impl PatchView {
    /// The key its embeddings are stored and cached under: the model's id for the photos as
    /// registered, a derived one for the grey copies, so both live side by side.
    pub fn model_id(self, model_id: &str) -> Cow<'_, str> {
        match self {
            PatchView::Colour => Cow::Borrowed(model_id),
            PatchView::Luma => Cow::Owned(format!("{model_id}+luma")),
        }
    }

    /// The photo as the network sees it in this view.
    pub fn apply<'a>(self, photo: &'a RgbImage) -> Cow<'a, RgbImage> {
        match self {
            PatchView::Colour => Cow::Borrowed(photo),
            PatchView::Luma => Cow::Owned(luma(photo)),
        }
    }
}

/// True when (almost) every pixel of `img` is grey: a monochrome camera's image stored as RGB.
pub fn is_monochrome(img: &RgbImage) -> bool {
    let total = img.width() as usize * img.height() as usize;
    if total == 0 {
        return false;
    }
    let allowed = (total as f64 * MAX_COLOURED_SHARE) as usize;
    let mut coloured = 0usize;
    for p in img.pixels() {
        let [r, g, b] = p.0;
        if r.max(g).max(b) - r.min(g).min(b) > GREY_SPREAD {
            coloured += 1;
            if coloured > allowed {
                return false;
            }
        }
    }
    true
}

/// ITU-R BT.601 luma in all three channels (the weights PIL's and most cameras' grey conversion use),
/// rounded to nearest.
pub fn luma(img: &RgbImage) -> RgbImage {
    let mut out = img.clone();
    for p in out.pixels_mut() {
        let [r, g, b] = p.0.map(u32::from);
        let y = ((r * 19595 + g * 38470 + b * 7471 + 0x8000) >> 16) as u8;
        p.0 = [y, y, y];
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use image::codecs::jpeg::JpegEncoder;
    use image::Rgb;

    fn gradient(colour: bool) -> RgbImage {
        RgbImage::from_fn(64, 48, |x, y| {
            let v = (x * 4) as u8;
            if colour {
                Rgb([v, (y * 5) as u8, 255 - v])
            } else {
                Rgb([v, v, v])
            }
        })
    }

    #[test]
    fn grey_images_are_monochrome_and_colour_ones_are_not() {
        assert!(is_monochrome(&gradient(false)));
        assert!(!is_monochrome(&gradient(true)));
        assert!(!is_monochrome(&RgbImage::new(0, 0)));
        // A grey image through a colour JPEG keeps its verdict.
        let mut bytes = Vec::new();
        JpegEncoder::new_with_quality(&mut bytes, 75)
            .encode_image(&gradient(false))
            .unwrap();
        let back = image::load_from_memory(&bytes).unwrap().to_rgb8();
        assert!(is_monochrome(&back));
        // One coloured item in a grey bin makes it a colour bin.
        let mut img = gradient(false);
        for y in 10..20 {
            for x in 10..20 {
                img.put_pixel(x, y, Rgb([200, 40, 40]));
            }
        }
        assert!(!is_monochrome(&img));
    }

    #[test]
    fn luma_uses_bt601_weights_and_is_idempotent() {
        let img = RgbImage::from_pixel(2, 2, Rgb([255, 0, 0]));
        assert_eq!(luma(&img).get_pixel(0, 0).0, [76, 76, 76]);
        let img = RgbImage::from_pixel(2, 2, Rgb([0, 255, 0]));
        assert_eq!(luma(&img).get_pixel(0, 0).0, [150, 150, 150]);
        let img = RgbImage::from_pixel(2, 2, Rgb([0, 0, 255]));
        assert_eq!(luma(&img).get_pixel(0, 0).0, [29, 29, 29]);
        let grey = gradient(false);
        assert_eq!(luma(&grey), grey);
        let once = luma(&gradient(true));
        assert_eq!(luma(&once), once);
        assert!(is_monochrome(&once));
    }

    #[test]
    fn views_key_their_embeddings_apart() {
        assert_eq!(PatchView::Colour.model_id("m1"), "m1");
        assert_eq!(PatchView::Luma.model_id("m1"), "m1+luma");
        let img = gradient(true);
        assert_eq!(*PatchView::Colour.apply(&img), img);
        assert_eq!(*PatchView::Luma.apply(&img), luma(&img));
    }
}
