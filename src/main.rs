//! `skupatch`: serve | segment | synth | train | export | eval.

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::{Parser, Subcommand};

use skupatch::config::{LogFormat, ServeConfig, DEFAULT_MODEL_DIR};

// Large activations are allocated and freed every step; glibc returns each >= 32 MiB block to the OS
// and page-faults it back (a third of a training step in `perf`). mimalloc keeps and reuses them
// (and, tuned by `cpu_tuning::tune_process`, never purges them).
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

#[derive(Parser)]
#[command(
    name = "skupatch",
    version,
    about = "Patch-guided instance segmentation of unseen SKUs, served over gRPC"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Run the gRPC service (SkuRegistry, Segmenter, health, reflection).
    Serve(ServeConfig),
    /// Segment one image offline: patches of one SKU + a scene -> result.json (+ overlay PNG).
    Segment(SegmentArgs),
    /// Write a synthetic auto-store dataset (COCO + patches).
    Synth(SynthArgs),
    /// Train the network on a dataset directory.
    Train(TrainArgs),
    /// Turn a training run into a shippable checkpoint (f16 safetensors + config).
    Export(ExportArgs),
    /// COCO-style evaluation of a checkpoint on a dataset directory.
    Eval(EvalArgs),
}

#[derive(clap::Args)]
struct SegmentArgs {
    #[arg(long, default_value = DEFAULT_MODEL_DIR)]
    model: PathBuf,
    /// Folder of one SKU's patch photos (PNG/JPEG).
    #[arg(long)]
    patches: PathBuf,
    #[arg(long)]
    image: PathBuf,
    #[arg(long, default_value = "result.json")]
    out: PathBuf,
    #[arg(long)]
    overlay: Option<PathBuf>,
    /// The SKU id written into the result.
    #[arg(long, default_value = "sku")]
    sku_id: String,
    /// Keep instances scoring at least this (default: the checkpoint's operating threshold, else 0.3).
    #[arg(long, value_parser = skupatch::config::parse_unit_interval)]
    score_threshold: Option<f32>,
    #[arg(long, default_value_t = 100)]
    max_instances: usize,
    /// Also look at the image mirrored left-right and merge both views (`SegmentRequest.mirror`)
    #[arg(long)]
    mirror: bool,
}

#[derive(clap::Args)]
struct SynthArgs {
    #[arg(long)]
    out: PathBuf,
    #[arg(long, default_value_t = 200)]
    scenes: usize,
    #[arg(long, default_value_t = 40)]
    skus: usize,
    #[arg(long, default_value_t = 5)]
    patches_per_sku: usize,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// train or test: disjoint SKUs and texture sources.
    #[arg(long, default_value = "train")]
    split: String,
    #[arg(long, default_value_t = 640)]
    width: u32,
    #[arg(long, default_value_t = 480)]
    height: u32,
    #[arg(long, default_value_t = 0.5)]
    hard_fraction: f32,
    /// Share of scenes whose tote is the colour of one of their SKUs' packaging (edges, not colour,
    /// separate such items from the floor); 0 leaves scenes exactly as before the option.
    #[arg(long, default_value_t = 0.0)]
    camouflage_fraction: f32,
    /// Real photos to use as packaging artwork (scripts/fetch_pretrained.sh puts some in pretrained/photos).
    #[arg(long)]
    photos: Option<PathBuf>,
    /// Artwork library of photos, icons and fonts split by source (scripts/fetch_art.sh writes
    /// pretrained/art): packaging composed like real retail packs.
    #[arg(long)]
    art_dir: Option<PathBuf>,
    /// Share of SKU faces composed from --art-dir (the rest procedural).
    #[arg(long, default_value_t = 0.8)]
    art_share: f32,
    /// Share of scenes and patch sets drawn with the realistic camera and scene model (tilt, glare,
    /// item scale 0.55x-1.45x, wider exposure, white balance, noise, JPEG); 0 leaves data sets as before.
    #[arg(long, default_value_t = 0.0)]
    realism: f32,
    /// Share of realistic scenes from a monochrome camera (half that share of SKUs get monochrome patches).
    #[arg(long, default_value_t = 0.0)]
    grayscale_fraction: f32,
}

#[derive(clap::Args)]
struct TrainArgs {
    /// Model preset: cpu or swin-t.
    #[arg(long, default_value = "cpu")]
    preset: String,
    #[arg(long)]
    data: PathBuf,
    /// Run directory (checkpoints, optimiser state, loss history).
    #[arg(long)]
    out: PathBuf,
    #[arg(long, default_value_t = 1000)]
    steps: u64,
    /// Stop after this step (checkpoint saved) without changing the --steps schedule.
    #[arg(long)]
    stop_at: Option<u64>,
    #[arg(long, default_value_t = 4)]
    batch_size: usize,
    #[arg(long, default_value_t = 1e-4)]
    lr: f64,
    #[arg(long)]
    init_backbone: Option<PathBuf>,
    /// Start from the weights of an earlier run or checkpoint (its model.safetensors): every tensor is
    /// copied; layers the file lacks keep their initialisation (fine-tuning after a layer was added);
    /// a tensor the network does not have is refused. A fresh schedule and optimiser start at step 0.
    #[arg(long)]
    init_weights: Option<PathBuf>,
    /// Continue the run in --out.
    #[arg(long)]
    resume: bool,
    #[arg(long, default_value_t = 200)]
    checkpoint_every: u64,
    #[arg(long, default_value_t = 10)]
    log_every: u64,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    #[arg(long, default_value_t = 5)]
    max_patches: usize,
    /// Warm-up steps of the learning rate.
    #[arg(long)]
    warmup_steps: Option<u64>,
    /// Weight of the Dice loss on decoded masks (0: off, as in stages 1-4 of the recipe). Give it again
    /// with --resume: the loss weights come from the command line.
    #[arg(long, default_value_t = 0.0)]
    mask_dice: f64,
    /// A ModelConfig JSON file to train instead of the preset (experiments).
    #[arg(long)]
    model_config: Option<PathBuf>,
    /// Add the mask refinement head (`model::mask_refine`, default sizes) to the model.
    #[arg(long)]
    mask_refine: bool,
    /// Train only the variables under this prefix on their own loss (`mask_refine`).
    #[arg(long)]
    train_only: Option<String>,
}

#[derive(clap::Args)]
struct ExportArgs {
    #[arg(long)]
    run: PathBuf,
    #[arg(long, default_value = DEFAULT_MODEL_DIR)]
    out: PathBuf,
    /// f16 or f32.
    #[arg(long, default_value = "f16")]
    dtype: String,
}

#[derive(clap::Args)]
struct EvalArgs {
    #[arg(long, default_value = DEFAULT_MODEL_DIR)]
    model: PathBuf,
    #[arg(long)]
    data: PathBuf,
    /// Patch counts to evaluate with, e.g. 1,5.
    #[arg(long, value_delimiter = ',', default_value = "1,5")]
    patches: Vec<usize>,
    #[arg(long, default_value = "eval_report.json")]
    out: PathBuf,
    /// Evaluate only the first N images.
    #[arg(long)]
    limit: Option<usize>,
    /// Soft-mask level at which a pixel is object instead of the checkpoint's (`--write-threshold`
    /// stores the level used).
    #[arg(long)]
    mask_threshold: Option<f32>,
    /// Mask NMS IoU threshold (1 keeps every detection).
    #[arg(long, default_value_t = skupatch::postprocess::DEFAULT_NMS_IOU)]
    nms_iou: f32,
    /// Score rule instead of the checkpoint's.
    #[arg(long, value_enum)]
    score: Option<skupatch::model::config::ScoreRule>,
    /// Two-stage selection IoU instead of the checkpoint's (1: plain top-K).
    #[arg(long, value_parser = skupatch::config::parse_unit_interval)]
    selection_nms: Option<f32>,
    /// Queries per item the mask refinement head refines, instead of the checkpoint's (0: none, DCT
    /// masks only; models without the head ignore it).
    #[arg(long)]
    refine_top: Option<usize>,
    /// Colour re-scoring's chromaticity radius instead of the checkpoint's (turns it on with the
    /// default power for a head that has palette inputs).
    #[arg(long)]
    colour_radius: Option<f32>,
    /// Colour re-scoring's exponent instead of the checkpoint's (0: off, the class scores alone).
    #[arg(long)]
    colour_power: Option<f32>,
    /// Colour re-scoring's exponent on the palette coverage instead of the checkpoint's (0: unused).
    #[arg(long)]
    coverage_power: Option<f32>,
    /// Cross-SKU arbitration: mask IoU above which two SKUs' instances are one item.
    #[arg(long, default_value_t = skupatch::arbitration::CrossSkuConfig::default().iou)]
    cross_sku_iou: f32,
    /// Cross-SKU arbitration: score factor of the weaker claim (1: off, each SKU on its own).
    #[arg(long, default_value_t = skupatch::arbitration::CrossSkuConfig::default().factor)]
    cross_sku_factor: f32,
    /// Folder to write each run's detections to (COCO results JSON, `detections_<N>patches.json`).
    #[arg(long)]
    detections: Option<PathBuf>,
    /// Store the measured operating threshold (best F1 at mask IoU 0.5, all images, the largest
    /// patch count) as `score_threshold` in the model's config.json: the service's default cut; and
    /// the mask threshold the run used as `mask_threshold`.
    #[arg(long)]
    write_threshold: bool,
    /// Also run every scene mirrored left-right and merge the two views (test-time mirroring, twice
    /// the network's work; the service's `SegmentRequest.mirror`)
    #[arg(long)]
    mirror: bool,
}

fn init_logging(format: LogFormat) {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    let builder = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr);
    match format {
        LogFormat::Json => builder.json().init(),
        LogFormat::Text => builder.init(),
    }
}

fn main() -> Result<()> {
    skupatch::cpu_tuning::tune_process();
    let cli = Cli::parse();
    match cli.command {
        Command::Serve(cfg) => {
            init_logging(cfg.log_format);
            serve(cfg)
        }
        Command::Segment(a) => {
            init_logging(LogFormat::Text);
            segment(a)
        }
        Command::Synth(a) => {
            init_logging(LogFormat::Text);
            synth(a)
        }
        Command::Train(a) => {
            init_logging(LogFormat::Text);
            train(a)
        }
        Command::Export(a) => {
            let dtype = match a.dtype.as_str() {
                "f16" => candle_core::DType::F16,
                "f32" => candle_core::DType::F32,
                other => anyhow::bail!("--dtype {other:?}: use f16 or f32"),
            };
            let id = skupatch::train::export(&a.run, &a.out, dtype)?;
            println!(
                "exported {} -> {} (model id {id})",
                a.run.display(),
                a.out.display()
            );
            Ok(())
        }
        Command::Eval(a) => {
            init_logging(LogFormat::Text);
            eval(a)
        }
    }
}

fn serve(cfg: ServeConfig) -> Result<()> {
    let rt = skupatch::api::runtime()?;
    let result = rt.block_on(async move {
        if let Some(addr) = cfg.metrics_listen {
            skupatch::api::install_metrics(addr)?;
            tracing::info!(%addr, "metrics on /metrics");
        }
        let server = skupatch::api::start(cfg, skupatch::api::shutdown_signal()).await?;
        server.wait().await
    });
    // Dropping a runtime waits for every blocking task; a call cut off by the shutdown grace period
    // must not hold the exit up.
    rt.shutdown_timeout(std::time::Duration::from_secs(2));
    result
}

fn segment(a: SegmentArgs) -> Result<()> {
    let pipeline = skupatch::pipeline::Pipeline::load(&a.model)?;
    let ds_patches = skupatch::dataset::list_images(&a.patches)?;
    anyhow::ensure!(
        !ds_patches.is_empty(),
        "no PNG/JPEG patches in {}",
        a.patches.display()
    );
    let patches = ds_patches
        .iter()
        .map(|p| {
            Ok(image::open(p)
                .with_context(|| format!("reading {}", p.display()))?
                .to_rgb8())
        })
        .collect::<Result<Vec<_>>>()?;
    let scene = image::open(&a.image)
        .with_context(|| format!("reading {}", a.image.display()))?
        .to_rgb8();
    let t = std::time::Instant::now();
    let emb = pipeline.embed_patches(&patches)?;
    let defaults = pipeline.postprocess_defaults();
    let pp = skupatch::postprocess::PostprocessConfig {
        score_threshold: a.score_threshold.unwrap_or(defaults.score_threshold),
        max_instances: a.max_instances,
        ..defaults
    };
    let instances = pipeline.segment(&scene, &[&emb], &pp, a.mirror)?.remove(0);
    let ms = t.elapsed().as_secs_f64() * 1e3;
    let json =
        skupatch::pipeline::response_json(&a.sku_id, &instances, &scene, pipeline.model_id());
    std::fs::write(&a.out, serde_json::to_string_pretty(&json)?)?;
    if let Some(path) = &a.overlay {
        skupatch::pipeline::overlay(&scene, &instances).save(path)?;
    }
    println!(
        "{} instances of {} in {} ({ms:.0} ms) -> {}",
        instances.len(),
        a.sku_id,
        a.image.display(),
        a.out.display()
    );
    Ok(())
}

fn synth(a: SynthArgs) -> Result<()> {
    let cfg = skupatch::synth::SynthConfig {
        out_dir: a.out,
        scenes: a.scenes,
        skus: a.skus,
        patches_per_sku: a.patches_per_sku,
        seed: a.seed,
        split: a.split.parse()?,
        width: a.width,
        height: a.height,
        hard_fraction: a.hard_fraction,
        camouflage_fraction: a.camouflage_fraction,
        photos_dir: a.photos,
        art_dir: a.art_dir,
        art_share: a.art_share,
        realism: a.realism,
        grayscale_fraction: a.grayscale_fraction,
        ..Default::default()
    };
    let t = std::time::Instant::now();
    let s = skupatch::synth::generate(&cfg)?;
    println!(
        "wrote {} images, {} annotations, {} SKUs to {} in {:.1} s",
        s.images,
        s.annotations,
        s.skus,
        cfg.out_dir.display(),
        t.elapsed().as_secs_f64()
    );
    Ok(())
}

fn train(a: TrainArgs) -> Result<()> {
    let mut cfg = skupatch::train::TrainConfig::new(&a.preset, &a.data, &a.out);
    cfg.steps = a.steps;
    cfg.stop_at = a.stop_at;
    cfg.batch_size = a.batch_size;
    cfg.lr = a.lr;
    cfg.init_backbone = a.init_backbone;
    cfg.init_weights = a.init_weights;
    cfg.resume = a.resume;
    cfg.checkpoint_every = a.checkpoint_every;
    cfg.log_every = a.log_every;
    cfg.seed = a.seed;
    cfg.max_patches = a.max_patches;
    if let Some(w) = a.warmup_steps {
        cfg.warmup_steps = w;
    }
    cfg.loss.mask_dice = a.mask_dice;
    if let Some(path) = &a.model_config {
        let text =
            std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
        cfg.model = Some(
            serde_json::from_str(&text).with_context(|| format!("parsing {}", path.display()))?,
        );
    }
    if a.mask_refine {
        let mut m = cfg.model_config()?;
        m.mask_refine.get_or_insert_with(Default::default);
        cfg.model = Some(m);
    }
    cfg.train_only = a.train_only;
    let summary = skupatch::train::train(&cfg)?;
    println!("{}", serde_json::to_string_pretty(&summary)?);
    Ok(())
}

/// `eval --write-threshold`: the operating point of the largest patch count, all images, masks.
fn write_operating_threshold(
    model_dir: &std::path::Path,
    report: &skupatch::eval::EvalReport,
    mask_threshold: f32,
) -> Result<()> {
    let (patches, op) = report
        .by_patches
        .iter()
        .filter_map(|(n, subsets)| {
            Some((
                n.parse::<usize>().ok()?,
                subsets.get(skupatch::eval::ALL)?.segm.operating?,
            ))
        })
        .max_by_key(|(n, _)| *n)
        .context("--write-threshold: the report has no operating point (no ground truth?)")?;
    let path = model_dir.join(skupatch::model::checkpoint::CONFIG_FILE);
    let mut cfg: skupatch::model::config::ModelConfig = serde_json::from_slice(
        &std::fs::read(&path).with_context(|| format!("reading {}", path.display()))?,
    )
    .with_context(|| format!("parsing {}", path.display()))?;
    cfg.score_threshold = Some(op.score_threshold as f32);
    cfg.mask_threshold = Some(mask_threshold);
    std::fs::write(&path, serde_json::to_vec_pretty(&cfg)?)
        .with_context(|| format!("writing {}", path.display()))?;
    eprintln!(
        "{}: score_threshold {:.4}, mask_threshold {mask_threshold} ({patches} patches: precision {:.3}, recall {:.3}, F1 {:.3} at mask IoU 0.5)",
        path.display(),
        op.score_threshold,
        op.precision,
        op.recall,
        op.f1
    );
    Ok(())
}

fn eval(a: EvalArgs) -> Result<()> {
    let mut pipeline = skupatch::pipeline::Pipeline::load(&a.model)?;
    if let Some(rule) = a.score {
        pipeline.set_score_rule(rule);
    }
    if let Some(iou) = a.selection_nms {
        pipeline.set_selection_nms(iou);
    }
    if let Some(top) = a.refine_top {
        pipeline.set_refine_top(top);
    }
    if a.colour_radius.is_some() || a.colour_power.is_some() || a.coverage_power.is_some() {
        let mut c = pipeline
            .config()
            .mask_refine
            .and_then(|r| r.colour_rescore)
            .unwrap_or_default();
        c.chroma_radius = a.colour_radius.unwrap_or(c.chroma_radius);
        c.power = a.colour_power.unwrap_or(c.power);
        c.coverage_power = a.coverage_power.unwrap_or(c.coverage_power);
        c.validate().map_err(anyhow::Error::msg)?;
        pipeline.set_colour_rescore((c.power > 0.0 || c.coverage_power > 0.0).then_some(c));
    }
    let mask_threshold = a
        .mask_threshold
        .unwrap_or_else(|| pipeline.config().default_mask_threshold());
    skupatch::model::config::check_mask_threshold(mask_threshold).map_err(anyhow::Error::msg)?;
    let cross_sku = skupatch::arbitration::CrossSkuConfig {
        iou: a.cross_sku_iou,
        factor: a.cross_sku_factor,
    };
    cross_sku.validate().map_err(anyhow::Error::msg)?;
    let report = skupatch::eval::predict::evaluate_model(
        &pipeline,
        &skupatch::eval::predict::PredictConfig {
            data_dir: a.data,
            patch_counts: a.patches,
            limit: a.limit,
            nms_iou: (a.nms_iou < 1.0).then_some(a.nms_iou),
            mask_threshold,
            // Factor 1 changes nothing (`arbitrate` returns at once).
            cross_sku: Some(cross_sku),
            detections_dir: a.detections,
            mirror: a.mirror,
        },
    )?;
    report.save_json(&a.out)?;
    if a.write_threshold {
        write_operating_threshold(&a.model, &report, mask_threshold)?;
    }
    println!("{}", report.to_json_pretty()?);
    Ok(())
}
