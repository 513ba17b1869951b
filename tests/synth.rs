//! End-to-end checks of `skupatch synth` on a small run: layout, COCO validity, mask/box/area
//! consistency, occlusion (disjoint visible masks), determinism and the Train/Test split.

use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;

use skupatch::dataset::{CocoDataset, DatasetDir};
use skupatch::rle::Rle;
use skupatch::synth::{generate, Split, SynthConfig};

fn small(out: &Path, split: Split, seed: u64) -> SynthConfig {
    SynthConfig {
        out_dir: out.to_path_buf(),
        scenes: 12,
        skus: 6,
        patches_per_sku: 3,
        seed,
        split,
        width: 320,
        height: 240,
        ..SynthConfig::default()
    }
}

/// Every annotation of every 320x240 image: a known category, RLE, area and box that agree, and visible
/// masks that never overlap. Returns the instance counts per difficulty.
fn assert_exact_disjoint_masks<'a>(
    ds: &'a DatasetDir,
    cat_ids: &BTreeSet<u64>,
) -> BTreeMap<&'a str, Vec<usize>> {
    let coco = &ds.coco;
    let by_image = coco.annotations_by_image();
    let mut per_difficulty: BTreeMap<&str, Vec<usize>> = BTreeMap::new();
    for im in &coco.images {
        let img = image::open(ds.image_path(im)).unwrap();
        assert_eq!((img.width(), img.height()), (320, 240));
        let anns = by_image.get(&im.id).cloned().unwrap_or_default();
        per_difficulty
            .entry(im.difficulty.as_deref().unwrap())
            .or_default()
            .push(anns.len());
        let mut covered = vec![0u8; 320 * 240];
        for a in anns {
            assert!(cat_ids.contains(&a.category_id));
            assert_eq!(a.segmentation.size, [240, 320]);
            let rle = Rle::from_compressed(&a.segmentation.counts, 240, 320).unwrap();
            assert_eq!(rle.area() as f32, a.area);
            assert!(a.area > 0.0);
            assert_eq!(rle.bbox(), a.bbox);
            let mask = rle.to_mask();
            assert_eq!(mask.iter().filter(|&&v| v != 0).count() as f32, a.area);
            for (c, m) in covered.iter_mut().zip(&mask) {
                assert!(
                    !(*c != 0 && *m != 0),
                    "visible masks of image {} overlap",
                    im.id
                );
                *c |= *m;
            }
        }
    }
    per_difficulty
}

#[test]
fn small_run_is_a_valid_consistent_dataset() {
    let tmp = tempfile::tempdir().unwrap();
    let cfg = small(tmp.path(), Split::Train, 7);
    let summary = generate(&cfg).unwrap();
    assert_eq!(summary.images, 12);
    assert_eq!(summary.skus, 6);

    let ds = DatasetDir::open(tmp.path()).unwrap();
    let coco = &ds.coco;
    assert_eq!(coco.images.len(), 12);
    assert_eq!(coco.annotations.len(), summary.annotations);
    assert_eq!(coco.categories.len(), 6);
    let cat_ids: BTreeSet<u64> = coco.categories.iter().map(|c| c.id).collect();
    for c in &coco.categories {
        assert!(c.name.starts_with("train-"), "{}", c.name);
        let patches = ds.patch_paths(&c.name).unwrap();
        assert_eq!(patches.len(), 3, "patches of {}", c.name);
        for p in patches {
            let img = image::open(&p).unwrap();
            let (w, h) = (img.width(), img.height());
            assert!(
                w.max(h) >= 96 && w.max(h) <= 160,
                "{} is {w}x{h}",
                p.display()
            );
            assert!(
                w.min(h) * 2 >= w.max(h),
                "{} is not square-ish: {w}x{h}",
                p.display()
            );
        }
    }

    let difficulties: BTreeSet<&str> = coco
        .images
        .iter()
        .filter_map(|i| i.difficulty.as_deref())
        .collect();
    assert_eq!(difficulties, BTreeSet::from(["easy", "hard"]));

    let per_difficulty = assert_exact_disjoint_masks(&ds, &cat_ids);
    // Hard scenes hold clearly more instances than easy ones.
    let mean = |v: &Vec<usize>| v.iter().sum::<usize>() as f32 / v.len() as f32;
    assert!(
        mean(&per_difficulty["hard"]) > mean(&per_difficulty["easy"]) + 3.0,
        "{per_difficulty:?}"
    );
    assert!(per_difficulty["easy"].iter().all(|&n| (1..=6).contains(&n)));
    assert!(coco.annotations.iter().any(|a| a.iscrowd == 0));
}

/// The realistic camera and scene model (tilt, glare, scale, shadows, noise, JPEG, monochrome cameras):
/// the same seed gives the same bytes, masks stay exact and disjoint under every transform, and the
/// monochrome share shows.
#[test]
fn realistic_scenes_are_deterministic_with_exact_masks() {
    let (a, b) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let cfg = SynthConfig {
        scenes: 8,
        realism: 1.0,
        grayscale_fraction: 0.5,
        ..small(a.path(), Split::Train, 11)
    };
    generate(&cfg).unwrap();
    generate(&SynthConfig {
        out_dir: b.path().to_path_buf(),
        ..cfg.clone()
    })
    .unwrap();
    let ds = DatasetDir::open(a.path()).unwrap();
    let other = DatasetDir::open(b.path()).unwrap();
    assert_eq!(
        std::fs::read(a.path().join("annotations.json")).unwrap(),
        std::fs::read(b.path().join("annotations.json")).unwrap()
    );
    let cat_ids: BTreeSet<u64> = ds.coco.categories.iter().map(|c| c.id).collect();
    assert_exact_disjoint_masks(&ds, &cat_ids);
    let mut monochrome = 0;
    for im in &ds.coco.images {
        let (x, y) = (
            image::open(ds.image_path(im)).unwrap().to_rgb8(),
            image::open(other.image_path(im)).unwrap().to_rgb8(),
        );
        assert_eq!(
            x.as_raw(),
            y.as_raw(),
            "image {} differs between runs",
            im.id
        );
        if x.pixels().all(|p| p[0] == p[1] && p[1] == p[2]) {
            monochrome += 1;
        }
    }
    assert!(
        (1..ds.coco.images.len()).contains(&monochrome),
        "{monochrome} of {} scenes monochrome",
        ds.coco.images.len()
    );
}

#[test]
fn same_seed_same_bytes_other_seed_other_data() {
    let (a, b, c) = (
        tempfile::tempdir().unwrap(),
        tempfile::tempdir().unwrap(),
        tempfile::tempdir().unwrap(),
    );
    let mut cfg = small(a.path(), Split::Test, 3);
    cfg.scenes = 4;
    generate(&cfg).unwrap();
    generate(&SynthConfig {
        out_dir: b.path().to_path_buf(),
        ..cfg.clone()
    })
    .unwrap();
    generate(&SynthConfig {
        out_dir: c.path().to_path_buf(),
        seed: 4,
        ..cfg.clone()
    })
    .unwrap();
    let read = |p: &Path, f: &str| std::fs::read(p.join(f)).unwrap();
    assert_eq!(
        read(a.path(), "annotations.json"),
        read(b.path(), "annotations.json")
    );
    assert_eq!(
        read(a.path(), "images/test_000002.png"),
        read(b.path(), "images/test_000002.png")
    );
    assert_eq!(
        read(a.path(), "patches/test-0001/0.png"),
        read(b.path(), "patches/test-0001/0.png")
    );
    assert_ne!(
        read(a.path(), "annotations.json"),
        read(c.path(), "annotations.json")
    );
}

#[test]
fn train_and_test_skus_are_disjoint() {
    let (a, b) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let mut cfg = small(a.path(), Split::Train, 1);
    cfg.scenes = 1;
    generate(&cfg).unwrap();
    generate(&SynthConfig {
        out_dir: b.path().to_path_buf(),
        split: Split::Test,
        ..cfg.clone()
    })
    .unwrap();
    let names = |p: &Path| -> BTreeSet<String> {
        CocoDataset::load_json(&p.join("annotations.json"))
            .unwrap()
            .categories
            .into_iter()
            .map(|c| c.name)
            .collect()
    };
    let (train, test) = (names(a.path()), names(b.path()));
    assert_eq!(train.len(), 6);
    assert!(train.is_disjoint(&test));
    // Not just other names: other artwork too (the same seed must not give the same first patch).
    let p_train = std::fs::read(a.path().join("patches/train-0000/0.png")).unwrap();
    let p_test = std::fs::read(b.path().join("patches/test-0000/0.png")).unwrap();
    assert_ne!(p_train, p_test);
}

/// Per image: how far (RGB, 0..255) the floor's mean colour is from the closest item's mean colour
/// (means include print and shading, so a camouflaged item is closer, not equal: 36 against 48 here).
fn floor_to_nearest_item(dir: &Path) -> Vec<f32> {
    let ds = DatasetDir::open(dir).unwrap();
    let by_image = ds.coco.annotations_by_image();
    let mean = |img: &image::RgbImage, mask: &[u8], want: u8| {
        let (mut s, mut n) = ([0f64; 3], 0f64);
        for (p, &m) in img.pixels().zip(mask) {
            if m == want {
                for k in 0..3 {
                    s[k] += p[k] as f64;
                }
                n += 1.0;
            }
        }
        s.map(|v| v / n.max(1.0))
    };
    ds.coco
        .images
        .iter()
        .map(|im| {
            let img = image::open(ds.image_path(im)).unwrap().to_rgb8();
            let (w, h) = img.dimensions();
            let masks: Vec<Vec<u8>> = by_image[&im.id]
                .iter()
                .map(|a| {
                    Rle::from_compressed(&a.segmentation.counts, h, w)
                        .unwrap()
                        .to_mask()
                })
                .collect();
            let mut any = vec![0u8; (w * h) as usize];
            for m in &masks {
                for (a, &v) in any.iter_mut().zip(m) {
                    *a |= v;
                }
            }
            let floor = mean(&img, &any, 0);
            masks
                .iter()
                .map(|m| {
                    let c = mean(&img, m, 1);
                    (0..3)
                        .map(|k| (c[k] - floor[k]).powi(2))
                        .sum::<f64>()
                        .sqrt() as f32
                })
                .fold(f32::INFINITY, f32::min)
        })
        .collect()
}

#[test]
fn camouflage_totes_take_an_items_colour_and_leave_other_scenes_alone() {
    let (a, b, c) = (
        tempfile::tempdir().unwrap(),
        tempfile::tempdir().unwrap(),
        tempfile::tempdir().unwrap(),
    );
    let plain = small(a.path(), Split::Test, 5);
    generate(&plain).unwrap();
    generate(&SynthConfig {
        out_dir: b.path().to_path_buf(),
        camouflage_fraction: 0.5,
        ..plain.clone()
    })
    .unwrap();
    generate(&SynthConfig {
        out_dir: c.path().to_path_buf(),
        camouflage_fraction: 1.0,
        ..plain.clone()
    })
    .unwrap();
    let read =
        |p: &Path, i: usize| std::fs::read(p.join(format!("images/test_{i:06}.png"))).unwrap();
    let same = (0..plain.scenes)
        .filter(|&i| read(a.path(), i) == read(b.path(), i))
        .count();
    assert!(
        (4..=8).contains(&same),
        "{same} of 12 scenes unchanged at camouflage 0.5"
    );
    let (before, after) = (
        floor_to_nearest_item(a.path()),
        floor_to_nearest_item(c.path()),
    );
    let median = |mut v: Vec<f32>| {
        v.sort_by(f32::total_cmp);
        v[v.len() / 2]
    };
    let (before, after) = (median(before), median(after));
    assert!(
        after < 0.8 * before,
        "floor to nearest item colour: {after:.1} with camouflage, {before:.1} without"
    );
}

/// Share of a dataset's instances (crowd ones included) less than `below` visible.
fn share_hidden(dir: &Path, below: f32) -> f32 {
    let ds = DatasetDir::open(dir).unwrap();
    let v: Vec<f32> = ds
        .coco
        .annotations
        .iter()
        .map(|a| a.visible_fraction.expect("synth writes visible_fraction"))
        .collect();
    assert!(v.iter().all(|f| *f > 0.0 && *f <= 1.0), "{v:?}");
    v.iter().filter(|&&f| f < below).count() as f32 / v.len() as f32
}

/// Heaps (`--heap-fraction`): the same seed gives the same bytes, masks stay exact and disjoint,
/// heaped scenes hide clearly more of their items, and a share of 0.5 leaves the other scenes as they
/// were.
#[test]
fn heaped_scenes_hide_more_items_and_leave_other_scenes_alone() {
    let dirs: Vec<_> = (0..4).map(|_| tempfile::tempdir().unwrap()).collect();
    let plain = SynthConfig {
        hard_fraction: 1.0,
        ..small(dirs[0].path(), Split::Test, 9)
    };
    let with = |i: usize, heap_fraction: f32| SynthConfig {
        out_dir: dirs[i].path().to_path_buf(),
        heap_fraction,
        ..plain.clone()
    };
    generate(&plain).unwrap();
    generate(&with(1, 0.5)).unwrap();
    generate(&with(2, 1.0)).unwrap();
    generate(&with(3, 1.0)).unwrap();
    let bytes = |i: usize, name: &str| std::fs::read(dirs[i].path().join(name)).unwrap();
    assert_eq!(bytes(2, "annotations.json"), bytes(3, "annotations.json"));
    let heaped = DatasetDir::open(dirs[2].path()).unwrap();
    let cat_ids: BTreeSet<u64> = heaped.coco.categories.iter().map(|c| c.id).collect();
    assert_exact_disjoint_masks(&heaped, &cat_ids);
    let image = |i: usize, k: usize| bytes(i, &format!("images/test_{k:06}.png"));
    let same = (0..plain.scenes)
        .filter(|&k| image(0, k) == image(1, k))
        .count();
    assert!(
        (3..=9).contains(&same),
        "{same} of 12 scenes unchanged at heap fraction 0.5"
    );
    let (before, after) = (
        share_hidden(dirs[0].path(), 0.8),
        share_hidden(dirs[2].path(), 0.8),
    );
    assert!(
        after > before + 0.1,
        "instances under 80 % visible: {after:.2} heaped, {before:.2} spread"
    );
}

#[test]
fn bad_config_is_an_error_not_a_panic() {
    let tmp = tempfile::tempdir().unwrap();
    for cfg in [
        SynthConfig {
            skus: 0,
            ..small(tmp.path(), Split::Train, 0)
        },
        SynthConfig {
            width: 8,
            ..small(tmp.path(), Split::Train, 0)
        },
        SynthConfig {
            hard_fraction: 1.5,
            ..small(tmp.path(), Split::Train, 0)
        },
        SynthConfig {
            camouflage_fraction: -0.1,
            ..small(tmp.path(), Split::Train, 0)
        },
        SynthConfig {
            heap_fraction: 1.5,
            ..small(tmp.path(), Split::Train, 0)
        },
        SynthConfig {
            photos_dir: Some(tmp.path().join("missing")),
            ..small(tmp.path(), Split::Train, 0)
        },
    ] {
        assert!(generate(&cfg).is_err());
    }
}

#[test]
fn photos_feed_the_artwork() {
    let (photos, a, b) = (
        tempfile::tempdir().unwrap(),
        tempfile::tempdir().unwrap(),
        tempfile::tempdir().unwrap(),
    );
    for i in 0..8u32 {
        let img = image::RgbImage::from_fn(200, 150, |x, y| {
            image::Rgb([(x * 3 + i * 20) as u8, (y * 2) as u8, (x ^ y) as u8])
        });
        img.save(photos.path().join(format!("photo{i}.png")))
            .unwrap();
    }
    let mut cfg = small(a.path(), Split::Train, 5);
    cfg.scenes = 2;
    generate(&cfg).unwrap();
    let with = SynthConfig {
        out_dir: b.path().to_path_buf(),
        photos_dir: Some(photos.path().to_path_buf()),
        ..cfg.clone()
    };
    let s = generate(&with).unwrap();
    assert_eq!(s.images, 2);
    // Some artwork now comes from the photos, so the renders change.
    let differ = (0..6).any(|k| {
        let f = format!("patches/train-{k:04}/0.png");
        std::fs::read(a.path().join(&f)).unwrap() != std::fs::read(b.path().join(&f)).unwrap()
    });
    assert!(differ, "photos changed no artwork");
}

/// Writes example scenes and patches to /tmp/synth_preview for a human to look at.
#[test]
#[ignore]
fn preview() {
    let out = Path::new("/tmp/synth_preview");
    let cfg = SynthConfig {
        out_dir: out.to_path_buf(),
        scenes: 16,
        skus: 12,
        seed: 11,
        ..SynthConfig::default()
    };
    let s = generate(&cfg).unwrap();
    eprintln!("{s:?}");
    // Contact sheets: 4 scenes at half size per sheet, and all patches of the first SKUs.
    let ds = DatasetDir::open(out).unwrap();
    for (sheet, chunk) in ds.coco.images.chunks(4).enumerate() {
        let mut m = image::RgbImage::new(640, 480);
        for (k, im) in chunk.iter().enumerate() {
            let img = image::open(ds.image_path(im)).unwrap().to_rgb8();
            let small =
                image::imageops::resize(&img, 320, 240, image::imageops::FilterType::Triangle);
            image::imageops::replace(&mut m, &small, (k % 2) as i64 * 320, (k / 2) as i64 * 240);
        }
        m.save(out.join(format!("sheet_{sheet}.png"))).unwrap();
    }
    let mut m = image::RgbImage::new(5 * 164, 12 * 164);
    for (r, c) in ds.coco.categories.iter().enumerate() {
        for (k, p) in ds.patch_paths(&c.name).unwrap().iter().enumerate() {
            let img = image::open(p).unwrap().to_rgb8();
            image::imageops::replace(&mut m, &img, k as i64 * 164, r as i64 * 164);
        }
    }
    m.save(out.join("patches_sheet.png")).unwrap();
}
