//! Training: matcher against brute force, data targets, one step reaching every trainable variable,
//! overfitting one sample, training the mask refinement head alone, fine-tuning from an earlier run's weights, checkpoint + resume continuing exactly, f16 export. Uses a tiny synthetic
//! dataset written here (coloured, striped rectangles on a noisy background) and the `tiny` config.

use std::path::Path;

use anyhow::Result;
use candle_core::{DType, Device};
use image::{Rgb, RgbImage};
use rand::rngs::SmallRng;
use rand::{Rng, SeedableRng};

use skupatch::dataset::{CocoAnnotation, CocoCategory, CocoDataset, CocoImage, CocoRle};
use skupatch::model::checkpoint;
use skupatch::model::config::ModelConfig;
use skupatch::rle::Rle;
use skupatch::train::data::{AugmentConfig, Batch, Pair, TrainData};
use skupatch::train::matcher::hungarian;
use skupatch::train::{export, train, vars_without_gradient, TrainConfig, Trainer};

const COLOURS: [[u8; 3]; 3] = [[220, 40, 40], [40, 200, 60], [50, 70, 230]];

fn sku_pixel(sku: usize, x: u32, y: u32) -> Rgb<u8> {
    // Stripes in a SKU-specific direction, so SKUs differ in texture as well as colour.
    let on = match sku {
        0 => (x / 3).is_multiple_of(2),
        1 => (y / 3).is_multiple_of(2),
        _ => ((x + y) / 3).is_multiple_of(2),
    };
    let c = COLOURS[sku];
    if on {
        Rgb(c)
    } else {
        Rgb(c.map(|v| v / 2))
    }
}

/// 5 scenes 96x72 with 1-3 SKU rectangles each (occlusion-correct masks), one crowd region, and
/// 3 patches per SKU.
fn write_dataset(root: &Path) -> Result<()> {
    std::fs::create_dir_all(root.join("images"))?;
    let mut rng = SmallRng::seed_from_u64(11);
    let (w, h) = (96u32, 72u32);
    let mut coco = CocoDataset::default();
    for (i, _) in COLOURS.iter().enumerate() {
        let name = format!("sku-{i}");
        coco.categories.push(CocoCategory {
            id: i as u64 + 1,
            name: name.clone(),
            supercategory: None,
        });
        let dir = root.join("patches").join(&name);
        std::fs::create_dir_all(&dir)?;
        for p in 0..3u32 {
            let (pw, ph) = (30 + 4 * p, 24 + 3 * p);
            let img = RgbImage::from_fn(pw, ph, |x, y| {
                if x < 3 || y < 3 || x >= pw - 3 || y >= ph - 3 {
                    Rgb([128, 128, 128])
                } else {
                    sku_pixel(i, x, y)
                }
            });
            img.save(dir.join(format!("p{p}.png")))?;
        }
    }
    let mut ann_id = 1;
    for s in 0..5u64 {
        let mut img = RgbImage::from_fn(w, h, |_, _| {
            let v = rng.random_range(90..140u8);
            Rgb([v, v, v])
        });
        // Label map: painting order gives occlusion.
        let mut labels = vec![0usize; (w * h) as usize];
        let n = 1 + (s as usize % 3);
        let mut placed = Vec::new();
        for k in 0..n {
            let sku = (s as usize + k) % 3;
            let (rw, rh) = (rng.random_range(18..36u32), rng.random_range(14..30u32));
            let (x0, y0) = (rng.random_range(0..w - rw), rng.random_range(0..h - rh));
            let inst = placed.len() + 1;
            for y in y0..y0 + rh {
                for x in x0..x0 + rw {
                    img.put_pixel(x, y, sku_pixel(sku, x, y));
                    labels[(y * w + x) as usize] = inst;
                }
            }
            placed.push(sku);
        }
        for (k, &sku) in placed.iter().enumerate() {
            let mask: Vec<u8> = labels.iter().map(|&l| u8::from(l == k + 1)).collect();
            let rle = Rle::from_mask(&mask, h, w);
            if rle.area() == 0 {
                continue;
            }
            coco.annotations.push(CocoAnnotation {
                id: ann_id,
                image_id: s,
                category_id: sku as u64 + 1,
                segmentation: CocoRle {
                    size: [h, w],
                    counts: rle.to_compressed(),
                },
                bbox: rle.bbox(),
                area: rle.area() as f32,
                // Scene 4's second object is a crowd region.
                iscrowd: u8::from(s == 4 && k == 1),
                visible_fraction: None,
            });
            ann_id += 1;
        }
        let file_name = format!("scene{s}.png");
        img.save(root.join("images").join(&file_name))?;
        coco.images.push(CocoImage {
            id: s,
            file_name,
            width: w,
            height: h,
            difficulty: None,
        });
    }
    coco.save_json(&root.join("annotations.json"))
}

/// `tiny`, sized so every attention sees at least 2 keys (a softmax over one key gives its query and
/// key projections no gradient): canvas 128x128 (levels 16x16 .. 2x2), patches 96 px pooled to 3x3.
/// Square: candle's conv2d backward pads both axes by the height's remainder, so a stride-2 extra
/// level on a map of unequal parities (e.g. 4x3) fails to back-propagate.
/// Samples of [`test_model`]'s sizes, up to 3 patches, no augmentation, no negatives.
fn sample_config(luma_patches_for_monochrome: bool) -> skupatch::train::data::DataConfig {
    let model = test_model();
    skupatch::train::data::DataConfig {
        canvas: model.canvas,
        patch_size: model.patch_size,
        max_patches: 3,
        negative_fraction: 0.0,
        mask: model.mask,
        augment: AugmentConfig::none(),
        luma_patches_for_monochrome,
    }
}

fn test_model() -> ModelConfig {
    ModelConfig {
        canvas: [128, 128],
        patch_size: 96,
        patch_tokens: 9,
        ..ModelConfig::tiny()
    }
}

fn tiny_config(data: &Path, out: &Path) -> TrainConfig {
    let mut cfg = TrainConfig::new("tiny", data, out);
    cfg.model = Some(test_model());
    cfg.batch_size = 2;
    cfg.max_patches = 2;
    cfg.log_every = 0;
    cfg.warmup_steps = 0;
    cfg.seed = 3;
    cfg
}

/// A batch of one sample: scene 2 (instances of SKUs 2, 0, 1) asked for SKU 2, drawn with `seed`.
fn sku2_batch(data: &TrainData, seed: u64) -> Result<Batch> {
    let pair = Pair {
        image: 2,
        category_id: 3,
    };
    let sample = data.make_sample(pair, &mut SmallRng::seed_from_u64(seed))?;
    Batch::from_samples(vec![sample])
}

/// Brute force over all injective assignments of the smaller side.
fn brute_force(cost: &[f64], rows: usize, cols: usize) -> f64 {
    fn rec(
        cost: &[f64],
        rows: usize,
        cols: usize,
        r: usize,
        used: &mut Vec<bool>,
        acc: f64,
        best: &mut f64,
    ) {
        if r == rows {
            *best = best.min(acc);
            return;
        }
        for c in 0..cols {
            if !used[c] {
                used[c] = true;
                rec(
                    cost,
                    rows,
                    cols,
                    r + 1,
                    used,
                    acc + cost[r * cols + c],
                    best,
                );
                used[c] = false;
            }
        }
    }
    let (t, rr, cc) = if rows <= cols {
        (cost.to_vec(), rows, cols)
    } else {
        let mut t = vec![0.0; cost.len()];
        for r in 0..rows {
            for c in 0..cols {
                t[c * rows + r] = cost[r * cols + c];
            }
        }
        (t, cols, rows)
    };
    let mut best = f64::INFINITY;
    rec(&t, rr, cc, 0, &mut vec![false; cc], 0.0, &mut best);
    best
}

#[test]
fn hungarian_matches_brute_force() -> Result<()> {
    let mut rng = SmallRng::seed_from_u64(5);
    for trial in 0..300 {
        let rows = rng.random_range(1..=6);
        let cols = rng.random_range(1..=6);
        // Some trials with ties (small integers), some with continuous costs, some negative.
        let cost: Vec<f64> = (0..rows * cols)
            .map(|_| {
                if trial % 3 == 0 {
                    rng.random_range(0..4) as f64
                } else {
                    rng.random_range(-5.0..5.0)
                }
            })
            .collect();
        let pairs = hungarian(&cost, rows, cols)?;
        assert_eq!(pairs.len(), rows.min(cols));
        let mut rs: Vec<usize> = pairs.iter().map(|p| p.0).collect();
        let mut cs: Vec<usize> = pairs.iter().map(|p| p.1).collect();
        rs.dedup();
        cs.sort_unstable();
        cs.dedup();
        assert_eq!(
            (rs.len(), cs.len()),
            (pairs.len(), pairs.len()),
            "not one-to-one: {pairs:?}"
        );
        let got: f64 = pairs.iter().map(|&(r, c)| cost[r * cols + c]).sum();
        let want = brute_force(&cost, rows, cols);
        assert!(
            (got - want).abs() < 1e-9,
            "{rows}x{cols}: {got} vs optimum {want}"
        );
    }
    Ok(())
}

#[test]
fn samples_have_letterboxed_targets_negatives_and_crowds() -> Result<()> {
    let dir = tempfile::tempdir()?;
    write_dataset(dir.path())?;
    let trainer_cfg = tiny_config(dir.path(), &dir.path().join("run"));
    let mut dcfg = sample_config(false);
    let data = TrainData::open(dir.path(), dcfg.clone())?;
    let coco = CocoDataset::load_json(&dir.path().join("annotations.json"))?;
    let mut rng = SmallRng::seed_from_u64(1);
    // Scene 0 holds one instance of SKU 1: its target box is the annotation box scaled by the letterbox
    // (96x72 onto 128x128: scale 4/3, top-left, padded below).
    let s = data.make_sample(
        Pair {
            image: 0,
            category_id: 1,
        },
        &mut rng,
    )?;
    let a = coco.annotations.iter().find(|a| a.image_id == 0).unwrap();
    let [x, y, w, h] = a.bbox.map(|v| v * 4.0 / 3.0);
    let want = [
        (x + w / 2.0) / 128.0,
        (y + h / 2.0) / 128.0,
        w / 128.0,
        h / 128.0,
    ];
    assert_eq!(s.target.boxes.len(), 1);
    for i in 0..4 {
        assert!(
            (s.target.boxes[0][i] - want[i]).abs() < 1e-4,
            "{:?} vs {want:?}",
            s.target.boxes[0]
        );
    }
    assert_eq!(s.target.masks[0].len(), test_model().mask.coefficients);
    assert_eq!(s.image.dims(), &[3, 128, 128]);
    let n = s.patches.dim(0)?;
    assert!((1..=3).contains(&n));
    assert_eq!(&s.patches.dims()[1..], &[3, 96, 96]);
    // Scene 4: the crowd instance becomes an ignore region, not a GT box.
    let crowd = coco.annotations.iter().find(|a| a.iscrowd == 1).unwrap();
    let s = data.make_sample(
        Pair {
            image: 4,
            category_id: crowd.category_id,
        },
        &mut rng,
    )?;
    assert_eq!(s.target.ignore.len(), 1);
    // Augmented samples keep the instance count (rectangles stay inside the scene).
    dcfg.augment = AugmentConfig::default();
    dcfg.negative_fraction = 1.0;
    let aug = TrainData::open(dir.path(), dcfg)?;
    for seed in 0..8 {
        let mut rng = SmallRng::seed_from_u64(seed);
        let s = aug.make_sample(
            Pair {
                image: 0,
                category_id: 1,
            },
            &mut rng,
        )?;
        assert_eq!(s.target.boxes.len(), 1);
        assert!(s.target.boxes[0].iter().all(|v| (0.0..=1.0).contains(v)));
        // With negative_fraction 1 every drawn pair is a SKU absent from its scene.
        let p = aug.draw_pair(&mut rng);
        let present = coco
            .annotations
            .iter()
            .any(|a| a.image_id == p.image as u64 && a.category_id == p.category_id);
        assert!(!present, "{p:?} is not a negative");
    }
    // The same step gives the same batch.
    let b1 = data.batch_for_step(trainer_cfg.seed, 7, 2)?;
    let b2 = data.batch_for_step(trainer_cfg.seed, 7, 2)?;
    assert_eq!(b1.targets, b2.targets);
    Ok(())
}

#[test]
fn one_step_reaches_every_trainable_variable() -> Result<()> {
    let dir = tempfile::tempdir()?;
    write_dataset(dir.path())?;
    let mut cfg = tiny_config(dir.path(), &dir.path().join("run"));
    cfg.max_patches = 3;
    let mut trainer = Trainer::new(cfg.clone())?;
    let data = TrainData::open(dir.path(), trainer.data_config())?;
    // Two positives with at least 2 patches each, so the N-to-1 fusion has something to fuse.
    let mut rng = SmallRng::seed_from_u64(9);
    let mut samples = Vec::new();
    for pair in [
        Pair {
            image: 2,
            category_id: 3,
        },
        Pair {
            image: 1,
            category_id: 2,
        },
    ] {
        let s = loop {
            let s = data.make_sample(pair, &mut rng)?;
            if s.patches.dim(0)? >= 2 {
                break s;
            }
        };
        samples.push(s);
    }
    let batch = Batch::from_samples(samples)?;
    // Zero-initialised last head layers give the layers below them no gradient on the very first
    // step; after one update every variable must get one.
    let first = trainer.train_step(&batch)?;
    assert!(
        first.total.is_finite() && first.total > 0.0,
        "loss {}",
        first.total
    );
    let (parts, grads) = trainer.loss_and_grads(&batch)?;
    let total: f32 = parts.total.to_scalar()?;
    assert!(total.is_finite() && total > 0.0, "loss {total}");
    let vars = trainer.trainable_vars();
    // The frozen trunk is not optimised; every other part of the network is.
    assert!(vars.iter().all(|(n, _)| !n.starts_with("backbone.")));
    let mut groups: Vec<&str> = vars
        .iter()
        .map(|(n, _)| n.split('.').next().unwrap_or(""))
        .collect();
    groups.dedup();
    eprintln!(
        "trainable groups: {groups:?}, {} tensors, {} params",
        vars.len(),
        trainer.trainable_params()
    );
    for g in [
        "encoder",
        "decoder",
        "n_to_1",
        "input_proj",
        "similarity",
        "colour",
    ] {
        assert!(
            groups.contains(&g),
            "no trainable {g} variables in {groups:?}"
        );
    }
    assert!(
        vars.iter().any(|(n, _)| n.contains("heads")),
        "no head variables"
    );
    let bad = vars_without_gradient(&vars, &grads)?;
    assert!(
        bad.is_empty(),
        "no (or zero/non-finite) gradient for {bad:?}"
    );
    Ok(())
}

#[test]
fn overfits_one_repeated_sample() -> Result<()> {
    let dir = tempfile::tempdir()?;
    write_dataset(dir.path())?;
    let mut cfg = tiny_config(dir.path(), &dir.path().join("run"));
    cfg.lr = 3e-3;
    cfg.min_lr_factor = 1.0;
    cfg.steps = 30;
    cfg.grad_clip = 1.0;
    cfg.augment = AugmentConfig::none();
    let mut trainer = Trainer::new(cfg)?;
    let data = TrainData::open(dir.path(), trainer.data_config())?;
    let mut rng = SmallRng::seed_from_u64(2);
    // Scene 2 holds three instances (SKUs 2, 0, 1); train on SKU 2's.
    let sample = data.make_sample(
        Pair {
            image: 2,
            category_id: 3,
        },
        &mut rng,
    )?;
    assert!(!sample.target.boxes.is_empty());
    let batch = Batch::from_samples(vec![sample])?;
    let mut recs = Vec::new();
    for _ in 0..30 {
        recs.push(trainer.train_step(&batch)?);
    }
    let losses: Vec<f32> = recs.iter().map(|r| r.total).collect();
    eprintln!("overfit losses: {losses:?}");
    let (first, last) = (recs[0], recs[29]);
    assert!(
        last.total < 0.5 * first.total,
        "loss went from {} to {}",
        first.total,
        last.total
    );
    // Class and box terms fall too (not only the weighted total). The decoder starts from the top-scored
    // proposals, which move while the proposal head learns, so at this learning rate the final layer's
    // GIoU first falls fast and then wanders: the test asks for its best value; the dense proposal loss
    // has no such choice and must fall steadily.
    let gious: Vec<f32> = recs.iter().map(|r| r.giou).collect();
    let best_giou = gious.iter().copied().fold(f32::INFINITY, f32::min);
    assert!(
        last.class < 0.5 * first.class,
        "class {} -> {}",
        first.class,
        last.class
    );
    assert!(
        best_giou < 0.5 * first.giou,
        "giou {} -> at best {best_giou} ({gious:?})",
        first.giou
    );
    assert!(
        last.proposal < 0.7 * first.proposal,
        "proposal loss {} -> {}",
        first.proposal,
        last.proposal
    );
    Ok(())
}

#[test]
fn init_weights_fine_tunes_a_run_without_the_prior_and_refuses_foreign_tensors() -> Result<()> {
    let dir = tempfile::tempdir()?;
    write_dataset(dir.path())?;
    // A run of the network without the similarity prior and colour tokens...
    let mut old = tiny_config(dir.path(), &dir.path().join("old"));
    old.model = Some(ModelConfig {
        similarity_prior: false,
        colour_tokens: false,
        colour_match: false,
        ..test_model()
    });
    let old_trainer = Trainer::new(old)?;
    old_trainer.save()?;
    let weights = dir.path().join("old").join("model.safetensors");
    // ...starts a run of the network with it from the same predictions, hence the same loss.
    let mut new = tiny_config(dir.path(), &dir.path().join("new"));
    new.init_weights = Some(weights.clone());
    let new_trainer = Trainer::new(new.clone())?;
    let data = TrainData::open(dir.path(), new_trainer.data_config())?;
    let batch = sku2_batch(&data, 4)?;
    let a: f32 = old_trainer.loss(&batch)?.total.to_scalar()?;
    let b: f32 = new_trainer.loss(&batch)?.total.to_scalar()?;
    assert!(a.is_finite() && a > 0.0);
    assert_eq!(a, b, "loss of the old run {a}, of the fine-tune start {b}");
    // A file with a tensor the network does not have is refused by name.
    let mut tensors = candle_core::safetensors::load(&weights, &Device::Cpu)?;
    tensors.insert(
        "decoder.not_a_layer".into(),
        candle_core::Tensor::zeros(3, DType::F32, &Device::Cpu)?,
    );
    let foreign = dir.path().join("foreign.safetensors");
    candle_core::safetensors::save(&tensors, &foreign)?;
    new.init_weights = Some(foreign);
    let err = Trainer::new(new).err().expect("foreign tensor accepted");
    assert!(
        format!("{err:#}").contains("decoder.not_a_layer"),
        "unexpected error: {err:#}"
    );
    Ok(())
}

#[test]
fn checkpoint_resume_continues_exactly_and_exports_f16() -> Result<()> {
    let dir = tempfile::tempdir()?;
    write_dataset(dir.path())?;
    // Both runs start from one step-0 checkpoint (candle's CPU init is not seedable). Constant lr,
    // so stopping at step 2 leaves the schedule of the remaining steps unchanged.
    let mut cfg = tiny_config(dir.path(), &dir.path().join("full"));
    cfg.min_lr_factor = 1.0;
    cfg.resume = true;
    cfg.checkpoint_every = 0;
    Trainer::new(cfg.clone())?.save()?;
    let part_dir = dir.path().join("part");
    std::fs::create_dir_all(&part_dir)?;
    for f in [
        "config.json",
        "model.safetensors",
        "optimizer.safetensors",
        "train_state.json",
    ] {
        std::fs::copy(dir.path().join("full").join(f), part_dir.join(f))?;
    }
    // Reference: 4 steps in one go.
    cfg.steps = 4;
    let a = train(&cfg)?;
    assert_eq!((a.start_step, a.final_step, a.steps_run), (0, 4, 4));
    // Same run stopped after 2 steps, then resumed to 4.
    let mut part = cfg.clone();
    part.out_dir = part_dir.clone();
    part.steps = 2;
    train(&part)?;
    let state: serde_json::Value =
        serde_json::from_slice(&std::fs::read(part_dir.join("train_state.json"))?)?;
    assert_eq!(state["step"], 2);
    part.steps = 4;
    let b = train(&part)?;
    assert_eq!((b.start_step, b.final_step, b.steps_run), (2, 4, 2));
    assert_eq!(b.history.len(), 4);
    for (x, y) in a.history.iter().zip(&b.history) {
        assert!(
            (x.total - y.total).abs() <= 1e-4 * x.total.abs().max(1.0),
            "step {}: {} uninterrupted vs {} resumed",
            x.step,
            x.total,
            y.total
        );
    }
    // Resuming a finished run does nothing.
    assert_eq!(train(&part)?.steps_run, 0);
    // Export to f16: loadable, about half the bytes.
    let dest = dir.path().join("ship");
    let id = export(&[part_dir.as_path()], &dest, DType::F16)?;
    let loaded = checkpoint::load(&dest, &Device::Cpu)?;
    assert_eq!(loaded.model_id, id);
    let t = candle_core::safetensors::load(dest.join("model.safetensors"), &Device::Cpu)?;
    assert!(t.values().all(|t| t.dtype() == DType::F16));
    // Averaging a run with itself gives the run's weights back.
    let twice = dir.path().join("twice");
    export(
        &[part_dir.as_path(), part_dir.as_path()],
        &twice,
        DType::F16,
    )?;
    let t2 = candle_core::safetensors::load(twice.join("model.safetensors"), &Device::Cpu)?;
    assert_eq!(t.len(), t2.len());
    for (name, a) in &t {
        let (a, b) = (a.to_dtype(DType::F32)?, t2[name].to_dtype(DType::F32)?);
        let diff: f32 = (a - b)?.abs()?.max_all()?.to_scalar()?;
        assert_eq!(diff, 0.0, "{name}");
    }
    let s32 = std::fs::metadata(part_dir.join("model.safetensors"))?.len();
    let s16 = std::fs::metadata(dest.join("model.safetensors"))?.len();
    assert!(s16 * 10 < s32 * 6, "f16 {s16} vs f32 {s32} bytes");
    Ok(())
}

#[test]
fn train_only_mask_refine_moves_the_head_and_nothing_else() -> Result<()> {
    use skupatch::model::mask_refine::MaskRefineConfig;
    let dir = tempfile::tempdir()?;
    write_dataset(dir.path())?;
    let base = Trainer::new(tiny_config(dir.path(), &dir.path().join("base")))?;
    base.save()?;
    let data = TrainData::open(dir.path(), base.data_config())?;
    let batch = sku2_batch(&data, 4)?;
    let mut cfg = tiny_config(dir.path(), &dir.path().join("refine"));
    cfg.model = Some(ModelConfig {
        mask_refine: Some(MaskRefineConfig {
            grid: 8,
            channels: 8,
            expand: 1.2,
            palette: true,
            others: true,
            context: 1,
            context_pool: true,
        }),
        ..test_model()
    });
    cfg.init_weights = Some(dir.path().join("base").join("model.safetensors"));
    cfg.train_only = Some("mask_refine".into());
    // An untrained network's boxes need not touch the item: every refined query gets its target
    // here (the item's mask on its region, empty where they miss).
    cfg.loss.refine_min_iou = 0.0;
    cfg.lr = 1e-2;
    cfg.augment = AugmentConfig::none();
    let mut trainer = Trainer::new(cfg.clone())?;
    let vars = trainer.trainable_vars();
    assert!(!vars.is_empty());
    assert!(
        vars.iter().all(|(n, _)| n.starts_with("mask_refine.")),
        "{vars:?}"
    );
    let snapshot = |t: &Trainer| -> Result<Vec<(String, Vec<f32>)>> {
        let data = t.varmap().data().lock().unwrap();
        let mut v: Vec<_> = data
            .iter()
            .map(|(n, var)| Ok((n.clone(), var.as_tensor().flatten_all()?.to_vec1::<f32>()?)))
            .collect::<Result<_>>()?;
        v.sort_by(|a, b| a.0.cmp(&b.0));
        Ok(v)
    };
    let before = snapshot(&trainer)?;
    let first = trainer.train_step(&batch)?;
    let mut last = first;
    for _ in 0..5 {
        last = trainer.train_step(&batch)?;
    }
    eprintln!("refine loss {} -> {}", first.mask_refine, last.mask_refine);
    assert!(
        first.mask_refine > 0.0,
        "no refined query lay on the instance"
    );
    // The reported total is the head's loss alone; the rest of the network's losses are still logged.
    assert_eq!(first.total, first.mask_refine);
    assert!(first.class > 0.0);
    assert!(
        last.mask_refine < first.mask_refine,
        "{} -> {}",
        first.mask_refine,
        last.mask_refine
    );
    let after = snapshot(&trainer)?;
    for ((name, a), (_, b)) in before.iter().zip(&after) {
        if name.starts_with("mask_refine.") {
            continue;
        }
        assert_eq!(a, b, "{name} moved");
    }
    assert!(before
        .iter()
        .zip(&after)
        .any(|((n, a), (_, b))| n.starts_with("mask_refine.") && a != b));
    // Without the head, or naming another part, the run is refused with a reason.
    let mut no_head = cfg.clone();
    no_head.model = Some(test_model());
    let err = Trainer::new(no_head)
        .err()
        .expect("train_only without the head");
    assert!(format!("{err:#}").contains("no refinement head"), "{err:#}");
    let mut other = cfg;
    other.train_only = Some("decoder".into());
    let err = Trainer::new(other).err().expect("train_only decoder");
    assert!(
        format!("{err:#}").contains("only \"mask_refine\""),
        "{err:#}"
    );
    Ok(())
}

/// A split batch's loss and gradients are the sample-weighted mean of its halves': with the same sample
/// twice, exactly the whole batch's in one pass.
#[test]
fn a_split_batch_averages_its_halves() -> Result<()> {
    let dir = tempfile::tempdir()?;
    write_dataset(dir.path())?;
    let mut whole = tiny_config(dir.path(), &dir.path().join("whole"));
    whole.split_batch = false;
    let one_pass = Trainer::new(whole)?;
    one_pass.save()?;
    let mut split = tiny_config(dir.path(), &dir.path().join("split"));
    split.init_weights = Some(dir.path().join("whole").join("model.safetensors"));
    let halves = Trainer::new(split)?;
    let data = TrainData::open(dir.path(), one_pass.data_config())?;
    let sample = sku2_batch(&data, 5)?;
    let twice = Batch {
        images: candle_core::Tensor::cat(&[&sample.images, &sample.images], 0)?,
        patches: [sample.patches.clone(), sample.patches.clone()].concat(),
        targets: [sample.targets.clone(), sample.targets.clone()].concat(),
    };
    let (pa, ga) = one_pass.loss_and_grads(&twice)?;
    let (pb, gb) = halves.loss_and_grads(&twice)?;
    let (la, lb): (f32, f32) = (pa.total.to_scalar()?, pb.total.to_scalar()?);
    assert!((la - lb).abs() <= 1e-4 * la.abs().max(1.0), "{la} vs {lb}");
    let vars_b: std::collections::HashMap<String, candle_core::Var> =
        halves.trainable_vars().into_iter().collect();
    let mut compared = 0;
    for (name, va) in one_pass.trainable_vars() {
        let Some(vb) = vars_b.get(&name) else {
            panic!("{name} is trained in one pass only");
        };
        let (Some(x), Some(y)) = (ga.get(va.as_tensor()), gb.get(vb.as_tensor())) else {
            continue;
        };
        let scale = x.abs()?.max_all()?.to_scalar::<f32>()?;
        let d = (x - y)?.abs()?.max_all()?.to_scalar::<f32>()?;
        // Gradients that are zero in exact arithmetic (an attention key's bias: softmax ignores a
        // shift) come out as f32 rounding noise of a few 1e-6, in either summation order.
        assert!(d <= 1e-3 * scale + 1e-5, "{name}: {d} of {scale}");
        compared += 1;
    }
    assert!(compared > 10, "{compared} gradients compared");
    Ok(())
}

/// With `luma_patches_for_monochrome`, a monochrome scene's patches are grey, as the service shows
/// them; a colour scene's stay in colour, and without the option nothing changes.
#[test]
fn monochrome_scenes_get_grey_patches_when_asked() -> Result<()> {
    let dir = tempfile::tempdir()?;
    write_dataset(dir.path())?;
    let coco = CocoDataset::load_json(&dir.path().join("annotations.json"))?;
    let scene0 = dir.path().join("images").join(&coco.images[0].file_name);
    let grey = skupatch::inference::monochrome::luma(&image::open(&scene0)?.to_rgb8());
    grey.save(&scene0)?;
    let category_id = coco
        .annotations
        .iter()
        .find(|a| a.image_id == coco.images[0].id)
        .unwrap()
        .category_id;

    // Largest difference between colour channels over a sample's patches.
    let spread = |on: bool, image: usize| -> Result<f32> {
        let data = TrainData::open(dir.path(), sample_config(on))?;
        let s = data.make_sample(Pair { image, category_id }, &mut SmallRng::seed_from_u64(3))?;
        let p = s.patches;
        let r = p.narrow(1, 0, 1)?;
        let g = p.narrow(1, 1, 1)?;
        let b = p.narrow(1, 2, 1)?;
        let d = ((&r - &g)?.abs()? + (&g - &b)?.abs()?)?;
        Ok(d.max_all()?.to_scalar::<f32>()?)
    };
    assert_eq!(spread(true, 0)?, 0.0);
    assert!(spread(false, 0)? > 10.0);
    let colour_scene = coco
        .images
        .iter()
        .position(|im| {
            im.id != coco.images[0].id
                && coco
                    .annotations
                    .iter()
                    .any(|a| a.image_id == im.id && a.category_id == category_id)
        })
        .expect("another scene of the SKU");
    assert!(spread(true, colour_scene)? > 10.0);
    Ok(())
}
