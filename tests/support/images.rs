//! Image bytes for test requests (`#[path]`-included by the test crates that send images).

use std::io::Cursor;

use image::{ImageFormat, RgbImage};

/// `img` as PNG bytes.
pub fn png(img: &RgbImage) -> Vec<u8> {
    let mut out = Vec::new();
    img.write_to(&mut Cursor::new(&mut out), ImageFormat::Png)
        .unwrap();
    out
}
