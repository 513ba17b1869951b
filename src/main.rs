//! `skupatch`: serve | segment | synth | train | export | eval | registry.

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::{Parser, Subcommand};

use skupatch::config::{LogFormat, ServeConfig, DEFAULT_MODEL_DIR};
use skupatch::inference::config::InferenceConfig;
use skupatch::train::{self, TrainConfig};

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
    Segment(skupatch::inference::offline::SegmentArgs),
    /// Write a synthetic auto-store dataset (COCO + patches).
    Synth(SynthArgs),
    /// Train the network on a dataset directory.
    Train(TrainArgs),
    /// Turn a training run into a shippable checkpoint (f16 safetensors + config).
    Export(ExportArgs),
    /// COCO-style evaluation of a checkpoint on a dataset directory.
    Eval(skupatch::eval::command::EvalArgs),
    /// Back up and restore the SKU registry: export, import, verify, backup (docs/RELIABILITY.md).
    Registry(skupatch::store::backup::RegistryArgs),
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
    /// Share of hard scenes whose items are dropped into one to three heaps (many lie partly under
    /// others) instead of spread over the floor; 0 leaves scenes exactly as before the option.
    #[arg(long, default_value_t = 0.0)]
    heap_fraction: f32,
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
    #[arg(long, default_value_t = train::DEFAULT_STEPS)]
    steps: u64,
    /// Stop after this step (checkpoint saved) without changing the --steps schedule.
    #[arg(long)]
    stop_at: Option<u64>,
    #[arg(long, default_value_t = train::DEFAULT_BATCH_SIZE)]
    batch_size: usize,
    #[arg(long, default_value_t = train::DEFAULT_LR)]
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
    /// Save a checkpoint every this many steps (0: only at the end).
    #[arg(long, default_value_t = train::DEFAULT_CHECKPOINT_EVERY)]
    checkpoint_every: u64,
    #[arg(long, default_value_t = train::DEFAULT_LOG_EVERY)]
    log_every: u64,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    #[arg(long, default_value_t = train::DEFAULT_MAX_PATCHES)]
    max_patches: usize,
    /// Warm-up steps of the learning rate.
    #[arg(long)]
    warmup_steps: Option<u64>,
    /// Weight of the Dice loss on decoded masks (0: off, as in stages 1-4 of the recipe). Give it again
    /// with --resume: the loss weights come from the command line.
    #[arg(long, default_value_t = 0.0)]
    mask_dice: f64,
    /// A monochrome scene's patches shown grey, as the service shows them (off: the photos as
    /// rendered).
    #[arg(long)]
    luma_patches_for_monochrome: bool,
    /// IoU-aware class targets: a matched query's target is its box IoU to this power (0: hard
    /// targets of 1). Give it again with --resume.
    #[arg(long, default_value_t = 0.0)]
    class_iou_power: f64,
    /// With --class-iou-power: the target also takes the decoded mask's IoU with the instance's mask
    /// (needs --mask-dice above 0). Give it again with --resume.
    #[arg(long)]
    class_mask_iou: bool,
    /// A ModelConfig JSON file to train instead of the preset (experiments).
    #[arg(long)]
    model_config: Option<PathBuf>,
    /// Add the mask refinement head (`model::mask_refine`, default sizes) to the model.
    #[arg(long)]
    mask_refine: bool,
    /// Train only the variables under this prefix on their own loss (`mask_refine`).
    #[arg(long)]
    train_only: Option<String>,
    /// Forward and backward the whole batch as one pass, as runs before split batches did (default:
    /// two halves side by side, gradients averaged).
    #[arg(long)]
    single_pass: bool,
}

#[derive(clap::Args)]
struct ExportArgs {
    /// The run to export; given more than once, the runs' weights are averaged (one architecture;
    /// the first run's config and operating point).
    #[arg(long, required = true)]
    run: Vec<PathBuf>,
    #[arg(long, default_value = DEFAULT_MODEL_DIR)]
    out: PathBuf,
    /// f16 or f32.
    #[arg(long, default_value = "f16")]
    dtype: String,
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
    let cli = Cli::parse();
    let threads = match &cli.command {
        Command::Serve(cfg) => cfg.threads,
        _ => 0,
    };
    // Still one thread and no tensor work yet: the thread counts are read once, on first use.
    skupatch::cpu_tuning::tune_process(threads);
    match cli.command {
        Command::Serve(cfg) => {
            init_logging(cfg.log_format);
            serve(cfg)
        }
        Command::Segment(a) => {
            init_logging(LogFormat::Text);
            println!("{}", skupatch::inference::offline::run(&a)?);
            Ok(())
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
            let runs: Vec<&std::path::Path> = a.run.iter().map(|p| p.as_path()).collect();
            let id = skupatch::train::export(&runs, &a.out, dtype)?;
            let names: Vec<String> = a.run.iter().map(|p| p.display().to_string()).collect();
            println!(
                "exported {} -> {} (model id {id})",
                names.join(" + "),
                a.out.display()
            );
            Ok(())
        }
        Command::Eval(a) => {
            init_logging(LogFormat::Text);
            let report = skupatch::eval::command::run(a)?;
            println!("{}", report.to_json_pretty()?);
            Ok(())
        }
        Command::Registry(a) => skupatch::store::backup::run(a),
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
        heap_fraction: a.heap_fraction,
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
    let summary = train::train(&train_config(a)?)?;
    println!("{}", serde_json::to_string_pretty(&summary)?);
    Ok(())
}

fn train_config(a: TrainArgs) -> Result<TrainConfig> {
    let mut cfg = TrainConfig::new(&a.preset, &a.data, &a.out);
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
    cfg.loss.class_iou_power = a.class_iou_power;
    cfg.loss.class_mask_iou = a.class_mask_iou;
    cfg.luma_patches_for_monochrome = a.luma_patches_for_monochrome;
    if let Some(path) = &a.model_config {
        let text = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
        let parse = || format!("parsing {}", path.display());
        cfg.model = Some(serde_json::from_slice(&text).with_context(parse)?);
        // A recipe file carries the operating point its stage trained at beside the architecture.
        cfg.inference = Some(InferenceConfig::from_legacy_json(&text).with_context(parse)?);
    }
    if a.mask_refine {
        let mut m = cfg.model_config()?;
        if m.mask_refine.is_none() {
            m.mask_refine = Some(Default::default());
            let defaults = InferenceConfig::for_model(&m);
            let inference = cfg.inference.get_or_insert_with(|| defaults.clone());
            inference.refine_top = defaults.refine_top;
            inference.colour_rescore = defaults.colour_rescore;
        }
        cfg.model = Some(m);
    }
    cfg.train_only = a.train_only;
    cfg.split_batch = !a.single_pass;
    Ok(cfg)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn train_flag_defaults_are_train_config_defaults() {
        let cli = Cli::parse_from(["skupatch", "train", "--data", "d", "--out", "o"]);
        let Command::Train(args) = cli.command else {
            panic!("not the train command");
        };
        let from_flags = serde_json::to_value(train_config(args).unwrap()).unwrap();
        let library =
            serde_json::to_value(TrainConfig::new("cpu", "d".as_ref(), "o".as_ref())).unwrap();
        assert_eq!(from_flags, library);
    }
}
