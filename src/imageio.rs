//! Decoding client images safely: PNG or JPEG only, dimensions checked against a pixel limit before any
//! pixel is decoded (decompression bombs), allocation capped, every failure a message for an operator.
//! An EXIF orientation is applied, so a phone photo comes out the way up it was taken.

use std::io::Cursor;

use image::metadata::Orientation;
use image::{DynamicImage, ImageDecoder, ImageFormat, ImageReader, RgbImage};

#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ImageError {
    #[error("is empty")]
    Empty,
    #[error("is not a PNG or JPEG image (unrecognised leading bytes)")]
    UnsupportedFormat,
    #[error("is {width}x{height} = {pixels} pixels, over the limit of {limit} pixels")]
    TooLarge {
        width: u32,
        height: u32,
        pixels: u64,
        limit: u64,
    },
    #[error("is {width}x{height}, smaller than the minimum {min}x{min}")]
    TooSmall { width: u32, height: u32, min: u32 },
    #[error("could not be decoded as {format}: {reason}")]
    Corrupt {
        format: &'static str,
        reason: String,
    },
}

#[derive(Debug, Clone, Copy)]
pub struct DecodeLimits {
    pub max_pixels: u64,
    pub min_side: u32,
}

/// PNG or JPEG, by the leading bytes: the formats `decode_rgb` accepts.
pub fn sniff(bytes: &[u8]) -> Option<ImageFormat> {
    if bytes.starts_with(b"\x89PNG\r\n\x1a\n") {
        Some(ImageFormat::Png)
    } else if bytes.starts_with(&[0xFF, 0xD8, 0xFF]) {
        Some(ImageFormat::Jpeg)
    } else {
        None
    }
}

/// Decodes PNG/JPEG bytes to 8-bit RGB within `limits`, turned upright by its EXIF orientation.
pub fn decode_rgb(bytes: &[u8], limits: &DecodeLimits) -> Result<RgbImage, ImageError> {
    if bytes.is_empty() {
        return Err(ImageError::Empty);
    }
    let format = sniff(bytes).ok_or(ImageError::UnsupportedFormat)?;
    let name = if format == ImageFormat::Png {
        "PNG"
    } else {
        "JPEG"
    };
    let corrupt = |e: image::ImageError| ImageError::Corrupt {
        format: name,
        reason: e.to_string(),
    };
    let mut reader = ImageReader::with_format(Cursor::new(bytes), format);
    let (width, height) = reader.into_dimensions().map_err(corrupt)?;
    let pixels = width as u64 * height as u64;
    if pixels > limits.max_pixels {
        return Err(ImageError::TooLarge {
            width,
            height,
            pixels,
            limit: limits.max_pixels,
        });
    }
    if width < limits.min_side || height < limits.min_side {
        return Err(ImageError::TooSmall {
            width,
            height,
            min: limits.min_side,
        });
    }
    // The JPEG decoder fills a cut-off scan with grey instead of failing; a cut-off file lacks the
    // end-of-image marker after its last scan.
    if format == ImageFormat::Jpeg && !jpeg_has_end_marker(bytes) {
        return Err(ImageError::Corrupt {
            format: name,
            reason: "truncated: no end-of-image marker".into(),
        });
    }
    reader = ImageReader::with_format(Cursor::new(bytes), format);
    let mut lim = image::Limits::default();
    lim.max_image_width = Some(width);
    lim.max_image_height = Some(height);
    // RGBA16 is the widest decode target: 8 bytes a pixel, plus slack for the decoder.
    lim.max_alloc = Some(pixels * 8 + (16 << 20));
    reader.limits(lim.clone());
    let mut decoder = reader.into_decoder().map_err(corrupt)?;
    // As `ImageReader::decode` does: the output buffer counts against the allocation cap.
    lim.reserve(decoder.total_bytes()).map_err(corrupt)?;
    decoder.set_limits(lim).map_err(corrupt)?;
    // A damaged EXIF block must not cost the picture: it is read as upright.
    let orientation = decoder.orientation().unwrap_or(Orientation::NoTransforms);
    let mut img = DynamicImage::from_decoder(decoder).map_err(corrupt)?;
    img.apply_orientation(orientation);
    Ok(img.into_rgb8())
}

/// An EOI marker (FF D9) after the last start-of-scan (FF DA). Inside entropy-coded data every FF is
/// followed by 00 or a restart marker, so neither can appear there by accident.
fn jpeg_has_end_marker(bytes: &[u8]) -> bool {
    let last_sos = bytes.windows(2).rposition(|w| w == [0xFF, 0xDA]);
    match last_sos {
        Some(i) => bytes[i..].windows(2).any(|w| w == [0xFF, 0xD9]),
        None => false,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn png(w: u32, h: u32) -> Vec<u8> {
        let img = RgbImage::from_fn(w, h, |x, y| image::Rgb([x as u8, y as u8, 7]));
        let mut out = Vec::new();
        img.write_to(&mut Cursor::new(&mut out), ImageFormat::Png)
            .unwrap();
        out
    }

    const LIMITS: DecodeLimits = DecodeLimits {
        max_pixels: 1_000_000,
        min_side: 8,
    };

    #[test]
    fn decodes_png_and_jpeg() {
        let img = decode_rgb(&png(40, 30), &LIMITS).unwrap();
        assert_eq!(img.dimensions(), (40, 30));
        assert_eq!(img.get_pixel(5, 3).0, [5, 3, 7]);
        let mut jpg = Vec::new();
        img.write_to(&mut Cursor::new(&mut jpg), ImageFormat::Jpeg)
            .unwrap();
        assert_eq!(decode_rgb(&jpg, &LIMITS).unwrap().dimensions(), (40, 30));
    }

    #[test]
    fn refuses_bad_input_with_reasons() {
        assert_eq!(decode_rgb(&[], &LIMITS), Err(ImageError::Empty));
        assert_eq!(
            decode_rgb(b"GIF89a....", &LIMITS),
            Err(ImageError::UnsupportedFormat)
        );
        let p = png(40, 30);
        assert!(matches!(
            decode_rgb(&p[..p.len() / 2], &LIMITS),
            Err(ImageError::Corrupt { format: "PNG", .. })
        ));
        assert!(matches!(
            decode_rgb(&p[..20], &LIMITS),
            Err(ImageError::Corrupt { .. })
        ));
        assert!(matches!(
            decode_rgb(&png(4, 30), &LIMITS),
            Err(ImageError::TooSmall { .. })
        ));
        let small = DecodeLimits {
            max_pixels: 100,
            min_side: 1,
        };
        assert!(matches!(
            decode_rgb(&p, &small),
            Err(ImageError::TooLarge { pixels: 1200, .. })
        ));
    }

    #[test]
    fn decompression_bomb_is_refused_before_decoding() {
        // A real PNG whose header claims 50000 x 50000 pixels (7.5 GB decoded): refused from the header.
        let mut p = png(8, 8);
        p[16..20].copy_from_slice(&50_000u32.to_be_bytes());
        p[20..24].copy_from_slice(&50_000u32.to_be_bytes());
        let crc = crc32(&p[12..29]);
        p[29..33].copy_from_slice(&crc.to_be_bytes());
        let limits = DecodeLimits {
            max_pixels: 40_000_000,
            min_side: 8,
        };
        assert!(matches!(
            decode_rgb(&p, &limits),
            Err(ImageError::TooLarge { width: 50_000, .. })
        ));
    }

    fn crc32(data: &[u8]) -> u32 {
        let mut crc = 0xFFFF_FFFFu32;
        for &b in data {
            crc ^= b as u32;
            for _ in 0..8 {
                crc = if crc & 1 != 0 {
                    (crc >> 1) ^ 0xEDB8_8320
                } else {
                    crc >> 1
                };
            }
        }
        !crc
    }
}
