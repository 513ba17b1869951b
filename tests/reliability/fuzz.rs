//! Property tests ("fuzzing" without a nightly toolchain): image decoding, RLE against a naive
//! reference, request validation, protobuf decoding, and random bytes at the gRPC boundary.
//! Zero panics is the property everywhere; PROPTEST_CASES sets the case count (scripts/fuzz.sh).

use std::io::Cursor;

use image::{DynamicImage, ImageBuffer, ImageFormat};
use proptest::prelude::*;
use skupatch::api::validate;
use skupatch::imageio::{decode_rgb, DecodeLimits, ImageError};
use skupatch::rle::{self, Rle};

const LIMITS: DecodeLimits = DecodeLimits {
    max_pixels: 1 << 20,
    min_side: 1,
};

/// Cases per property in the normal `cargo test` (a few seconds); PROPTEST_CASES overrides.
fn cases(default: u32) -> ProptestConfig {
    let n = std::env::var("PROPTEST_CASES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(default);
    ProptestConfig {
        cases: n,
        failure_persistence: None,
        ..ProptestConfig::default()
    }
}

/// Every PNG and JPEG flavour the decoder may meet.
#[derive(Debug, Clone, Copy)]
enum Kind {
    L8,
    La8,
    Rgb8,
    Rgba8,
    L16,
    La16,
    Rgb16,
    Rgba16,
    /// Indexed colour at 1, 2, 4 or 8 bits, with transparency.
    Palette(u8),
    /// Grayscale at 1, 2 or 4 bits.
    LowGray(u8),
    JpegL8,
    JpegRgb,
    /// A JPEG carrying an EXIF orientation tag (1-8).
    JpegExif(u16),
    /// Four-channel JPEG: plain CMYK, or the YCCK transform Adobe writes.
    JpegCmyk {
        ycck: bool,
    },
}

fn kind() -> impl Strategy<Value = Kind> {
    prop_oneof![
        Just(Kind::L8),
        Just(Kind::La8),
        Just(Kind::Rgb8),
        Just(Kind::Rgba8),
        Just(Kind::L16),
        Just(Kind::La16),
        Just(Kind::Rgb16),
        Just(Kind::Rgba16),
        prop::sample::select(vec![1u8, 2, 4, 8]).prop_map(Kind::Palette),
        prop::sample::select(vec![1u8, 2, 4]).prop_map(Kind::LowGray),
        Just(Kind::JpegL8),
        Just(Kind::JpegRgb),
        (1u16..=8).prop_map(Kind::JpegExif),
        any::<bool>().prop_map(|ycck| Kind::JpegCmyk { ycck }),
    ]
}

fn encode(img: DynamicImage, format: ImageFormat) -> Vec<u8> {
    let mut out = Vec::new();
    img.write_to(&mut Cursor::new(&mut out), format).unwrap();
    out
}

fn raw_png(w: u32, h: u32, color: png::ColorType, depth: u8, seed: u8) -> Vec<u8> {
    let mut out = Vec::new();
    {
        let mut enc = png::Encoder::new(&mut out, w, h);
        enc.set_color(color);
        enc.set_depth(match depth {
            1 => png::BitDepth::One,
            2 => png::BitDepth::Two,
            4 => png::BitDepth::Four,
            _ => png::BitDepth::Eight,
        });
        if color == png::ColorType::Indexed {
            let n = 1usize << depth;
            enc.set_palette(
                (0..n * 3)
                    .map(|i| (i * 37) as u8 ^ seed)
                    .collect::<Vec<_>>(),
            );
            enc.set_trns((0..n).map(|i| (i * 91) as u8).collect::<Vec<_>>());
        }
        let row = (w as usize * depth as usize).div_ceil(8);
        let data: Vec<u8> = (0..row * h as usize)
            .map(|i| (i as u8).wrapping_mul(31) ^ seed)
            .collect();
        let mut writer = enc.write_header().unwrap();
        writer.write_image_data(&data).unwrap();
    }
    out
}

/// An APP1 EXIF segment with one orientation entry, right after SOI.
fn with_exif(jpeg: &[u8], orientation: u16) -> Vec<u8> {
    let mut tiff = b"MM\x00\x2a\x00\x00\x00\x08\x00\x01".to_vec();
    tiff.extend_from_slice(&[0x01, 0x12, 0x00, 0x03, 0, 0, 0, 1]);
    tiff.extend_from_slice(&orientation.to_be_bytes());
    tiff.extend_from_slice(&[0, 0, 0, 0, 0, 0]);
    let mut app1 = b"Exif\x00\x00".to_vec();
    app1.extend_from_slice(&tiff);
    let mut out = jpeg[..2].to_vec();
    out.extend_from_slice(&[0xFF, 0xE1]);
    out.extend_from_slice(&((app1.len() + 2) as u16).to_be_bytes());
    out.extend_from_slice(&app1);
    out.extend_from_slice(&jpeg[2..]);
    out
}

fn make(kind: Kind, w: u32, h: u32, seed: u8) -> Vec<u8> {
    let px = move |x: u32, y: u32, c: u32| (x * 7 + y * 13 + c * 29) as u8 ^ seed;
    let px16 = move |x: u32, y: u32, c: u32| (px(x, y, c) as u16) << 8 | px(y, x, c) as u16;
    use DynamicImage as D;
    use ImageFormat::{Jpeg, Png};
    match kind {
        Kind::L8 => encode(
            D::ImageLuma8(ImageBuffer::from_fn(w, h, |x, y| {
                image::Luma([px(x, y, 0)])
            })),
            Png,
        ),
        Kind::La8 => encode(
            D::ImageLumaA8(ImageBuffer::from_fn(w, h, |x, y| {
                image::LumaA([px(x, y, 0), px(x, y, 1)])
            })),
            Png,
        ),
        Kind::Rgb8 => encode(
            D::ImageRgb8(ImageBuffer::from_fn(w, h, |x, y| {
                image::Rgb([px(x, y, 0), px(x, y, 1), px(x, y, 2)])
            })),
            Png,
        ),
        Kind::Rgba8 => encode(
            D::ImageRgba8(ImageBuffer::from_fn(w, h, |x, y| {
                image::Rgba([px(x, y, 0), px(x, y, 1), px(x, y, 2), px(x, y, 3)])
            })),
            Png,
        ),
        Kind::L16 => encode(
            D::ImageLuma16(ImageBuffer::from_fn(w, h, |x, y| {
                image::Luma([px16(x, y, 0)])
            })),
            Png,
        ),
        Kind::La16 => encode(
            D::ImageLumaA16(ImageBuffer::from_fn(w, h, |x, y| {
                image::LumaA([px16(x, y, 0), px16(x, y, 1)])
            })),
            Png,
        ),
        Kind::Rgb16 => encode(
            D::ImageRgb16(ImageBuffer::from_fn(w, h, |x, y| {
                image::Rgb([px16(x, y, 0), px16(x, y, 1), px16(x, y, 2)])
            })),
            Png,
        ),
        Kind::Rgba16 => encode(
            D::ImageRgba16(ImageBuffer::from_fn(w, h, |x, y| {
                image::Rgba([px16(x, y, 0), px16(x, y, 1), px16(x, y, 2), px16(x, y, 3)])
            })),
            Png,
        ),
        Kind::Palette(d) => raw_png(w, h, png::ColorType::Indexed, d, seed),
        Kind::LowGray(d) => raw_png(w, h, png::ColorType::Grayscale, d, seed),
        Kind::JpegL8 => encode(
            D::ImageLuma8(ImageBuffer::from_fn(w, h, |x, y| {
                image::Luma([px(x, y, 0)])
            })),
            Jpeg,
        ),
        Kind::JpegRgb => encode(
            D::ImageRgb8(ImageBuffer::from_fn(w, h, |x, y| {
                image::Rgb([px(x, y, 0), px(x, y, 1), px(x, y, 2)])
            })),
            Jpeg,
        ),
        Kind::JpegExif(o) => with_exif(&make(Kind::JpegRgb, w, h, seed), o),
        Kind::JpegCmyk { ycck } => {
            let data: Vec<u8> = (0..h)
                .flat_map(|y| (0..w).flat_map(move |x| (0..4).map(move |c| px(x, y, c))))
                .collect();
            cmyk_jpeg(&data, w, h, ycck)
        }
    }
}

/// A four-channel JPEG (`data`: C, M, Y, K bytes a pixel).
fn cmyk_jpeg(data: &[u8], w: u32, h: u32, ycck: bool) -> Vec<u8> {
    let mut out = Vec::new();
    let colour = if ycck {
        jpeg_encoder::ColorType::CmykAsYcck
    } else {
        jpeg_encoder::ColorType::Cmyk
    };
    jpeg_encoder::Encoder::new(&mut out, 90)
        .encode(data, w as u16, h as u16, colour)
        .unwrap();
    out
}

/// A damaged copy: truncated, bytes flipped, a range overwritten, or all three.
#[derive(Debug, Clone)]
enum Damage {
    Truncate(prop::sample::Index),
    Flip(Vec<(prop::sample::Index, u8)>),
    Overwrite(prop::sample::Index, Vec<u8>),
}

fn damage() -> impl Strategy<Value = Damage> {
    prop_oneof![
        any::<prop::sample::Index>().prop_map(Damage::Truncate),
        prop::collection::vec((any::<prop::sample::Index>(), 1u8..=255), 1..8)
            .prop_map(Damage::Flip),
        (
            any::<prop::sample::Index>(),
            prop::collection::vec(any::<u8>(), 1..64)
        )
            .prop_map(|(i, b)| Damage::Overwrite(i, b)),
    ]
}

fn apply(mut bytes: Vec<u8>, d: &Damage) -> Vec<u8> {
    match d {
        Damage::Truncate(i) => bytes.truncate(i.index(bytes.len())),
        Damage::Flip(flips) => {
            for (i, x) in flips {
                let i = i.index(bytes.len());
                bytes[i] ^= x;
            }
        }
        Damage::Overwrite(i, b) => {
            let i = i.index(bytes.len());
            let end = (i + b.len()).min(bytes.len());
            bytes[i..end].copy_from_slice(&b[..end - i]);
        }
    }
    bytes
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

/// A CMYK JPEG (what print workflows and some scanners write), plain or Adobe's YCCK, decodes to
/// RGB: cyan ink comes out cyan, no ink white, full black ink black.
#[test]
fn cmyk_jpegs_decode_to_their_colours() {
    let (w, h) = (48u32, 16u32);
    let data: Vec<u8> = (0..h)
        .flat_map(|_| {
            (0..w).flat_map(|x| match x / 16 {
                0 => [255u8, 0, 0, 0],
                1 => [0, 0, 0, 0],
                _ => [0, 0, 0, 255],
            })
        })
        .collect();
    for ycck in [false, true] {
        let img = decode_rgb(&cmyk_jpeg(&data, w, h, ycck), &LIMITS).unwrap();
        assert_eq!(img.dimensions(), (w, h));
        let (cyan, white, black) = (
            img.get_pixel(8, 8).0,
            img.get_pixel(24, 8).0,
            img.get_pixel(40, 8).0,
        );
        let seen = format!("ycck {ycck}: {cyan:?} {white:?} {black:?}");
        let near = |p: [u8; 3], q: [u8; 3]| p.iter().zip(q).all(|(&a, b)| a.abs_diff(b) <= 12);
        assert!(near(cyan, [0, 255, 255]), "{seen}");
        assert!(near(white, [255, 255, 255]), "{seen}");
        assert!(near(black, [0, 0, 0]), "{seen}");
    }
}

/// A photo stored sideways with EXIF orientation 6 (turn 90 degrees clockwise) or 8 (counter-clockwise)
/// comes back upright: the stored left half (red) ends up on top for 6 and at the bottom for 8.
#[test]
fn exif_orientation_turns_the_picture_upright() {
    let stored = DynamicImage::ImageRgb8(ImageBuffer::from_fn(64, 32, |x, _| {
        if x < 32 {
            image::Rgb([220, 20, 20])
        } else {
            image::Rgb([20, 20, 220])
        }
    }));
    let jpeg = encode(stored, ImageFormat::Jpeg);
    let red = |p: &image::Rgb<u8>| p[0] > 150 && p[2] < 90;
    let blue = |p: &image::Rgb<u8>| p[2] > 150 && p[0] < 90;
    for (orientation, red_on_top) in [(6u16, true), (8, false)] {
        let img = decode_rgb(&with_exif(&jpeg, orientation), &LIMITS).unwrap();
        assert_eq!(img.dimensions(), (32, 64), "orientation {orientation}");
        let (top, bottom) = (img.get_pixel(16, 8), img.get_pixel(16, 56));
        assert_eq!(
            (red(top), blue(bottom)),
            (red_on_top, red_on_top),
            "orientation {orientation}: {top:?} {bottom:?}"
        );
        assert_eq!(
            (blue(top), red(bottom)),
            (!red_on_top, !red_on_top),
            "orientation {orientation}"
        );
    }
    let upright = decode_rgb(&with_exif(&jpeg, 1), &LIMITS).unwrap();
    assert_eq!(upright.dimensions(), (64, 32));
}

proptest! {
    #![proptest_config(cases(256))]

    #[test]
    fn every_colour_type_and_depth_decodes(k in kind(), w in 1u32..48, h in 1u32..48, seed: u8) {
        let bytes = make(k, w, h, seed);
        let img = decode_rgb(&bytes, &LIMITS).map_err(|e| TestCaseError::fail(format!("{k:?}: {e}")))?;
        // Orientations 5-8 turn the picture a quarter: width and height swap.
        let turned = matches!(k, Kind::JpegExif(5..=8));
        prop_assert_eq!(img.dimensions(), if turned { (h, w) } else { (w, h) });
    }

    #[test]
    fn damaged_images_never_panic(k in kind(), w in 1u32..40, h in 1u32..40, seed: u8, d in damage()) {
        let bytes = apply(make(k, w, h, seed), &d);
        if let Ok(img) = decode_rgb(&bytes, &LIMITS) {
            let (w, h) = img.dimensions();
            prop_assert!(w as u64 * h as u64 <= LIMITS.max_pixels);
        }
    }

    #[test]
    fn random_bytes_never_panic(mut bytes in prop::collection::vec(any::<u8>(), 0..2048), png_magic: bool, jpeg_magic: bool) {
        // Past the format sniffing, into the decoders.
        if png_magic && bytes.len() >= 8 {
            bytes[..8].copy_from_slice(b"\x89PNG\r\n\x1a\n");
        } else if jpeg_magic && bytes.len() >= 3 {
            bytes[..3].copy_from_slice(&[0xFF, 0xD8, 0xFF]);
        }
        let _ = decode_rgb(&bytes, &LIMITS);
    }

    #[test]
    fn huge_png_headers_are_refused_before_decoding(w: u32, h: u32, seed: u8) {
        let mut p = make(Kind::Rgb8, 8, 8, seed);
        p[16..20].copy_from_slice(&w.to_be_bytes());
        p[20..24].copy_from_slice(&h.to_be_bytes());
        let crc = crc32(&p[12..29]);
        p[29..33].copy_from_slice(&crc.to_be_bytes());
        let r = decode_rgb(&p, &LIMITS);
        if w as u64 * h as u64 > LIMITS.max_pixels {
            prop_assert!(matches!(r, Err(ImageError::TooLarge { .. }) | Err(ImageError::Corrupt { .. })), "{:?}", r);
        }
    }

    #[test]
    fn huge_jpeg_headers_are_refused_before_decoding(w in 1u16..=u16::MAX, h in 1u16..=u16::MAX, seed: u8) {
        let mut j = make(Kind::JpegRgb, 16, 16, seed);
        let sof = j.windows(2).position(|m| m == [0xFF, 0xC0]).unwrap();
        j[sof + 5..sof + 7].copy_from_slice(&h.to_be_bytes());
        j[sof + 7..sof + 9].copy_from_slice(&w.to_be_bytes());
        let r = decode_rgb(&j, &LIMITS);
        if w as u64 * h as u64 > LIMITS.max_pixels {
            prop_assert!(matches!(r, Err(ImageError::TooLarge { .. }) | Err(ImageError::Corrupt { .. })), "{:?}", r);
        }
    }
}

/// The obvious RLE: walk the mask column by column, close a run at every change.
fn naive_counts(mask: &[u8], h: usize, w: usize) -> Vec<u32> {
    let mut counts = vec![0u32];
    let mut cur = 0u8;
    for x in 0..w {
        for y in 0..h {
            let v = (mask[y * w + x] != 0) as u8;
            if v != cur {
                counts.push(0);
                cur = v;
            }
            *counts.last_mut().unwrap() += 1;
        }
    }
    counts
}

fn mask() -> impl Strategy<Value = (u32, u32, Vec<u8>)> {
    (0u32..24, 0u32..24).prop_flat_map(|(h, w)| {
        // Long runs and noise both.
        let cell = prop_oneof![Just(0u8), Just(1u8), Just(255u8)];
        (
            Just(h),
            Just(w),
            prop::collection::vec(cell, (h * w) as usize),
        )
    })
}

proptest! {
    #![proptest_config(cases(512))]

    #[test]
    fn rle_matches_the_naive_reference((h, w, m) in mask()) {
        let rle = Rle::from_mask(&m, h, w);
        let mut expect = naive_counts(&m, h as usize, w as usize);
        if h * w == 0 {
            expect = vec![0];
        }
        prop_assert_eq!(&rle.counts, &expect);
        let binary: Vec<u8> = m.iter().map(|&v| (v != 0) as u8).collect();
        prop_assert_eq!(rle.to_mask(), binary.clone());
        prop_assert_eq!(rle.area(), binary.iter().map(|&v| v as u64).sum::<u64>());
        let s = rle.to_compressed();
        let back = Rle::from_compressed(&s, h, w).map_err(|e| TestCaseError::fail(e.to_string()))?;
        prop_assert_eq!(back, rle.clone());
        prop_assert!(rle::iou(&rle, &rle, false) == 1.0 || rle.area() == 0);
        let _ = rle.bbox();
    }

    #[test]
    fn compressed_rle_garbage_never_panics(s in "[0-o]{0,40}|\\PC{0,40}", h in 0u32..1000, w in 0u32..1000) {
        if let Ok(r) = Rle::from_compressed(&s, h, w) {
            prop_assert_eq!(r.num_pixels(), h as u64 * w as u64);
            prop_assert_eq!(r.counts.iter().map(|&c| c as u64).sum::<u64>(), r.num_pixels());
        }
    }

    #[test]
    fn arbitrary_counts_never_panic(counts in prop::collection::vec(any::<u32>(), 0..12), h in 0u32..64, w in 0u32..64) {
        let r = Rle { height: h, width: w, counts };
        let m = r.to_mask();
        prop_assert_eq!(m.len(), (h * w) as usize);
        let _ = (r.area(), r.bbox(), r.to_compressed(), rle::iou(&r, &r, true));
    }
}

/// The documented SKU id rule, written independently of the validator.
fn sku_id_ok(id: &str) -> bool {
    (1..=validate::MAX_SKU_ID_LEN).contains(&id.len())
        && id
            .bytes()
            .all(|b| b.is_ascii_alphanumeric() || b"._:/-".contains(&b))
}

proptest! {
    #![proptest_config(cases(512))]

    #[test]
    fn sku_id_validation_matches_its_rule(id in "[A-Za-z0-9._:/ #é-]{0,140}|\\PC{0,20}") {
        prop_assert_eq!(validate::sku_id("f", &id).is_ok(), sku_id_ok(&id));
    }

    #[test]
    fn segment_ids_count_and_duplicates(ids in prop::collection::vec("[a-c]{1,2}", 0..20)) {
        let unique = ids.iter().collect::<std::collections::HashSet<_>>().len() == ids.len();
        let ok = !ids.is_empty() && ids.len() <= validate::MAX_SKUS_PER_SEGMENT && unique;
        prop_assert_eq!(validate::segment_sku_ids(&ids).is_ok(), ok);
    }

    #[test]
    fn scalar_fields(t: f32, n: u32, name in "\\PC{0,300}", token in "\\PC{0,40}|[0-9a-f]{0,40}") {
        prop_assert_eq!(validate::score_threshold(t).is_ok(), t.is_finite() && (0.0..=1.0).contains(&t));
        prop_assert_eq!(validate::page_size(n).is_ok(), n <= validate::MAX_PAGE_SIZE);
        let _ = validate::display_name(&name);
        if let Ok(Some(id)) = validate::decode_page_token(&token) {
            prop_assert!(sku_id_ok(&id));
            prop_assert_eq!(validate::encode_page_token(&id), token.to_ascii_lowercase());
        }
    }
}

proptest! {
    #![proptest_config(cases(1024))]

    #[test]
    fn request_messages_decode_random_bytes_without_panic(bytes in prop::collection::vec(any::<u8>(), 0..512)) {
        use prost::Message;
        use skupatch::proto::*;
        let _ = SegmentRequest::decode(bytes.as_slice());
        let _ = RegisterSkuRequest::decode(bytes.as_slice());
        let _ = AddPatchesRequest::decode(bytes.as_slice());
        let _ = GetSkuRequest::decode(bytes.as_slice());
        let _ = ListSkusRequest::decode(bytes.as_slice());
        let _ = DeleteSkuRequest::decode(bytes.as_slice());
    }

    #[test]
    fn segment_requests_round_trip(image in prop::collection::vec(any::<u8>(), 0..64), ids in prop::collection::vec("\\PC{0,8}", 0..4), t: f32, n: u32, a: bool, b: bool) {
        use prost::Message;
        let req = skupatch::proto::SegmentRequest { image, sku_ids: ids, score_threshold: t, max_instances: n, independent_skus: a, mirror: b };
        let back = skupatch::proto::SegmentRequest::decode(req.encode_to_vec().as_slice()).unwrap();
        prop_assert_eq!(back.encode_to_vec(), req.encode_to_vec());
    }
}

/// Random bytes as gRPC messages to every method of the real server: each gets a status, none kills
/// it, and a normal call works afterwards.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn random_bytes_at_the_grpc_boundary_get_a_status() {
    use bytes::Bytes;
    use rand::rngs::SmallRng;
    use rand::{Rng, SeedableRng};

    use crate::common::*;

    let cases: usize = std::env::var("PROPTEST_CASES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(64);
    let dir = tempfile::tempdir().unwrap();
    let server = start(config(&dir.path().join("t.db"))).await;
    let addr = server.addr.to_string();
    let ch = channel(&addr).await.unwrap();
    registry(&ch)
        .register_sku(register("f-0", vec![patch(0)]))
        .await
        .unwrap();
    let methods = [
        "/skupatch.v1.Segmenter/Segment",
        "/skupatch.v1.SkuRegistry/RegisterSku",
        "/skupatch.v1.SkuRegistry/AddPatches",
        "/skupatch.v1.SkuRegistry/GetSku",
        "/skupatch.v1.SkuRegistry/ListSkus",
        "/skupatch.v1.SkuRegistry/DeleteSku",
    ];
    let tcp = tokio::net::TcpStream::connect(&addr).await.unwrap();
    let (send, conn) = h2::client::handshake(tcp).await.unwrap();
    tokio::spawn(conn);
    let mut send = send.ready().await.unwrap();
    // `scripts/fuzz.sh` gives every round its own seed; a plain test run repeats one.
    let seed = std::env::var("FUZZ_SEED")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(cases as u64);
    let mut rng = SmallRng::seed_from_u64(seed);
    let mut codes = std::collections::BTreeMap::new();
    for i in 0..cases {
        let method = methods[i % methods.len()];
        let len = rng.random_range(0..600);
        let mut msg: Vec<u8> = (0..len).map(|_| rng.random()).collect();
        if i % 3 == 0 && len > 2 {
            // A valid field 1 tag so decoding gets past the first byte more often.
            msg[0] = 0x0a;
        }
        // Sometimes a lying length prefix, or a compressed flag the server did not negotiate.
        let mut frame = vec![if i % 7 == 0 { 1 } else { 0 }];
        let claimed = if i % 5 == 0 {
            len as u32 + 10
        } else {
            len as u32
        };
        frame.extend_from_slice(&claimed.to_be_bytes());
        frame.extend_from_slice(&msg);
        let req = http::Request::builder()
            .method("POST")
            .uri(format!("http://{addr}{method}"))
            .header("content-type", "application/grpc")
            .header("te", "trailers")
            .body(())
            .unwrap();
        let (resp, mut body) = send.send_request(req, false).unwrap();
        body.send_data(Bytes::from(frame), true).unwrap();
        let resp = resp.await.expect("the server answered");
        let (parts, mut body) = resp.into_parts();
        let mut status = parts.headers.get("grpc-status").cloned();
        while let Some(chunk) = body.data().await {
            let chunk = chunk.unwrap();
            body.flow_control().release_capacity(chunk.len()).unwrap();
        }
        if status.is_none() {
            status = body
                .trailers()
                .await
                .unwrap()
                .and_then(|t| t.get("grpc-status").cloned());
        }
        let status = status.expect("every answer carries a grpc-status");
        *codes
            .entry(status.to_str().unwrap().to_string())
            .or_insert(0) += 1;
        send = send.ready().await.unwrap();
    }
    println!("grpc boundary: {cases} random messages (seed {seed}), grpc-status counts {codes:?}");
    segmenter(&ch)
        .segment(segment_req(scene(), &["f-0".to_string()]))
        .await
        .unwrap();
    server.shutdown().await.unwrap();
}
