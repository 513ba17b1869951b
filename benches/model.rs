//! Model benchmark for the `cpu` preset on this machine: forward latency at batch 1/2/4/8,
//! `embed_patches` for 5 patches, per-component timings with their GFLOP/s next to the machine's f32
//! matmul GFLOP/s measured in the same run, and one training step (forward + backward).
//!
//! `cargo bench --bench model -- [--model models/cpu] [--iters 7]` (`--loop-forward N
//! [--loop-batch B | --loop-skus K]`, `--loop-trunk N`, `--loop-embed N`, `--only-real`: only those
//! passes, for `perf` and A/B runs)
//! Random weights are used when the checkpoint is missing (timing does not depend on the values).

// The same allocator as the `skupatch` binary, so the figures are the server's.
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

use std::path::PathBuf;

use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use skupatch::model::config::ModelConfig;
use skupatch::model::conv3x3::im2col;
use skupatch::model::kernels::shifted_conv::ShiftedConv;
use skupatch::model::net::SkuPatchNet;
use skupatch::model::sampling::bilinear_sample;
use skupatch::model::swin::{WindowBlock, WindowBlockConfig};

#[path = "support/timing.rs"]
mod timing;
use timing::median_ms;

struct Row {
    name: String,
    ms: f64,
    gflop: Option<f64>,
}

/// Per forward option, median ms for one SKU and for all asked ones; the mean number asked.
type RealBins = (Vec<(f64, f64)>, f64);

/// On up to five hard bins of a dataset whose images carry `query_skus` (the shared dev set's
/// format), for each of `opts` (the bins loaded and embedded once): median ms of a forward pass for
/// the first asked SKU and for all of them; and the mean number asked. None when the directory is
/// not there.
/// `--real DIR`, else the shared dev set.
fn real_dir(arg: impl Fn(&str) -> Option<String>) -> PathBuf {
    arg("--real")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from("../shared/devset/skupatch_dev_v1"))
}

fn real_bins(
    net: &SkuPatchNet,
    cfg: &ModelConfig,
    opts: &[&skupatch::model::forward_options::ForwardOptions],
    dir: &std::path::Path,
    iters: usize,
) -> anyhow::Result<Option<RealBins>> {
    use skupatch::model::preprocess::{image_to_canvas, patch_to_tensor};
    let Ok(text) = std::fs::read(dir.join("annotations.json")) else {
        return Ok(None);
    };
    let coco: serde_json::Value = serde_json::from_slice(&text)?;
    let images = coco["images"].as_array().cloned().unwrap_or_default();
    let hard: Vec<&serde_json::Value> = images
        .iter()
        .filter(|i| {
            i["difficulty"] == "hard" && i["query_skus"].as_array().is_some_and(|q| q.len() >= 2)
        })
        .take(5)
        .collect();
    if hard.is_empty() {
        return Ok(None);
    }
    // Per option, per bin: one SKU, all asked SKUs.
    let mut times: Vec<(Vec<f64>, Vec<f64>)> = vec![(Vec::new(), Vec::new()); opts.len()];
    let mut asked = 0usize;
    let bins = hard.len() as f64;
    for image in hard {
        let file = image["file_name"].as_str().unwrap_or_default();
        let rgb = image::open(dir.join("images").join(file))?.to_rgb8();
        let (scene, _) = image_to_canvas(&rgb, cfg.canvas);
        let scene = scene.unsqueeze(0)?;
        let mut embs = Vec::new();
        for sku in image["query_skus"].as_array().into_iter().flatten() {
            let sku_dir = dir.join("patches").join(sku.as_str().unwrap_or_default());
            let mut files: Vec<PathBuf> = std::fs::read_dir(&sku_dir)?
                .filter_map(|e| e.ok().map(|e| e.path()))
                .collect();
            files.sort();
            let patches = files
                .iter()
                .take(5)
                .map(|p| Ok(patch_to_tensor(&image::open(p)?.to_rgb8(), cfg.patch_size)))
                .collect::<anyhow::Result<Vec<_>>>()?;
            embs.push(net.embed_patches(&Tensor::stack(&patches, 0)?)?);
        }
        let refs: Vec<_> = embs.iter().collect();
        asked += refs.len();
        let scene_of = vec![0; refs.len()];
        for (o, (one, all)) in opts.iter().zip(times.iter_mut()) {
            one.push(median_ms(iters, || {
                net.forward_scenes(&scene, &[0], &refs[..1], o).unwrap();
            }));
            all.push(median_ms(iters, || {
                net.forward_scenes(&scene, &scene_of, &refs, o).unwrap();
            }));
        }
    }
    let med = |mut v: Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    let medians = times.into_iter().map(|(o, a)| (med(o), med(a))).collect();
    Ok(Some((medians, asked as f64 / bins)))
}

fn main() -> anyhow::Result<()> {
    skupatch::cpu_tuning::tune_process(0);
    let argv: Vec<String> = std::env::args().collect();
    let arg = |k: &str| {
        argv.iter()
            .position(|a| a == k)
            .and_then(|i| argv.get(i + 1).cloned())
    };
    let model_dir = PathBuf::from(arg("--model").unwrap_or_else(|| "models/cpu".into()));
    let iters: usize = arg("--iters").and_then(|s| s.parse().ok()).unwrap_or(7);
    let dev = Device::Cpu;

    let (net, cfg, source) = match skupatch::model::checkpoint::load(&model_dir, &dev) {
        Ok(m) => (m.net, m.config, model_dir.display().to_string()),
        Err(_) => {
            let cfg = ModelConfig::cpu();
            let vm = VarMap::new();
            let net = SkuPatchNet::new(&cfg, VarBuilder::from_varmap(&vm, DType::F32, &dev))?;
            (net, cfg, "random weights (no checkpoint)".to_string())
        }
    };
    let inference = skupatch::inference::config::InferenceConfig::load(&model_dir)
        .unwrap_or_else(|_| skupatch::inference::config::InferenceConfig::for_model(&cfg));
    let opts = inference.forward_options();
    let [cw, ch] = cfg.canvas;
    let (cw, ch) = (cw as usize, ch as usize);
    // `--loop-forward N [--loop-batch B]`: only N forward passes at batch B (default 1), for `perf`.
    if let Some(n) = arg("--loop-forward").and_then(|s| s.parse::<usize>().ok()) {
        let bsz: usize = arg("--loop-batch")
            .and_then(|s| s.parse().ok())
            .unwrap_or(1);
        let p = cfg.patch_size as usize;
        let emb = net.embed_patches(&Tensor::rand(0f32, 255.0, (5, 3, p, p), &dev)?)?;
        // `--loop-skus K`: instead K SKUs of one scene (its trunk shared).
        let skus: Option<usize> = arg("--loop-skus").and_then(|s| s.parse().ok());
        let scenes = if skus.is_some() { 1 } else { bsz };
        let items = skus.unwrap_or(bsz);
        let images = Tensor::rand(0f32, 255.0, (scenes, 3, ch, cw), &dev)?;
        let scene_of: Vec<usize> = (0..items).map(|i| i.min(scenes - 1)).collect();
        let embs: Vec<_> = (0..items).map(|_| &emb).collect();
        let ms = median_ms(n, || {
            net.forward_scenes(&images, &scene_of, &embs, &opts)
                .unwrap();
        });
        println!(
            "{items} items of {scenes} scenes, median of {n}: {ms:.2} ms ({})",
            skupatch::machine::describe()
        );
        return Ok(());
    }
    // `--loop-trunk N`: N trunk passes on one scene (and N on 5 patches), their medians: for A/B runs.
    if let Some(n) = arg("--loop-trunk").and_then(|s| s.parse::<usize>().ok()) {
        let x = net
            .backbone()
            .normalize(&Tensor::rand(0f32, 255.0, (1, 3, ch, cw), &dev)?)?;
        let p = cfg.patch_size as usize;
        let xp = net
            .backbone()
            .normalize(&Tensor::rand(0f32, 255.0, (5, 3, p, p), &dev)?)?;
        let scene = median_ms(n, || {
            net.backbone().forward(&x).unwrap();
        });
        let patches = median_ms(n, || {
            net.backbone().forward(&xp).unwrap();
        });
        println!("trunk median of {n}: scene {scene:.2} ms, 5 patches {patches:.2} ms");
        return Ok(());
    }
    // `--loop-embed N`: N `embed_patches` calls on 5 patches, their median.
    if let Some(n) = arg("--loop-embed").and_then(|s| s.parse::<usize>().ok()) {
        let p = cfg.patch_size as usize;
        let patches = Tensor::rand(0f32, 255.0, (5, 3, p, p), &dev)?;
        let ms = median_ms(n, || {
            net.embed_patches(&patches).unwrap();
        });
        println!(
            "embed_patches (5 patches) median of {n}: {ms:.2} ms ({})",
            skupatch::machine::describe()
        );
        return Ok(());
    }
    // `--only-real`: only the real hard bins' rows (below), for A/B runs.
    if std::env::args().any(|a| a == "--only-real") {
        let served = inference.forward_options_keeping(inference.default_score_threshold());
        let dir = real_dir(arg);
        let Some((medians, skus)) = real_bins(&net, &cfg, &[&opts, &served], &dir, iters)? else {
            anyhow::bail!("--only-real: no hard bins under {}", dir.display());
        };
        println!("machine: {}", skupatch::machine::describe());
        for (how, (one, all)) in ["all refined", "served"].iter().zip(medians) {
            println!(
                "real hard bins, {how}: 1 SKU {one:.2} ms, all {skus:.1} SKUs {all:.2} ms ({:.2}x)",
                all / one
            );
        }
        return Ok(());
    }
    let mut rows: Vec<Row> = Vec::new();

    // The machine's f32 matmul rate, same run.
    let a = Tensor::randn(0f32, 1.0, (1024, 1024), &dev)?;
    let b = Tensor::randn(0f32, 1.0, (1024, 1024), &dev)?;
    let mm = median_ms(iters, || {
        a.matmul(&b).unwrap();
    });
    let mm_gflops = 2.0 * 1024f64.powi(3) / (mm * 1e-3) / 1e9;
    rows.push(Row {
        name: "matmul 1024^3 (reference)".into(),
        ms: mm,
        gflop: Some(2.0 * 1024f64.powi(3) / 1e9),
    });

    let patches = Tensor::rand(
        0f32,
        255.0,
        (5, 3, cfg.patch_size as usize, cfg.patch_size as usize),
        &dev,
    )?;
    let emb = net.embed_patches(&patches)?;
    let embed_ms = median_ms(iters, || {
        net.embed_patches(&patches).unwrap();
    });
    rows.push(Row {
        name: "embed_patches (5 patches)".into(),
        ms: embed_ms,
        gflop: None,
    });

    let mut fwd = Vec::new();
    for bsz in [1usize, 2, 4, 8] {
        let images = Tensor::rand(0f32, 255.0, (bsz, 3, ch, cw), &dev)?;
        let embs: Vec<_> = (0..bsz).map(|_| &emb).collect();
        let ms = median_ms(iters, || {
            net.forward(&images, &embs, &opts).unwrap();
        });
        fwd.push((bsz, ms));
        rows.push(Row {
            name: format!("forward batch {bsz}"),
            ms,
            gflop: None,
        });
    }

    // One bin, four SKUs: the trunk and pyramid run once for the four items.
    {
        let scene = Tensor::rand(0f32, 255.0, (1, 3, ch, cw), &dev)?;
        let embs = [&emb, &emb, &emb, &emb];
        let ms = median_ms(iters, || {
            net.forward_scenes(&scene, &[0, 0, 0, 0], &embs, &opts)
                .unwrap();
        });
        rows.push(Row {
            name: "forward 4 SKUs of one scene (shared trunk)".into(),
            ms,
            gflop: None,
        });
    }

    // Real bins: hard dev-set scenes with the SKUs their query asks for (`--real DIR`, default the
    // shared dev set when it is there), one SKU against all of them.
    let real_dir = real_dir(arg);
    // As served: queries that cannot reach the operating threshold keep their coarse masks.
    let served = inference.forward_options_keeping(inference.default_score_threshold());
    if let Some((medians, skus)) =
        real_bins(&net, &cfg, &[&opts, &served], &real_dir, iters.min(5))?
    {
        for (how, (one, all)) in ["all refined", "served"].iter().zip(medians) {
            rows.push(Row {
                name: format!("real hard bin, 1 SKU, {how} (median of 5)"),
                ms: one,
                gflop: None,
            });
            rows.push(Row {
                name: format!("real hard bin, all {skus:.1} SKUs, {how}"),
                ms: all,
                gflop: None,
            });
        }
    }

    // Components at batch 1.
    let image1 = Tensor::rand(0f32, 255.0, (1, 3, ch, cw), &dev)?;
    let x = net.backbone().normalize(&image1)?;
    let trunk_ms = median_ms(iters, || {
        net.backbone().forward(&x).unwrap();
    });
    rows.push(Row {
        name: "  trunk (EfficientNet-Lite0)".into(),
        ms: trunk_ms,
        gflop: Some(lite0_gflop(ch, cw)),
    });

    // Stages of forward batch 1 and of embed_patches, medians over the same iterations.
    let emb_ref = [&emb];
    let recorder = skupatch::model::stage_times::StageRecorder::install_global()?;
    let mut stage_runs: Vec<Vec<(&'static str, f64)>> = Vec::new();
    for _ in 0..iters {
        recorder.take();
        net.forward_scenes(&image1, &[0], &emb_ref, &opts)?;
        stage_runs.push(recorder.take());
    }
    let stages: Vec<(&'static str, f64)> = (0..stage_runs[0].len())
        .map(|i| {
            let mut v: Vec<f64> = stage_runs.iter().map(|r| r[i].1).collect();
            v.sort_by(f64::total_cmp);
            (stage_runs[0][i].0, v[v.len() / 2])
        })
        .collect();
    let embed_each_ms = median_ms(iters, || {
        net.embed_each(&patches).unwrap();
    });
    let each = net.embed_each(&patches)?;
    let fuse_ms = median_ms(iters, || {
        net.fuse(&each).unwrap();
    });

    let d = cfg.d_model;
    // The largest pyramid level: the trunk level `trunk_levels` from the end.
    let stride0 = net.backbone().strides()[net.backbone().strides().len() - cfg.trunk_levels];
    let (h8, w8) = (ch.div_ceil(stride0), cw.div_ceil(stride0));
    let wb_cfg = WindowBlockConfig {
        dim: d,
        heads: cfg.heads,
        window: cfg.window,
        shift: true,
        mlp_ratio: cfg.mlp_ratio,
    };
    // Built on plain tensors, as a loaded checkpoint is: VarMap-backed weights track gradients, which
    // sends layer norm and softmax down their slower differentiable paths (11.7 vs ~7 ms here).
    let vm = VarMap::new();
    WindowBlock::new(VarBuilder::from_varmap(&vm, DType::F32, &dev), wb_cfg)?;
    let plain = skupatch::model::checkpoint::frozen_tensors(&vm)?;
    let wb = WindowBlock::new(VarBuilder::from_tensors(plain, DType::F32, &dev), wb_cfg)?;
    let tokens = Tensor::randn(0f32, 1.0, (1, h8, w8, d), &dev)?;
    let wb_ms = median_ms(iters, || {
        wb.forward(&tokens).unwrap();
    });
    let n = (h8 * w8) as f64;
    let win = (cfg.window * cfg.window) as f64;
    let hidden = d as f64 * cfg.mlp_ratio as f64;
    let wb_flop =
        2.0 * n * (4.0 * (d * d) as f64 + 2.0 * win * d as f64 + 2.0 * d as f64 * hidden) / 1e9;
    rows.push(Row {
        name: format!("  window block {h8}x{w8}x{d} (stride {stride0})"),
        ms: wb_ms,
        gflop: Some(wb_flop),
    });

    let value = Tensor::randn(0f32, 1.0, (cfg.heads, h8 * w8, d / cfg.heads), &dev)?;
    let q = cfg.num_queries * cfg.deform_points;
    let points = Tensor::rand(0f32, 1.0, (cfg.heads, q, 2), &dev)?;
    let bs_ms = median_ms(iters, || {
        bilinear_sample(&value, h8, w8, &points).unwrap();
    });
    rows.push(Row {
        name: format!("  bilinear sampling {} heads x {q} points", cfg.heads),
        ms: bs_ms,
        gflop: Some(8.0 * (cfg.heads * q * (d / cfg.heads)) as f64 / 1e9),
    });

    // The refinement head's 3x3 conv over one pass of its queries (chunking::REFINE_QUERIES_PER_CONV
    // grids of 32 x 32 cells, 32 channels): the serving kernel against the im2col columns it replaces.
    {
        let (n, g, c) = (8, 32, 32);
        let x = Tensor::randn(0f32, 1.0, (n, g, g, c), &dev)?;
        let weight = Tensor::randn(0f32, 0.1, (c, 9 * c), &dev)?;
        let (xs, ws) = (
            x.flatten_all()?.to_vec1::<f32>()?,
            weight.flatten_all()?.to_vec1::<f32>()?,
        );
        let bias = vec![0.0f32; c];
        let conv = ShiftedConv {
            n,
            h: g,
            w: g,
            c_in: c,
            c_out: c,
            dilation: 1,
        };
        let gflop = Some(2.0 * (n * g * g * 9 * c * c) as f64 / 1e9);
        let shifted_ms = median_ms(iters, || {
            conv.forward(&xs, &ws, Some(&bias));
        });
        let wt = weight.t()?;
        let im2col_ms = median_ms(iters, || {
            im2col(&x, 1).unwrap().matmul(&wt).unwrap();
        });
        rows.push(Row {
            name: format!("  refinement conv {n}x{g}x{g}x{c}, shifted matmuls"),
            ms: shifted_ms,
            gflop,
        });
        rows.push(Row {
            name: format!("  refinement conv {n}x{g}x{g}x{c}, im2col + matmul"),
            ms: im2col_ms,
            gflop,
        });
    }

    // One training step's cost: forward + backward at batch 2 (trainable layers only).
    let vm = VarMap::new();
    let tnet = SkuPatchNet::new(&cfg, VarBuilder::from_varmap(&vm, DType::F32, &dev))?;
    let images2 = Tensor::rand(0f32, 255.0, (2, 3, ch, cw), &dev)?;
    let temb = tnet.embed_patches(&patches)?;
    let step_ms = median_ms(iters.min(3), || {
        let p = tnet.forward(&images2, &[&temb, &temb], &opts).unwrap();
        let loss =
            (p.logits.sum_all().unwrap() + p.boxes.sum_all().unwrap() + p.masks.sum_all().unwrap())
                .unwrap();
        loss.backward().unwrap();
    });
    rows.push(Row {
        name: "train step fwd+bwd, batch 2".into(),
        ms: step_ms,
        gflop: None,
    });

    println!(
        "\nmodel benchmark: preset {} ({source}), canvas {cw}x{ch}, d {d}, K {}\nmachine: {}",
        cfg.preset,
        cfg.num_queries,
        skupatch::machine::describe()
    );
    println!(
        "| {:<42} | {:>9} | {:>7} | {:>8} | {:>10} |",
        "what", "median ms", "GFLOP", "GFLOP/s", "of matmul"
    );
    println!(
        "|{}|{}|{}|{}|{}|",
        "-".repeat(44),
        "-".repeat(11),
        "-".repeat(9),
        "-".repeat(10),
        "-".repeat(12)
    );
    for r in &rows {
        let (g, rate, share) = match r.gflop {
            Some(g) => {
                let rate = g / (r.ms * 1e-3);
                (
                    format!("{g:.3}"),
                    format!("{rate:.1}"),
                    format!("{:.0}%", 100.0 * rate / mm_gflops),
                )
            }
            None => (String::new(), String::new(), String::new()),
        };
        println!(
            "| {:<42} | {:>9.2} | {:>7} | {:>8} | {:>10} |",
            r.name, r.ms, g, rate, share
        );
    }
    let b1 = fwd[0].1;
    println!(
        "\nshare of forward batch 1: trunk {:.0}%, encoder+decoder+heads {:.0}%",
        100.0 * trunk_ms / b1,
        100.0 * (b1 - trunk_ms) / b1
    );
    let staged: f64 = stages.iter().map(|s| s.1).sum();
    println!("\nstages of forward batch 1 (medians, sum {staged:.1} ms):");
    for (name, ms) in &stages {
        println!("  {name:<24} {ms:>7.2} ms {:>4.0}%", 100.0 * ms / staged);
    }
    println!(
        "embed_patches (5): trunk+projections+pooling {embed_each_ms:.2} ms, N-to-1 fusion {fuse_ms:.2} ms"
    );
    for (bsz, ms) in &fwd {
        println!(
            "batch {bsz}: {:.1} ms per item, {:.2}x the batch-1 throughput",
            ms / *bsz as f64,
            b1 * *bsz as f64 / ms
        );
    }
    Ok(())
}

/// FLOPs of the EfficientNet-Lite0 feature trunk (stem .. stage 7, no head) at h x w, from its stage table.
fn lite0_gflop(h: usize, w: usize) -> f64 {
    // (expand, kernel, stride, in, out, repeats)
    let stages = [
        (1, 3, 1, 32, 16, 1),
        (6, 3, 2, 16, 24, 2),
        (6, 5, 2, 24, 40, 2),
        (6, 3, 2, 40, 80, 3),
        (6, 5, 1, 80, 112, 3),
        (6, 5, 2, 112, 192, 4),
        (6, 3, 1, 192, 320, 1),
    ];
    let (mut hh, mut ww) = (h.div_ceil(2) as f64, w.div_ceil(2) as f64);
    let mut flop = 2.0 * hh * ww * 27.0 * 32.0; // stem 3x3x3 -> 32
    for (e, k, s, cin, cout, r) in stages {
        for i in 0..r {
            let cin = if i == 0 { cin } else { cout } as f64;
            let mid = cin * e as f64;
            if e != 1 {
                flop += 2.0 * hh * ww * cin * mid;
            }
            if i == 0 && s == 2 {
                hh = (hh / 2.0).ceil();
                ww = (ww / 2.0).ceil();
            }
            flop += 2.0 * hh * ww * mid * (k * k) as f64 + 2.0 * hh * ww * mid * cout as f64;
        }
    }
    flop / 1e9
}
