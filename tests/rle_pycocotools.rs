//! Cross-checks `skupatch::rle` against pycocotools: our counts strings must decode to the same masks,
//! equal the strings pycocotools encodes, and give the same area, toBbox and IoU.
//! Needs `python3` with pycocotools (`pip install pycocotools`); CI installs it before the tests.

use std::io::Write;
use std::process::Command;

use rand::rngs::SmallRng;
use rand::{Rng, SeedableRng};
use serde_json::{json, Value};
use skupatch::rle::{iou, Rle};

struct Case {
    name: String,
    height: u32,
    width: u32,
    mask: Vec<u8>,
}

fn case(name: impl Into<String>, height: u32, width: u32, mask: Vec<u8>) -> Case {
    assert_eq!(mask.len(), (height * width) as usize);
    Case {
        name: name.into(),
        height,
        width,
        mask,
    }
}

fn random(rng: &mut SmallRng, h: u32, w: u32, p: f32) -> Vec<u8> {
    (0..h * w)
        .map(|_| (rng.random::<f32>() < p) as u8)
        .collect()
}

fn ellipse(h: u32, w: u32, cx: f32, cy: f32, rx: f32, ry: f32) -> Vec<u8> {
    let mut m = vec![0u8; (h * w) as usize];
    for y in 0..h {
        for x in 0..w {
            let (dx, dy) = ((x as f32 + 0.5 - cx) / rx, (y as f32 + 0.5 - cy) / ry);
            m[(y * w + x) as usize] = (dx * dx + dy * dy <= 1.0) as u8;
        }
    }
    m
}

fn cases() -> Vec<Case> {
    let mut rng = SmallRng::seed_from_u64(42);
    let mut v = vec![
        case("empty", 7, 3, vec![0; 21]),
        case("full", 7, 3, vec![1; 21]),
        case("one_on", 1, 1, vec![1]),
        case("one_off", 1, 1, vec![0]),
        case("corner", 3, 3, vec![0, 1, 0, 0, 0, 0, 1, 0, 0]),
    ];
    let col = random(&mut rng, 50, 1, 0.5);
    v.push(case("single_column", 50, 1, col));
    let row = random(&mut rng, 1, 50, 0.5);
    v.push(case("single_row", 1, 50, row));
    for i in 0..40 {
        let (h, w) = (rng.random_range(1..60), rng.random_range(1..60));
        let p = rng.random::<f32>();
        let m = random(&mut rng, h, w, p);
        v.push(case(format!("random_{i}"), h, w, m));
    }
    // Same-size pairs for IoU (random densities) at the end of the list.
    for i in 0..20 {
        let p = rng.random::<f32>();
        let m = random(&mut rng, 24, 31, p);
        v.push(case(format!("pair_{i}"), 24, 31, m));
    }
    // Shaped masks at camera resolution: long runs, large deltas, runs spanning columns.
    let (h, w) = (480u32, 640u32);
    v.push(case(
        "ellipse",
        h,
        w,
        ellipse(h, w, 320.0, 240.0, 200.0, 120.0),
    ));
    v.push(case(
        "ellipse_shifted",
        h,
        w,
        ellipse(h, w, 360.0, 230.0, 150.0, 140.0),
    ));
    v.push(case(
        "small_ellipse",
        h,
        w,
        ellipse(h, w, 20.0, 460.0, 6.0, 3.5),
    ));
    let mut blocks = vec![0u8; (h * w) as usize];
    for y in 0..h {
        for x in 0..w {
            // Full-height stripes (runs wrap column boundaries) plus a rectangle.
            let stripe = (x / 37) % 3 == 0;
            let rect = (100..300).contains(&y) && (400..600).contains(&x);
            blocks[(y * w + x) as usize] = (stripe || rect) as u8;
        }
    }
    v.push(case("stripes_and_rect", h, w, blocks));
    let noisy = random(&mut rng, 300, 400, 0.5);
    v.push(case("noise_300x400", 300, 400, noisy));
    v
}

fn python_ok() -> Result<(), String> {
    let out = Command::new("python3")
        .args(["-c", "import numpy, pycocotools.mask"])
        .output()
        .map_err(|e| {
            format!("cannot run python3 ({e}); install Python 3 and `pip install pycocotools`")
        })?;
    if !out.status.success() {
        return Err(format!(
            "python3 cannot import pycocotools; install it with `pip install pycocotools`\n{}",
            String::from_utf8_lossy(&out.stderr)
        ));
    }
    Ok(())
}

#[test]
fn rle_agrees_with_pycocotools() {
    if let Err(msg) = python_ok() {
        panic!("{msg}");
    }
    let cases = cases();
    let rles: Vec<Rle> = cases
        .iter()
        .map(|c| Rle::from_mask(&c.mask, c.height, c.width))
        .collect();
    let masks: Vec<Value> = cases
        .iter()
        .zip(&rles)
        .map(|(c, r)| {
            // Our own round trips first, so a failure here names the Rust side.
            assert_eq!(r.to_mask(), c.mask, "{}: to_mask", c.name);
            let s = r.to_compressed();
            assert_eq!(
                Rle::from_compressed(&s, c.height, c.width).as_ref(),
                Ok(r),
                "{}: from_compressed",
                c.name
            );
            let bits: String = c
                .mask
                .iter()
                .map(|&v| if v != 0 { '1' } else { '0' })
                .collect();
            json!({
                "name": c.name, "height": c.height, "width": c.width, "bits": bits,
                "counts": s, "raw_counts": r.counts, "area": r.area(), "bbox": r.bbox(),
            })
        })
        .collect();
    let mut ious = Vec::new();
    for a in 0..rles.len() {
        for b in 0..rles.len() {
            let same = (rles[a].height, rles[a].width) == (rles[b].height, rles[b].width);
            // All same-size pairs among the IoU set and the camera-size shapes; self pairs elsewhere.
            let wanted =
                same && (cases[a].name.starts_with("pair_") || rles[a].height == 480 || a == b);
            if wanted {
                for crowd in [false, true] {
                    ious.push(json!({"a": a, "b": b, "crowd": crowd, "iou": iou(&rles[a], &rles[b], crowd)}));
                }
            }
        }
    }
    let n_ious = ious.len();
    let doc = json!({"masks": masks, "ious": ious});
    let mut file = tempfile::Builder::new()
        .prefix("rle_check")
        .suffix(".json")
        .tempfile()
        .expect("temp file");
    file.write_all(doc.to_string().as_bytes())
        .expect("write temp JSON");
    file.flush().expect("flush temp JSON");
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/scripts/check_rle.py");
    let out = Command::new("python3")
        .arg(script)
        .arg(file.path())
        .output()
        .expect("run check_rle.py");
    let stdout = String::from_utf8_lossy(&out.stdout);
    println!("{stdout}{}", String::from_utf8_lossy(&out.stderr));
    assert!(
        out.status.success(),
        "check_rle.py found mismatches:\n{stdout}"
    );
    assert!(
        stdout.contains(&format!(
            "checked {} masks and {n_ious} IoUs: 0 mismatches",
            cases.len()
        )),
        "unexpected script output: {stdout}"
    );
}
