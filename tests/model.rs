//! The SKU-Patch network: shapes, batching exactness (the mask refinement head included), checkpoint and
//! embedding round trips, bilinear
//! sampling against a naive loop (values and gradients), N-to-1, and the CPU preset's inference path.

use candle_core::{DType, Device, Module, Result, Tensor, Var};
use candle_nn::{VarBuilder, VarMap};
use skupatch::inference::config::InferenceConfig;
use skupatch::inference::scoring;
use skupatch::local_features::Keypoints;
use skupatch::model::backbone::Backbone;
use skupatch::model::checkpoint;
use skupatch::model::colour_match::ColourMatch;
use skupatch::model::config::ModelConfig;
use skupatch::model::forward_options::{ForwardOptions, ScoreRule};
use skupatch::model::net::{PatchEmbedding, Predictions, SkuPatchNet};
use skupatch::model::sampling::{bilinear_sample, bilinear_sample_shared, resize_bilinear};

/// What the `tiny` preset runs with: two-stage selection at IoU 0.5, ten refined queries.
fn opts() -> ForwardOptions {
    InferenceConfig::for_model(&ModelConfig::tiny()).forward_options()
}

/// Scores at an operating point with this rule and colour re-scoring.
fn scores_of(
    pred: &Predictions,
    score: ScoreRule,
    colour_rescore: Option<scoring::ColourRescoreConfig>,
) -> Vec<Vec<f32>> {
    let rows = ColourMatch::palette_rows(ModelConfig::tiny().patch_size as usize);
    scoring::scores(pred, score, colour_rescore.as_ref(), rows).unwrap()
}

/// A small trunk for fast tests: average pooling to strides 8/16/32 and a 1x1 conv per level.
struct StandIn {
    convs: Vec<candle_nn::Conv2d>,
}

impl StandIn {
    fn new(vb: VarBuilder) -> Result<Self> {
        let convs = [8usize, 12, 16]
            .iter()
            .enumerate()
            .map(|(i, &c)| candle_nn::conv2d(3, c, 1, Default::default(), vb.pp(i)))
            .collect::<Result<_>>()?;
        Ok(Self { convs })
    }
}

impl Backbone for StandIn {
    fn forward(&self, x: &Tensor) -> Result<Vec<Tensor>> {
        [8usize, 16, 32]
            .iter()
            .zip(&self.convs)
            .map(|(&s, conv)| conv.forward(&x.avg_pool2d(s)?)?.relu())
            .collect()
    }
    fn out_channels(&self) -> Vec<usize> {
        vec![8, 12, 16]
    }
    fn strides(&self) -> Vec<usize> {
        vec![8, 16, 32]
    }
    fn normalize(&self, rgb: &Tensor) -> Result<Tensor> {
        (rgb - 127.0)? / 128.0
    }
}

fn tiny_net(vm: &VarMap, cfg: &ModelConfig) -> SkuPatchNet {
    let vb = VarBuilder::from_varmap(vm, DType::F32, &Device::Cpu);
    let backbone = StandIn::new(vb.pp("backbone")).unwrap();
    SkuPatchNet::with_backbone(cfg, Box::new(backbone), vb).unwrap()
}

fn rand_images(n: usize, h: usize, w: usize, seed: f64) -> Tensor {
    // Deterministic "images": smooth patterns plus noise, in 0..255.
    let noise = Tensor::rand(0f32, 255f32, (n, 3, h, w), &Device::Cpu).unwrap();
    noise
        .affine(0.5, seed)
        .unwrap()
        .clamp(0f32, 255f32)
        .unwrap()
}

fn max_abs_diff(a: &Tensor, b: &Tensor) -> f32 {
    max_abs(&(a - b).unwrap())
}

#[test]
fn output_shapes_tiny() {
    let cfg = ModelConfig::tiny();
    let vm = VarMap::new();
    let net = tiny_net(&vm, &cfg);
    let p = cfg.patch_size as usize;
    let emb = net.embed_patches(&rand_images(3, p, p, 10.0)).unwrap();
    assert_eq!(emb.levels.len(), cfg.num_levels);
    for l in &emb.levels {
        let (t, d) = l.dims2().unwrap();
        assert!(t >= 1 && t <= cfg.patch_tokens, "{t} tokens");
        assert_eq!(d, cfg.d_model);
    }
    let [w, h] = cfg.canvas;
    let out = net
        .forward(
            &rand_images(2, h as usize, w as usize, 0.0),
            &[&emb, &emb],
            &opts(),
        )
        .unwrap();
    let k = cfg.num_queries;
    assert_eq!(out.logits.dims(), &[2, k]);
    assert_eq!(out.boxes.dims(), &[2, k, 4]);
    assert_eq!(out.masks.dims(), &[2, k, cfg.mask.coefficients]);
    assert_eq!(out.aux.len(), cfg.decoder_layers - 1);
    let b: Vec<f32> = out.boxes.flatten_all().unwrap().to_vec1().unwrap();
    assert!(b.iter().all(|v| (0.0..=1.0).contains(v)), "boxes in [0, 1]");
    // Class prior: sigmoid(logit) starts near 0.01.
    let mean_logit = out.logits.mean_all().unwrap().to_scalar::<f32>().unwrap();
    assert!((mean_logit + 4.6).abs() < 1.0, "mean logit {mean_logit}");
}

#[test]
fn batched_forward_equals_per_item_across_trunk_calls() {
    // At 384 x 384 the trunk takes one scene per call: a batch of two scenes is two trunk calls whose
    // levels are concatenated.
    let mut cfg = ModelConfig::tiny();
    cfg.canvas = [384, 384];
    let vm = VarMap::new();
    let net = tiny_net(&vm, &cfg);
    let p = cfg.patch_size as usize;
    let e = net.embed_patches(&rand_images(2, p, p, 30.0)).unwrap();
    let images = Tensor::cat(
        &[
            &rand_images(1, 384, 384, 20.0),
            &rand_images(1, 384, 384, 90.0),
        ],
        0,
    )
    .unwrap();
    let batched = net.forward(&images, &[&e, &e], &opts()).unwrap();
    let mut worst = 0f32;
    for i in 0..2 {
        let single = net
            .forward(&images.narrow(0, i, 1).unwrap(), &[&e], &opts())
            .unwrap();
        for (a, b) in [
            (&batched.boxes, &single.boxes),
            (&batched.masks, &single.masks),
        ] {
            worst = worst.max(max_abs_diff(&a.narrow(0, i, 1).unwrap(), b) / max_abs(b).max(1.0));
        }
    }
    assert!(worst <= 1e-4, "batched vs single differ by {worst}");
    // The two scenes differ, so their predictions must too (the chunks were not mixed up).
    let m = &batched.masks;
    assert!(max_abs_diff(&m.get(0).unwrap(), &m.get(1).unwrap()) > 1e-6);
}

#[test]
fn batched_forward_equals_per_item() {
    let cfg = ModelConfig::tiny();
    let vm = VarMap::new();
    let net = tiny_net(&vm, &cfg);
    let p = cfg.patch_size as usize;
    let e1 = net.embed_patches(&rand_images(1, p, p, 0.0)).unwrap();
    let e2 = net.embed_patches(&rand_images(2, p, p, 60.0)).unwrap();
    let [w, h] = cfg.canvas;
    let scene = rand_images(1, h as usize, w as usize, 20.0);
    let other = rand_images(1, h as usize, w as usize, 90.0);
    // Items 0 and 1 share a scene with different SKUs, item 2 is another scene.
    let images = Tensor::cat(&[&scene, &scene, &other], 0).unwrap();
    let embs = [&e1, &e2, &e1];
    let batched = net.forward(&images, &embs, &opts()).unwrap();
    let mut worst = 0f32;
    for (i, emb) in embs.iter().enumerate() {
        let single = net
            .forward(&images.narrow(0, i, 1).unwrap(), &[*emb], &opts())
            .unwrap();
        for (a, b) in [
            (&batched.logits, &single.logits),
            (&batched.boxes, &single.boxes),
            (&batched.masks, &single.masks),
            (&batched.aux[0].boxes, &single.aux[0].boxes),
        ] {
            // Relative to the largest value: mask coefficients are scaled up to the mask resolution.
            worst = worst.max(max_abs_diff(&a.narrow(0, i, 1).unwrap(), b) / max_abs(b).max(1.0));
        }
    }
    println!("batched vs single max abs diff {worst:e}");
    assert!(worst <= 1e-4, "batched vs single differ by {worst}");
    // Different SKUs on one scene give different answers (the patch matters). Logits start constant
    // (zero-initialised last class layer), masks do not.
    let m0 = batched.masks.get(0).unwrap();
    assert!(max_abs_diff(&m0, &batched.masks.get(1).unwrap()) > 1e-6);
}

#[test]
fn embedding_bytes_round_trip_and_garbage() {
    let cfg = ModelConfig::tiny();
    let vm = VarMap::new();
    let net = tiny_net(&vm, &cfg);
    let p = cfg.patch_size as usize;
    let mut emb = net.embed_patches(&rand_images(2, p, p, 5.0)).unwrap();
    emb.local = vec![
        Keypoints {
            xy: vec![[1.0, 2.0], [3.5, 4.25]],
            descriptors: vec![[7u8; 128], [9u8; 128]],
        },
        Keypoints::default(),
    ];
    let bytes = emb.to_bytes();
    let back = PatchEmbedding::from_bytes(&bytes, &Device::Cpu).unwrap();
    assert_eq!(back.local.len(), 2);
    assert_eq!(back.local[0].xy, emb.local[0].xy);
    assert_eq!(back.local[0].descriptors, emb.local[0].descriptors);
    assert!(back.local[1].is_empty());
    assert_eq!(back.levels.len(), emb.levels.len());
    for (a, b) in emb.levels.iter().zip(&back.levels) {
        assert_eq!(a.dims(), b.dims());
        let a: Vec<u32> = a
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap()
            .iter()
            .map(|v| v.to_bits())
            .collect();
        let b: Vec<u32> = b
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap()
            .iter()
            .map(|v| v.to_bits())
            .collect();
        assert_eq!(a, b, "bit-exact");
    }
    let (pa, pb) = (
        emb.palette.as_ref().unwrap(),
        back.palette.as_ref().unwrap(),
    );
    assert_eq!(pa.dims(), pb.dims());
    assert_eq!(max_abs_diff(pa, pb), 0.0, "palette");
    assert_eq!(back.to_bytes(), bytes);
    let dev = Device::Cpu;
    // Version-2 bytes (before local features) still load, without them.
    let local_bytes = 4 + (4 + 2 * 8 + 2 * 128) + 4;
    let before_local = bytes.len() - local_bytes;
    let mut v2 = bytes[..before_local].to_vec();
    v2[4..8].copy_from_slice(&2u32.to_le_bytes());
    let old = PatchEmbedding::from_bytes(&v2, &dev).unwrap();
    assert!(old.local.is_empty() && old.palette.is_some());
    // A keypoint count past the cap is refused before allocating.
    let mut many = bytes[..before_local].to_vec();
    many.extend_from_slice(&1u32.to_le_bytes());
    many.extend_from_slice(&u32::MAX.to_le_bytes());
    assert!(
        PatchEmbedding::from_bytes(&many, &dev).is_err(),
        "absurd keypoints"
    );
    // Version-1 bytes (before palettes) still load, without a palette.
    let rows = pa.dim(0).unwrap();
    let mut v1 = bytes[..before_local - 4 - rows * 12].to_vec();
    v1[4..8].copy_from_slice(&1u32.to_le_bytes());
    let old = PatchEmbedding::from_bytes(&v1, &dev).unwrap();
    assert!(old.palette.is_none() && old.levels.len() == emb.levels.len());
    // A palette row count past the cap is refused before allocating.
    let mut big = bytes[..before_local - 4 - rows * 12].to_vec();
    big.extend_from_slice(&u32::MAX.to_le_bytes());
    assert!(
        PatchEmbedding::from_bytes(&big, &dev).is_err(),
        "absurd palette"
    );
    assert!(PatchEmbedding::from_bytes(&[], &dev).is_err());
    assert!(PatchEmbedding::from_bytes(b"hello world, not an embedding", &dev).is_err());
    assert!(
        PatchEmbedding::from_bytes(&bytes[..bytes.len() - 1], &dev).is_err(),
        "truncated"
    );
    let mut extra = bytes.clone();
    extra.push(0);
    assert!(
        PatchEmbedding::from_bytes(&extra, &dev).is_err(),
        "trailing byte"
    );
    let mut version = bytes.clone();
    version[4] = 99;
    assert!(
        PatchEmbedding::from_bytes(&version, &dev).is_err(),
        "unknown version"
    );
    let mut huge = bytes[..12].to_vec();
    huge.extend_from_slice(&u32::MAX.to_le_bytes());
    huge.extend_from_slice(&u32::MAX.to_le_bytes());
    assert!(
        PatchEmbedding::from_bytes(&huge, &dev).is_err(),
        "absurd shape"
    );
    let mut nan = bytes.clone();
    let first_value = 12 + 8;
    nan[first_value..first_value + 4].copy_from_slice(&f32::NAN.to_le_bytes());
    assert!(PatchEmbedding::from_bytes(&nan, &dev).is_err(), "NaN");
}

#[test]
fn n_to_1_with_one_patch_is_the_first_patch() {
    let cfg = ModelConfig::tiny();
    let vm = VarMap::new();
    let net = tiny_net(&vm, &cfg);
    let p = cfg.patch_size as usize;
    let patches = rand_images(3, p, p, 30.0);
    let each = net.embed_each(&patches).unwrap();
    assert_eq!(each.len(), 3);
    let one = net.fuse(&each[..1]).unwrap();
    for (a, b) in one.levels.iter().zip(&each[0].levels) {
        assert_eq!(max_abs_diff(a, b), 0.0);
    }
    let three = net.fuse(&each).unwrap();
    let moved: f32 = three
        .levels
        .iter()
        .zip(&each[0].levels)
        .map(|(a, b)| max_abs_diff(a, b))
        .fold(0.0, f32::max);
    assert!(moved > 1e-4, "other patches change the fused tokens");
    // embed_patches is embed_each + fuse, levels and palette.
    let direct = net.embed_patches(&patches).unwrap();
    assert_eq!(direct.levels.len(), three.levels.len());
    for (a, b) in direct.levels.iter().zip(&three.levels) {
        assert_eq!(a.dims(), b.dims());
        assert_eq!(max_abs_diff(a, b), 0.0);
    }
    assert_eq!(direct.palette.is_some(), cfg.colour_match);
    if let (Some(a), Some(b)) = (&direct.palette, &three.palette) {
        assert_eq!(a.dims(), b.dims());
        assert_eq!(max_abs_diff(a, b), 0.0);
    }
    assert_eq!(direct.palette.is_some(), three.palette.is_some());
}

/// Naive per-point bilinear sampling (grid_sample, zeros padding, align_corners=False).
fn naive_sample(value: &[f64], h: usize, w: usize, c: usize, px: f64, py: f64) -> Vec<f64> {
    let x = px * w as f64 - 0.5;
    let y = py * h as f64 - 0.5;
    let (x0, y0) = (x.floor(), y.floor());
    let mut out = vec![0.0; c];
    for (dx, dy) in [(0.0, 0.0), (1.0, 0.0), (0.0, 1.0), (1.0, 1.0)] {
        let (cx, cy) = (x0 + dx, y0 + dy);
        let wt = (1.0 - (x - cx).abs()) * (1.0 - (y - cy).abs());
        if cx < 0.0 || cy < 0.0 || cx > (w - 1) as f64 || cy > (h - 1) as f64 {
            continue;
        }
        let idx = (cy as usize * w + cx as usize) * c;
        for k in 0..c {
            out[k] += wt * value[idx + k];
        }
    }
    out
}

#[test]
fn bilinear_sample_matches_naive_loop() {
    let dev = Device::Cpu;
    let (b, h, w, c, q) = (2, 5, 7, 3, 40);
    let value = Tensor::randn(0f32, 1f32, (b, h * w, c), &dev).unwrap();
    // Points include some outside the map, to check zero padding.
    let points = Tensor::rand(-0.2f32, 1.2f32, (b, q, 2), &dev).unwrap();
    let got = bilinear_sample(&value, h, w, &points).unwrap();
    assert_eq!(got.dims(), &[b, q, c]);
    let v: Vec<Vec<Vec<f32>>> = value.to_vec3().unwrap();
    let p: Vec<Vec<Vec<f32>>> = points.to_vec3().unwrap();
    let g: Vec<Vec<Vec<f32>>> = got.to_vec3().unwrap();
    let mut worst = 0f64;
    for bi in 0..b {
        let flat: Vec<f64> = v[bi].iter().flatten().map(|&x| x as f64).collect();
        for qi in 0..q {
            let want = naive_sample(&flat, h, w, c, p[bi][qi][0] as f64, p[bi][qi][1] as f64);
            for k in 0..c {
                worst = worst.max((want[k] - g[bi][qi][k] as f64).abs());
            }
        }
    }
    println!("bilinear_sample vs loop max abs diff {worst:e}");
    assert!(worst <= 1e-5, "max abs diff {worst}");
    // [B, C, H, W] input gives the same.
    let nchw = value
        .transpose(1, 2)
        .unwrap()
        .reshape((b, c, h, w))
        .unwrap();
    assert!(max_abs_diff(&bilinear_sample(&nchw, h, w, &points).unwrap(), &got) <= 1e-6);
    // Plain tensors take the no-gradient loop; a variable takes the differentiable ops: both agree,
    // in both layouts.
    let var = Var::from_tensor(&value).unwrap();
    let graph = bilinear_sample(var.as_tensor(), h, w, &points).unwrap();
    assert!(max_abs_diff(&graph, &got) <= 1e-6);
    let var = Var::from_tensor(&nchw).unwrap();
    let graph = bilinear_sample(var.as_tensor(), h, w, &points).unwrap();
    assert!(max_abs_diff(&graph, &got) <= 1e-6);
    // Shared maps: item i reads map map_of[i], as if each item had its own copy; both paths.
    let map_of = [1usize, 1, 0];
    let pts3 = Tensor::rand(-0.2f32, 1.2f32, (3, q, 2), &dev).unwrap();
    let idx = Tensor::from_vec(vec![1u32, 1, 0], 3, &dev).unwrap();
    let want =
        bilinear_sample(&var.as_tensor().index_select(&idx, 0).unwrap(), h, w, &pts3).unwrap();
    for v in [&nchw, var.as_tensor()] {
        let shared = bilinear_sample_shared(v, h, w, &pts3, &map_of).unwrap();
        assert!(max_abs_diff(&shared, &want) <= 1e-6);
    }
    assert!(bilinear_sample_shared(&nchw, h, w, &pts3, &[0, 2, 0]).is_err());
}

#[test]
fn bilinear_sample_gradient_wrt_points() {
    let dev = Device::Cpu;
    let (b, h, w, c, q) = (1, 4, 6, 2, 12);
    let value = Tensor::randn(0f64, 1f64, (b, h * w, c), &dev).unwrap();
    let weights = Tensor::randn(0f64, 1f64, (b, q, c), &dev).unwrap();
    // Keep points away from pixel-centre lines, where bilinear interpolation has kinks.
    let mut pts = Vec::new();
    for i in 0..q {
        let fx = ((i * 7 % 11) as f64 + 0.3) / 11.0;
        let fy = ((i * 5 % 9) as f64 + 0.4) / 9.0;
        pts.push(((fx * w as f64).floor() + 0.5 + 0.37) / w as f64);
        pts.push(((fy * h as f64).floor() + 0.5 + 0.61) / h as f64);
    }
    let points = Var::from_vec(pts.clone(), (b, q, 2), &dev).unwrap();
    let loss = |p: &Tensor| -> Tensor {
        (bilinear_sample(&value, h, w, p).unwrap() * &weights)
            .unwrap()
            .sum_all()
            .unwrap()
    };
    let grads = loss(points.as_tensor()).backward().unwrap();
    let g: Vec<f64> = grads
        .get(points.as_tensor())
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap();
    let eps = 1e-6;
    let mut worst = 0f64;
    for i in 0..pts.len() {
        let mut plus = pts.clone();
        plus[i] += eps;
        let mut minus = pts.clone();
        minus[i] -= eps;
        let lp = loss(&Tensor::from_vec(plus, (b, q, 2), &dev).unwrap())
            .to_scalar::<f64>()
            .unwrap();
        let lm = loss(&Tensor::from_vec(minus, (b, q, 2), &dev).unwrap())
            .to_scalar::<f64>()
            .unwrap();
        worst = worst.max(((lp - lm) / (2.0 * eps) - g[i]).abs());
    }
    assert!(
        g.iter().any(|v| v.abs() > 1e-3),
        "gradient is not trivially zero"
    );
    println!("points gradient vs finite differences max abs diff {worst:e}");
    assert!(worst < 1e-5, "max abs diff {worst}");
    // Values get gradients too.
    let vvar = Var::from_tensor(&value).unwrap();
    let grads = (bilinear_sample(vvar.as_tensor(), h, w, points.as_tensor()).unwrap() * &weights)
        .unwrap()
        .sum_all()
        .unwrap()
        .backward()
        .unwrap();
    assert!(grads.get(vvar.as_tensor()).is_some());
}

#[test]
fn resize_bilinear_matches_candle_upsample() {
    let dev = Device::Cpu;
    let x = Tensor::randn(0f32, 1f32, (2, 3, 5, 7), &dev).unwrap();
    for (oh, ow) in [(10, 14), (9, 13), (5, 7), (3, 4)] {
        let ours = resize_bilinear(&x, oh, ow).unwrap();
        let theirs = x.upsample_bilinear2d(oh, ow, false).unwrap();
        let diff = max_abs_diff(&ours, &theirs);
        assert!(diff <= 1e-5, "{oh}x{ow}: {diff}");
    }
}

#[test]
fn shared_scenes_equal_duplicated_scenes() {
    let cfg = ModelConfig::tiny();
    let vm = VarMap::new();
    let net = tiny_net(&vm, &cfg);
    let p = cfg.patch_size as usize;
    let e1 = net.embed_patches(&rand_images(1, p, p, 0.0)).unwrap();
    let e2 = net.embed_patches(&rand_images(2, p, p, 60.0)).unwrap();
    let [w, h] = cfg.canvas;
    let a = rand_images(1, h as usize, w as usize, 20.0);
    let b = rand_images(1, h as usize, w as usize, 90.0);
    let dup = Tensor::cat(&[&a, &b, &a], 0).unwrap();
    let full = net.forward(&dup, &[&e1, &e2, &e2], &opts()).unwrap();
    let uniq = Tensor::cat(&[&a, &b], 0).unwrap();
    let shared = net
        .forward_scenes(&uniq, &[0, 1, 0], &[&e1, &e2, &e2], &opts())
        .unwrap();
    let worst = [
        (&full.logits, &shared.logits),
        (&full.boxes, &shared.boxes),
        (&full.masks, &shared.masks),
    ]
    .iter()
    .map(|(x, y)| max_abs_diff(x, y) / max_abs(x).max(1.0))
    .fold(0.0, f32::max);
    assert!(worst <= 1e-5, "shared-scene forward differs by {worst}");
    assert!(
        net.forward_scenes(&uniq, &[0, 2], &[&e1, &e2], &opts())
            .is_err(),
        "scene index out of range"
    );
}

#[test]
fn prior_colour_tokens_and_colour_match_start_as_the_network_without_them() {
    // Fine-tuning a checkpoint trained without the similarity prior, colour tokens and colour match
    // must start from its predictions.
    let on = ModelConfig::tiny();
    assert!(on.similarity_prior && on.colour_tokens && on.colour_match);
    let off = ModelConfig {
        similarity_prior: false,
        colour_tokens: false,
        colour_match: false,
        ..on.clone()
    };
    let vm = VarMap::new();
    let net_off = tiny_net(&vm, &off);
    let n_off = vm.all_vars().len();
    let net_on = tiny_net(&vm, &on); // same VarMap: shares every weight, adds the prior's
    assert!(vm.all_vars().len() > n_off);
    // The heads start at zero (constant outputs); give them weights so outputs depend on the input.
    for (name, v) in vm.data().lock().unwrap().iter() {
        if name.contains("heads") || name.starts_with("proposals.") {
            v.set(&Tensor::randn(0f32, 0.3, v.dims(), &Device::Cpu).unwrap())
                .unwrap();
        }
    }
    let p = on.patch_size as usize;
    let patches = rand_images(2, p, p, 7.0);
    let emb = net_off.embed_patches(&patches).unwrap();
    assert!(emb.palette.is_none());
    let emb_on = net_on.embed_patches(&patches).unwrap();
    // The palette is the union of both patches' colours (40 cells each at 128 px, fewer here).
    let one = net_on
        .embed_patches(&patches.narrow(0, 0, 1).unwrap())
        .unwrap();
    let rows = |e: &PatchEmbedding| e.palette.as_ref().unwrap().dim(0).unwrap();
    assert_eq!(rows(&emb_on), 2 * rows(&one));
    let [w, h] = on.canvas;
    let img = rand_images(2, h as usize, w as usize, 3.0);
    let a = net_off.forward(&img, &[&emb, &emb], &opts()).unwrap();
    let b = net_on.forward(&img, &[&emb_on, &emb_on], &opts()).unwrap();
    assert_eq!(max_abs_diff(&a.logits, &b.logits), 0.0);
    assert_eq!(max_abs_diff(&a.boxes, &b.boxes), 0.0);
    // An embedding without a palette (another model's) is refused, not silently matched.
    let err = net_on
        .forward(&img, &[&emb, &emb], &opts())
        .unwrap_err()
        .to_string();
    assert!(err.contains("palette"), "{err}");
    // Once their output layers are non-zero, each changes the predictions.
    for name in [
        "similarity.out.weight",
        "colour.0.out.weight",
        "colour_match.out.weight",
    ] {
        let w = vm.data().lock().unwrap().get(name).cloned().unwrap();
        let before = w.as_tensor().copy().unwrap();
        w.set(&Tensor::randn(0f32, 0.5, w.dims(), &Device::Cpu).unwrap())
            .unwrap();
        let emb_on = net_on.embed_patches(&rand_images(2, p, p, 7.0)).unwrap();
        let c = net_on.forward(&img, &[&emb_on, &emb_on], &opts()).unwrap();
        assert!(max_abs_diff(&a.logits, &c.logits) > 1e-4, "{name}");
        w.set(&before).unwrap();
    }
}

#[test]
fn training_mode_backward_reaches_new_layers() {
    let cfg = ModelConfig::tiny();
    let vm = VarMap::new();
    let net = tiny_net(&vm, &cfg);
    let p = cfg.patch_size as usize;
    let each = net.embed_each(&rand_images(2, p, p, 40.0)).unwrap();
    let emb = net.fuse(&each).unwrap();
    let [w, h] = cfg.canvas;
    let out = net
        .forward(
            &rand_images(1, h as usize, w as usize, 0.0),
            &[&emb],
            &opts(),
        )
        .unwrap();
    let props = out.proposals.as_ref().expect("tiny is two-stage");
    let loss = (out.logits.sum_all().unwrap()
        + out.boxes.sum_all().unwrap()
        + out.masks.sqr().unwrap().sum_all().unwrap()
        + props.logits.sum_all().unwrap()
        + props.boxes.sum_all().unwrap())
    .unwrap();
    let grads = loss.backward().unwrap();
    let data = vm.data().lock().unwrap();
    let with_grad = data
        .values()
        .filter(|v| grads.get(v.as_tensor()).is_some())
        .count();
    let names_with_grad: Vec<&String> = data
        .iter()
        .filter(|(_, v)| grads.get(v.as_tensor()).is_some())
        .map(|(k, _)| k)
        .collect();
    for must in [
        "proposals.class.weight",
        "proposals.box.0.weight",
        "proposals.content.weight",
        "proposals.pos.0.weight",
        "object_init",
        "decoder.layers.0.deformable.offsets.weight",
        "n_to_1.0.attn.q.weight",
        "input_proj.3.conv.weight",
        "similarity.proj.weight",
        "similarity.out.weight",
        "colour.0.out.weight",
        "colour.3.hidden.weight",
        "colour_match.hidden.weight",
        "colour_match.out.weight",
    ] {
        assert!(
            names_with_grad.iter().any(|n| n.as_str() == must),
            "{must} gets no gradient"
        );
    }
    // The trunk is frozen (train_backbone = false): no gradient reaches it.
    assert!(!names_with_grad.iter().any(|n| n.starts_with("backbone.")));
    println!("{with_grad} of {} variables get gradients", data.len());
}

#[test]
fn checkpoint_round_trip_identical_outputs() {
    // The real EfficientNet-Lite0 trunk (random weights) at the tiny sizes.
    let cfg = ModelConfig::tiny();
    let vm = VarMap::new();
    SkuPatchNet::new(&cfg, VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu)).unwrap();
    // The same weights as plain tensors: the inference path, like a loaded checkpoint (Vars take the
    // differentiable kernels, which round differently).
    let tensors = checkpoint::frozen_tensors(&vm).unwrap();
    let net = SkuPatchNet::new(
        &cfg,
        VarBuilder::from_tensors(tensors, DType::F32, &Device::Cpu),
    )
    .unwrap();
    let p = cfg.patch_size as usize;
    let patches = rand_images(2, p, p, 15.0);
    let [w, h] = cfg.canvas;
    let images = rand_images(1, h as usize, w as usize, 25.0);
    let emb = net.embed_patches(&patches).unwrap();
    let before = net.forward(&images, &[&emb], &opts()).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let id = checkpoint::save(dir.path(), &vm, &cfg, DType::F32).unwrap();
    assert!(
        id.starts_with("tiny-") && id.len() == "tiny-".len() + 12,
        "{id}"
    );
    let loaded = checkpoint::load(dir.path(), &Device::Cpu).unwrap();
    assert_eq!(loaded.model_id, id);
    let emb2 = loaded.net.embed_patches(&patches).unwrap();
    let after = loaded.net.forward(&images, &[&emb2], &opts()).unwrap();
    // Same weights bit for bit; outputs agree to rounding (SIMD kernels round by buffer alignment:
    // one net is deterministic run to run, two copies differ in the last bits).
    let diff = [
        (&before.logits, &after.logits),
        (&before.boxes, &after.boxes),
        (&before.masks, &after.masks),
    ]
    .iter()
    .map(|(a, b)| max_abs_diff(a, b) / max_abs(a).max(1.0))
    .fold(0.0, f32::max);
    println!("checkpoint round trip: max output diff {diff:e} (relative to the largest output)");
    assert!(diff <= 1e-5, "round trip changed outputs by {diff}");
    // f16 checkpoints load (cast to f32) and stay close; their id differs.
    let dir16 = tempfile::tempdir().unwrap();
    let id16 = checkpoint::save(dir16.path(), &vm, &cfg, DType::F16).unwrap();
    assert_ne!(id16, id);
    let l16 = checkpoint::load(dir16.path(), &Device::Cpu).unwrap();
    let out16 = l16
        .net
        .forward(
            &images,
            &[&l16.net.embed_patches(&patches).unwrap()],
            &opts(),
        )
        .unwrap();
    let d16 = max_abs_diff(&before.boxes, &out16.boxes);
    println!("f16 checkpoint: max box diff {d16:e}");
    assert!(d16 < 0.05, "f16 box diff {d16}");
    assert!(checkpoint::load(&dir.path().join("missing"), &Device::Cpu).is_err());
}

#[test]
fn swin_t_preset_small_canvas() {
    let mut cfg = ModelConfig::swin_t();
    cfg.canvas = [128, 128];
    cfg.num_queries = 20;
    let vm = VarMap::new();
    let net =
        SkuPatchNet::new(&cfg, VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu)).unwrap();
    let emb = net.embed_patches(&rand_images(1, 64, 64, 0.0)).unwrap();
    let out = net
        .forward(&rand_images(2, 128, 128, 9.0), &[&emb, &emb], &opts())
        .unwrap();
    assert_eq!(out.logits.dims(), &[2, 20]);
    assert_eq!(out.boxes.dims(), &[2, 20, 4]);
    assert_eq!(out.masks.dims(), &[2, 20, cfg.mask.coefficients]);
}

/// The `cpu` preset on the inference path (plain tensors after `checkpoint::load`, the fast kernels)
/// at batch 1 and 4. Its latency: `cargo bench --bench model`.
#[test]
fn cpu_preset_inference_path_shapes() {
    let cfg = ModelConfig::cpu();
    let vm = VarMap::new();
    let net =
        SkuPatchNet::new(&cfg, VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu)).unwrap();
    let dir = tempfile::tempdir().unwrap();
    checkpoint::save(dir.path(), &vm, &cfg, DType::F32).unwrap();
    let net_inf = checkpoint::load(dir.path(), &Device::Cpu).unwrap().net;
    drop(net);
    let p = cfg.patch_size as usize;
    let emb = net_inf.embed_patches(&rand_images(3, p, p, 0.0)).unwrap();
    let [w, h] = cfg.canvas;
    for batch in [1usize, 4] {
        let images = rand_images(batch, h as usize, w as usize, 0.0);
        let embs: Vec<&PatchEmbedding> = (0..batch).map(|_| &emb).collect();
        let out = net_inf.forward(&images, &embs, &opts()).unwrap();
        assert_eq!(out.logits.dims(), &[batch, cfg.num_queries]);
        assert_eq!(out.boxes.dims(), &[batch, cfg.num_queries, 4]);
    }
}

/// Largest magnitude in a tensor (mask coefficients are scaled up to the mask resolution).
fn max_abs(t: &Tensor) -> f32 {
    t.abs()
        .unwrap()
        .flatten_all()
        .unwrap()
        .max(0)
        .unwrap()
        .to_scalar::<f32>()
        .unwrap()
}

#[test]
fn two_stage_scores_follow_the_rule_and_queries_start_at_top_proposals() {
    let cfg = ModelConfig::tiny();
    let vm = VarMap::new();
    let net = tiny_net(&vm, &cfg);
    let p = cfg.patch_size as usize;
    let emb = net.embed_patches(&rand_images(2, p, p, 10.0)).unwrap();
    let [w, h] = cfg.canvas;
    let out = net
        .forward(
            &rand_images(2, h as usize, w as usize, 30.0),
            &[&emb, &emb],
            &opts(),
        )
        .unwrap();
    let props = out.proposals.as_ref().unwrap();
    let sel: Vec<Vec<f32>> = out
        .query_proposal_logits
        .as_ref()
        .unwrap()
        .to_vec2()
        .unwrap();
    let dense: Vec<Vec<f32>> = props.logits.to_vec2().unwrap();
    for (s, d) in sel.iter().zip(&dense) {
        // The K queries come from the K best tokens, best first.
        let mut best = d.clone();
        best.sort_by(|a, b| b.total_cmp(a));
        assert_eq!(s.len(), cfg.num_queries);
        assert_eq!(s, &best[..cfg.num_queries]);
    }
    let sig = |x: f32| 1.0 / (1.0 + (-x).exp());
    let logits: Vec<Vec<f32>> = out.logits.to_vec2().unwrap();
    let mean = scores_of(&out, ScoreRule::ClassProposalMean, None);
    let class = scores_of(&out, ScoreRule::Class, None);
    for i in 0..2 {
        for q in 0..cfg.num_queries {
            assert!((class[i][q] - sig(logits[i][q])).abs() < 1e-6);
            let want = (sig(logits[i][q]) * sig(sel[i][q])).sqrt();
            assert!((mean[i][q] - want).abs() < 1e-6);
        }
    }
}

#[test]
fn interleaved_scenes_in_halves_equal_per_item() {
    // Scene 0 holds three items (its trunk runs once, in one half), scenes 1 and 2 one each; the
    // items are interleaved so the halves' outputs must be put back in order.
    let cfg = ModelConfig::tiny();
    let vm = VarMap::new();
    let net = tiny_net(&vm, &cfg);
    let p = cfg.patch_size as usize;
    let embs: Vec<PatchEmbedding> = (0..3)
        .map(|k| {
            net.embed_patches(&rand_images(1 + k, p, p, 30.0 * k as f64))
                .unwrap()
        })
        .collect();
    let [w, h] = cfg.canvas;
    let scenes = rand_images(3, h as usize, w as usize, 11.0);
    let scene_of = [1usize, 0, 2, 0, 0];
    let items = [&embs[0], &embs[1], &embs[2], &embs[2], &embs[0]];
    let batched = net
        .forward_scenes(&scenes, &scene_of, &items, &opts())
        .unwrap();
    assert_eq!(batched.logits.dims(), &[5, cfg.num_queries]);
    let mut worst = 0f32;
    for (i, (&s, e)) in scene_of.iter().zip(items).enumerate() {
        let single = net
            .forward(&scenes.narrow(0, s, 1).unwrap(), &[e], &opts())
            .unwrap();
        for (a, b) in [
            (&batched.logits, &single.logits),
            (&batched.boxes, &single.boxes),
            (&batched.masks, &single.masks),
            (&batched.aux[0].masks, &single.aux[0].masks),
            (
                batched.query_proposal_logits.as_ref().unwrap(),
                single.query_proposal_logits.as_ref().unwrap(),
            ),
        ] {
            worst = worst.max(max_abs_diff(&a.narrow(0, i, 1).unwrap(), b) / max_abs(b).max(1.0));
        }
    }
    assert!(worst <= 1e-4, "halves vs single differ by {worst}");
}

#[test]
fn refinement_head_refines_the_top_scored_queries_in_any_batch() {
    use skupatch::model::mask_refine::MaskRefineConfig;
    let cfg = ModelConfig {
        mask_refine: Some(MaskRefineConfig {
            grid: 8,
            channels: 8,
            expand: 1.2,
            palette: true,
            others: true,
            // The dilated context convs' taps reach across the whole 8-cell grid.
            context: 2,
            context_pool: false,
        }),
        ..ModelConfig::tiny()
    };
    let vm = VarMap::new();
    let net = tiny_net(&vm, &cfg);
    // The head's zero-initialised outputs made random, so its residual and other-instance inputs
    // reach the masks compared below; and the class heads', so the queries' scores differ.
    for (name, v) in vm.data().lock().unwrap().iter() {
        let scoring = name.contains("class") || name.starts_with("proposals.");
        if (name.starts_with("mask_refine.") || scoring) && name.ends_with("weight") {
            v.set(&Tensor::randn(0f32, 0.3, v.dims(), &Device::Cpu).unwrap())
                .unwrap();
        }
    }
    let p = cfg.patch_size as usize;
    let embs: Vec<PatchEmbedding> = (0..2)
        .map(|k| {
            net.embed_patches(&rand_images(1 + k, p, p, 20.0 * k as f64))
                .unwrap()
        })
        .collect();
    let [w, h] = cfg.canvas;
    let scenes = rand_images(2, h as usize, w as usize, 5.0);
    let scene_of = [1usize, 0, 1];
    let items = [&embs[0], &embs[1], &embs[1]];
    let top3 = ForwardOptions {
        refine_top: 3,
        ..opts()
    };
    let batched = net
        .forward_scenes(&scenes, &scene_of, &items, &top3)
        .unwrap();
    let r = batched
        .refined
        .as_ref()
        .expect("the config has a refinement head");
    assert_eq!(r.logits.dims(), &[3, 3, 8, 8]);
    // The refined queries are the three best by score, best first.
    let scores = scores_of(&batched, ScoreRule::ClassProposalMean, None);
    let query = r.query.to_vec2::<u32>().unwrap();
    let boxes = batched.boxes.to_vec3::<f32>().unwrap();
    let refined_boxes = r.boxes.to_vec3::<f32>().unwrap();
    for (i, (s, q)) in scores.iter().zip(&query).enumerate() {
        let mut order: Vec<usize> = (0..s.len()).collect();
        order.sort_by(|&a, &b| s[b].total_cmp(&s[a]));
        assert_eq!(
            q.iter().map(|&v| v as usize).collect::<Vec<_>>(),
            order[..3]
        );
        for (t, &qi) in q.iter().enumerate() {
            assert_eq!(refined_boxes[i][t], boxes[i][qi as usize]);
        }
    }
    // Each item's refined masks equal its own single-item pass (halves, shared scenes).
    for (i, (&s, e)) in scene_of.iter().zip(items).enumerate() {
        let single = net
            .forward(&scenes.narrow(0, s, 1).unwrap(), &[e], &top3)
            .unwrap();
        let one = single.refined.unwrap();
        assert_eq!(one.query.to_vec2::<u32>().unwrap()[0], query[i]);
        let d = max_abs_diff(&r.logits.narrow(0, i, 1).unwrap(), &one.logits);
        assert!(d <= 1e-3 * max_abs(&one.logits).max(1.0), "item {i}: {d}");
    }
    // Colour re-scoring (the same weights): every score scaled by the share's factor in [0.02, 1.02]
    // times the coverage's in [0.02^2, 1.02^2] (the patch embeddings pool one and two photos: only
    // the second has coverage), the queries left unrefined by their item's smallest, so their order
    // among themselves holds; and the same in a batch as alone.
    let rescore_cfg = scoring::ColourRescoreConfig::default();
    let rescore = Some(rescore_cfg);
    let evidence = scoring::colour_evidence(
        batched.refined.as_ref().unwrap(),
        &rescore_cfg,
        ColourMatch::palette_rows(p),
    )
    .unwrap()
    .expect("a head with palette inputs measures colours");
    let coverage = evidence.coverage.as_ref().unwrap();
    assert!(
        coverage[0].iter().all(|v| v.is_nan()),
        "one photo: not measured"
    );
    assert!(
        coverage[1].iter().all(|v| (0.0..=1.0).contains(v)),
        "{coverage:?}"
    );
    assert!(
        evidence
            .share
            .iter()
            .flatten()
            .all(|v| (0.0..=1.0).contains(v)),
        "{:?}",
        evidence.share
    );
    let rescored = scores_of(&batched, ScoreRule::ClassProposalMean, rescore);
    for ((raw, new), q) in scores.iter().zip(&rescored).zip(&query) {
        let unrefined: Vec<usize> = (0..raw.len())
            .filter(|k| !q.contains(&(*k as u32)))
            .collect();
        for (k, (&a, &b)) in raw.iter().zip(new).enumerate() {
            assert!(
                b <= a * 1.02f32.powi(3) + 1e-6 && b >= a * 0.02f32.powi(3) - 1e-9,
                "query {k}: {a} -> {b}"
            );
        }
        for w in unrefined.windows(2) {
            let (a, b) = (w[0], w[1]);
            assert_eq!(raw[a] < raw[b], new[a] < new[b], "queries {a}, {b}");
        }
    }
    for (i, (&s, e)) in scene_of.iter().zip(items).enumerate() {
        let single = net
            .forward(&scenes.narrow(0, s, 1).unwrap(), &[e], &top3)
            .unwrap();
        let one = scores_of(&single, ScoreRule::ClassProposalMean, rescore);
        for (a, b) in one[0].iter().zip(&rescored[i]) {
            assert!((a - b).abs() < 1e-4, "item {i}: {a} vs {b}");
        }
    }
    // Gated at a score: the slots whose queries cannot reach it are left unrefined (after the last
    // one that does), the refined ones are the masks of the ungated pass, and every score that
    // could pass the threshold the gate was set for is the same.
    use skupatch::model::mask_refine::UNREFINED;
    let gated_at = |min: f32| {
        let o = ForwardOptions {
            refine_min_score: min,
            ..top3
        };
        net.forward_scenes(&scenes, &scene_of, &items, &o).unwrap()
    };
    // Every score that could reach `min`'s threshold is the ungated one.
    let same_scores_above = |min: f32, gated: &Predictions| {
        let threshold = min * rescore_cfg.max_gain();
        let got = scores_of(gated, ScoreRule::ClassProposalMean, rescore);
        for (i, (a, b)) in rescored.iter().zip(&got).enumerate() {
            for (k, (&a, &b)) in a.iter().zip(b).enumerate() {
                if a >= threshold || b >= threshold {
                    assert!((a - b).abs() < 1e-5, "item {i} query {k}: {a} vs {b}");
                }
            }
        }
    };
    let min = scores[0][query[0][1] as usize];
    let gated = gated_at(min);
    let g = gated.refined.as_ref().unwrap();
    let g_query = g.query.to_vec2::<u32>().unwrap();
    let (mut kept, mut left) = (0, 0);
    for (i, (gq, q)) in g_query.iter().zip(&query).enumerate() {
        let last = q.iter().rposition(|&k| scores[i][k as usize] >= min);
        for (t, (&a, &b)) in gq.iter().zip(q).enumerate() {
            if last.is_some_and(|l| t <= l) {
                kept += 1;
                assert_eq!(a, b, "item {i} slot {t}");
                let d = max_abs_diff(
                    &g.logits.narrow(0, i, 1).unwrap().narrow(1, t, 1).unwrap(),
                    &r.logits.narrow(0, i, 1).unwrap().narrow(1, t, 1).unwrap(),
                );
                assert!(
                    d <= 1e-4 * max_abs(&r.logits).max(1.0),
                    "item {i} slot {t}: {d}"
                );
            } else {
                left += 1;
                assert_eq!(a, UNREFINED, "item {i} slot {t}");
            }
        }
    }
    assert!(
        kept > 0 && left > 0,
        "{kept} refined, {left} left: pick another gate"
    );
    same_scores_above(min, &gated);
    // Gated so that an item has nothing to refine: the batch keeps the others' colours and scores.
    let bests: Vec<f32> = query
        .iter()
        .zip(&scores)
        .map(|(q, s)| s[q[0] as usize])
        .collect();
    let top = bests.iter().copied().fold(f32::MIN, f32::max);
    assert!(
        bests.iter().any(|&v| v < top),
        "{bests:?}: pick another gate"
    );
    let some_gated = gated_at(top);
    let sg = some_gated.refined.as_ref().unwrap();
    assert!(
        sg.colours.is_some(),
        "colours lost with an item that has none refined"
    );
    let all_left = sg.query.to_vec2::<u32>().unwrap();
    assert!(all_left.iter().any(|q| q.iter().all(|&k| k == UNREFINED)));
    same_scores_above(top, &some_gated);
    // A checkpoint without the head loads as before: no refined masks.
    let plain = tiny_net(&VarMap::new(), &ModelConfig::tiny());
    let out = plain
        .forward(&scenes.narrow(0, 0, 1).unwrap(), &[&embs[0]], &opts())
        .unwrap();
    assert!(out.refined.is_none());
}
