//! Test images and their bytes (`#[path]`-included by the test crates that send images).
// Each crate uses part of it.
#![allow(dead_code)]

use std::io::Cursor;

use image::{ImageFormat, Rgb, RgbImage};

/// `img` as PNG bytes.
pub fn png(img: &RgbImage) -> Vec<u8> {
    let mut out = Vec::new();
    img.write_to(&mut Cursor::new(&mut out), ImageFormat::Png)
        .unwrap();
    out
}

/// A product: a striped rectangle with a dot, on grey.
pub fn product(w: u32, h: u32, hue: u8) -> RgbImage {
    RgbImage::from_fn(w, h, |x, y| {
        let stripe = (y / 6) % 2 == 0;
        let (cx, cy) = (w as i32 / 2, h as i32 / 2);
        let d = (x as i32 - cx).pow(2) + (y as i32 - cy).pow(2);
        if d < (w.min(h) as i32 / 5).pow(2) {
            Rgb([250, 250, 250])
        } else if stripe {
            Rgb([hue, 40, 255 - hue])
        } else {
            Rgb([255 - hue / 2, hue, 60])
        }
    })
}

pub fn patches(n: usize, hue: u8) -> Vec<Vec<u8>> {
    (0..n)
        .map(|i| png(&product(96 + 8 * i as u32, 96, hue)))
        .collect()
}

/// A bin with a few copies of the product.
pub fn scene(hue: u8) -> RgbImage {
    let mut img = RgbImage::from_pixel(640, 480, Rgb([70, 80, 95]));
    let item = product(120, 90, hue);
    for (x0, y0) in [(40, 50), (300, 80), (150, 300), (420, 320)] {
        image::imageops::overlay(&mut img, &item, x0, y0);
    }
    img
}
