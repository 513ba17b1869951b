//! Training of the SKU-Patch network on the dataset format of `crate::dataset` (`skupatch train`).
//!
//! `matcher` (Hungarian, matching cost), `loss` (focal + L1 + GIoU + mask vector, auxiliary layers),
//! `boxes` (box geometry), `optim` (AdamW with groups, clipping, schedule), `data` (sampling,
//! augmentation, prefetch). A run directory holds `config.json` + `model.safetensors` (f32, loadable
//! by `model::checkpoint::load`), `optimizer.safetensors` (AdamW moments) and `train_state.json`.

pub mod averaging;
pub mod boxes;
pub mod data;
pub mod loss;
pub mod matcher;
pub mod optim;
pub mod refine_loss;

use std::collections::HashMap;
use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use anyhow::{bail, ensure, Context, Result};
use candle_core::backprop::GradStore;
use candle_core::{DType, Device, Tensor, Var};
use candle_nn::{VarBuilder, VarMap};
use serde::{Deserialize, Serialize};

use crate::inference::config::InferenceConfig;
use crate::model::checkpoint;
use crate::model::config::ModelConfig;
use crate::model::dct::MaskCodec;
use crate::model::net::{PatchEmbedding, SkuPatchNet};
use data::{AugmentConfig, Batch, DataConfig, Prefetcher, TrainData};
use loss::{criterion, LayerPreds, LossConfig, LossParts};
use optim::{clip_factor, global_grad_norm, AdamW, AdamWConfig, LrSchedule, ParamGroup};
use refine_loss::refine_loss;

/// Prefix of the trunk's variables (the network builds it under `vb.pp("backbone")`).
pub const BACKBONE_PREFIX: &str = "backbone.";
pub const STATE_FILE: &str = "train_state.json";
pub const OPTIMIZER_FILE: &str = "optimizer.safetensors";

/// Defaults of [`TrainConfig::new`] that `skupatch train`'s flags share.
pub const DEFAULT_STEPS: u64 = 1000;
pub const DEFAULT_BATCH_SIZE: usize = 4;
pub const DEFAULT_LR: f64 = 1e-4;
pub const DEFAULT_CHECKPOINT_EVERY: u64 = 200;
pub const DEFAULT_LOG_EVERY: u64 = 10;
pub const DEFAULT_MAX_PATCHES: usize = 5;

/// Everything a run needs; serialised into `train_state.json`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct TrainConfig {
    /// Model preset (`ModelConfig::preset`), unless `model` is given.
    pub preset: String,
    /// Explicit model config (tests, experiments); overrides `preset`.
    #[serde(default)]
    pub model: Option<ModelConfig>,
    /// The operating point the run's forward passes use (two-stage selection, refined queries) and
    /// its checkpoints carry; `None`: [`InferenceConfig::for_model`].
    #[serde(default)]
    pub inference: Option<InferenceConfig>,
    pub data_dir: PathBuf,
    pub out_dir: PathBuf,
    /// Total steps of the run (a resumed run stops at the same total).
    pub steps: u64,
    /// Stop (and save) after this step, keeping the schedule of `steps` (a stage cut short on purpose).
    #[serde(default)]
    pub stop_at: Option<u64>,
    pub batch_size: usize,
    /// Peak learning rate of the new layers.
    pub lr: f64,
    /// Trunk learning rate relative to `lr` (used only when the model config trains the trunk).
    pub backbone_lr_mult: f64,
    pub weight_decay: f64,
    /// Max global gradient norm; 0 disables clipping.
    pub grad_clip: f64,
    pub warmup_steps: u64,
    /// Cosine decay ends at `lr * min_lr_factor`.
    pub min_lr_factor: f64,
    /// Pretrained trunk (safetensors, original names) copied under `backbone.`.
    pub init_backbone: Option<PathBuf>,
    /// Weights of an earlier run (safetensors, network names) copied over the initialisation; tensors
    /// the network does not have are refused (unused trunk tensors excepted), ones the file lacks keep
    /// their initial values.
    #[serde(default)]
    pub init_weights: Option<PathBuf>,
    /// Train only the variables under this prefix, on their own loss; the rest of the network stays as
    /// loaded. Only `mask_refine` (the refinement head, whose inputs are detached) can be trained alone.
    #[serde(default)]
    pub train_only: Option<String>,
    /// Continue from `out_dir` when it holds a checkpoint.
    pub resume: bool,
    /// Save every this many steps (0: only at the end).
    pub checkpoint_every: u64,
    /// Log a line every this many steps (0: silent).
    pub log_every: u64,
    pub seed: u64,
    /// Up to this many patches per sample (a random 1..=N).
    pub max_patches: usize,
    pub negative_fraction: f64,
    pub augment: AugmentConfig,
    pub loss: LossConfig,
    /// Batches prepared ahead by the data thread.
    pub prefetch: usize,
    /// A batch of two or more samples goes forward and backward as two halves side by side, their
    /// gradients averaged by sample count: both cores busy where one pass keeps fewer. Absent in run
    /// states from before it: off, so such runs resume as they started.
    #[serde(default)]
    pub split_batch: bool,
    /// Grey patches for monochrome scenes ([`DataConfig::luma_patches_for_monochrome`]).
    #[serde(default)]
    pub luma_patches_for_monochrome: bool,
}

impl TrainConfig {
    /// Defaults for a preset: lr 1e-4, batch 4, AdamW wd 1e-4, clip 0.1, 5% warmup.
    pub fn new(preset: &str, data_dir: &Path, out_dir: &Path) -> Self {
        Self {
            preset: preset.into(),
            model: None,
            inference: None,
            data_dir: data_dir.into(),
            out_dir: out_dir.into(),
            steps: DEFAULT_STEPS,
            stop_at: None,
            batch_size: DEFAULT_BATCH_SIZE,
            lr: DEFAULT_LR,
            backbone_lr_mult: 0.1,
            weight_decay: 1e-4,
            grad_clip: 0.1,
            warmup_steps: 50,
            min_lr_factor: 0.1,
            init_backbone: None,
            init_weights: None,
            train_only: None,
            resume: false,
            checkpoint_every: DEFAULT_CHECKPOINT_EVERY,
            log_every: DEFAULT_LOG_EVERY,
            seed: 0,
            max_patches: DEFAULT_MAX_PATCHES,
            negative_fraction: 0.1,
            augment: AugmentConfig::default(),
            loss: LossConfig::default(),
            prefetch: 2,
            split_batch: true,
            luma_patches_for_monochrome: false,
        }
    }

    pub fn model_config(&self) -> Result<ModelConfig> {
        match &self.model {
            Some(m) => Ok(m.clone()),
            None => ModelConfig::preset(&self.preset)
                .with_context(|| format!("unknown model preset {:?}", self.preset)),
        }
    }

    fn validate(&self) -> Result<()> {
        ensure!(self.batch_size >= 1, "batch_size must be at least 1");
        ensure!(self.steps >= 1, "steps must be at least 1");
        ensure!(self.lr > 0.0 && self.lr.is_finite(), "lr must be positive");
        ensure!(self.max_patches >= 1, "max_patches must be at least 1");
        ensure!(
            (0.0..=1.0).contains(&self.negative_fraction),
            "negative_fraction must be in [0, 1]"
        );
        ensure!(
            self.loss.mask_dice >= 0.0 && self.loss.mask_dice.is_finite(),
            "the mask Dice weight must be non-negative"
        );
        ensure!(
            self.loss.class_iou_power >= 0.0 && self.loss.class_iou_power.is_finite(),
            "the class IoU power must be non-negative"
        );
        ensure!(
            !self.loss.class_mask_iou
                || (self.loss.class_iou_power > 0.0 && self.loss.mask_dice > 0.0),
            "mask-IoU class targets need a class IoU power and the mask Dice term (--mask-dice)"
        );
        ensure!(
            self.loss.mask_refine >= 0.0 && self.loss.mask_refine.is_finite(),
            "the mask refinement weight must be non-negative"
        );
        if let Some(p) = &self.train_only {
            ensure!(
                p == crate::model::mask_refine::PREFIX,
                "--train-only {p:?}: only {:?} can be trained alone",
                crate::model::mask_refine::PREFIX
            );
        }
        Ok(())
    }
}

/// Loss terms of one step (final decoder layer's parts, weighted total over all layers).
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq)]
pub struct LossRecord {
    pub step: u64,
    pub total: f32,
    pub class: f32,
    pub bbox_l1: f32,
    pub giou: f32,
    pub mask: f32,
    /// Dice loss of the final layer's decoded masks (0 when off).
    #[serde(default)]
    pub mask_dice: f32,
    /// Weighted two-stage proposal loss.
    #[serde(default)]
    pub proposal: f32,
    /// Mask refinement loss (BCE + Dice; 0 without the head).
    #[serde(default)]
    pub mask_refine: f32,
    pub grad_norm: f32,
    pub lr: f32,
    /// Wall time of the step, and of its forward pass + loss and its backward pass.
    pub secs: f32,
    #[serde(default)]
    pub forward_secs: f32,
    #[serde(default)]
    pub backward_secs: f32,
}

/// `train_state.json`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct TrainState {
    /// Steps completed.
    pub step: u64,
    /// Batch RNG: the stream of step `s` is `data::step_rng(seed, s)`, so `(seed, step)` is its state.
    pub seed: u64,
    pub config: TrainConfig,
    pub history: Vec<LossRecord>,
}

/// What [`train`] returns.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct TrainSummary {
    pub start_step: u64,
    pub final_step: u64,
    pub steps_run: u64,
    /// Mean wall time per step, the first (warm-up) step of this session excluded when possible.
    pub secs_per_step: f64,
    /// Mean total loss over the first and last `log_every` (at least 1) steps of the history.
    pub first_loss: f32,
    pub last_loss: f32,
    pub trainable_params: usize,
    pub backbone_tensors_loaded: usize,
    pub history: Vec<LossRecord>,
}

/// The network with its variables and optimiser.
pub struct Trainer {
    cfg: TrainConfig,
    model_cfg: ModelConfig,
    inference: InferenceConfig,
    varmap: VarMap,
    net: SkuPatchNet,
    opt: AdamW,
    schedule: LrSchedule,
    step: u64,
    history: Vec<LossRecord>,
    backbone_loaded: usize,
    /// The mask codec's decoder matrix `[M, R*R]`, built when the Dice term is on.
    mask_basis: Option<Tensor>,
}

impl Trainer {
    /// Builds the network; with `cfg.resume` and a checkpoint in `out_dir`, restores weights, moments
    /// and step, otherwise initialises the trunk from `init_backbone` (when given).
    pub fn new(cfg: TrainConfig) -> Result<Self> {
        cfg.validate()?;
        let device = Device::Cpu;
        let varmap = VarMap::new();
        let state_path = cfg.out_dir.join(STATE_FILE);
        let resuming = cfg.resume && state_path.exists();
        let (model_cfg, state) = if resuming {
            let text = std::fs::read_to_string(&state_path)
                .with_context(|| format!("reading {}", state_path.display()))?;
            let state: TrainState = serde_json::from_str(&text)
                .with_context(|| format!("parsing {}", state_path.display()))?;
            (checkpoint::read_config(&cfg.out_dir)?, Some(state))
        } else {
            (cfg.model_config()?, None)
        };
        let inference = match (&cfg.inference, resuming) {
            (_, true) => InferenceConfig::load(&cfg.out_dir)?,
            (Some(i), false) => i.clone(),
            (None, false) => InferenceConfig::for_model(&model_cfg),
        };
        inference.validate().map_err(anyhow::Error::msg)?;
        // Weights must be in the VarMap before the network is built: the trunk folds batch norms at
        // construction, so values set afterwards would never reach it.
        let mut backbone_loaded = 0;
        if resuming {
            let path = cfg.out_dir.join(checkpoint::WEIGHTS_FILE);
            let n = preload(&varmap, &path, "", &device)?;
            ensure!(n > 0, "{} holds no tensors", path.display());
        } else {
            if let Some(p) = &cfg.init_backbone {
                backbone_loaded = preload(&varmap, p, BACKBONE_PREFIX, &device)?;
                ensure!(backbone_loaded > 0, "{} holds no tensors", p.display());
            }
            if let Some(p) = &cfg.init_weights {
                let tensors = load_tensors(p, &device)?;
                check_init_weights(p, &tensors, &model_cfg, &device)?;
                let n = insert_vars(&varmap, tensors, "")?;
                ensure!(n > 0, "{} holds no tensors", p.display());
            }
        }
        let vb = VarBuilder::from_varmap(&varmap, DType::F32, &device);
        let mut net = SkuPatchNet::new(&model_cfg, vb.clone()).context("building the network")?;
        if !resuming
            && cfg.init_backbone.is_none()
            && cfg.init_weights.is_none()
            && init_random_trunk(&varmap)? > 0
        {
            // The trunk folded its (zero) weights at construction: rebuild it on the random ones.
            net = SkuPatchNet::new(&model_cfg, vb).context("building the network")?;
        }
        if cfg.train_only.is_some() {
            ensure!(
                model_cfg.mask_refine.is_some(),
                "--train-only mask_refine: the model has no refinement head (add --mask-refine)"
            );
        }
        let groups = param_groups(
            &varmap,
            &model_cfg,
            cfg.backbone_lr_mult,
            cfg.train_only.as_deref(),
        );
        ensure!(
            groups.iter().any(|g| !g.vars.is_empty()),
            "the network has no trainable variables"
        );
        let opt_cfg = AdamWConfig {
            weight_decay: cfg.weight_decay,
            ..AdamWConfig::default()
        };
        let mut opt = AdamW::new(groups, opt_cfg)?;
        let schedule = LrSchedule {
            base: cfg.lr,
            warmup: cfg.warmup_steps,
            total: cfg.steps,
            min_factor: cfg.min_lr_factor,
        };
        let (step, history) = match state {
            Some(s) => {
                let opt_path = cfg.out_dir.join(OPTIMIZER_FILE);
                if opt_path.exists() {
                    let moments = candle_core::safetensors::load(&opt_path, &device)
                        .with_context(|| format!("reading {}", opt_path.display()))?;
                    opt.load_state(&moments)?;
                }
                (s.step, s.history)
            }
            None => (0, Vec::new()),
        };
        let mask_basis = if cfg.loss.mask_dice > 0.0 {
            let codec = MaskCodec::new(model_cfg.mask);
            let c = codec.config();
            Some(Tensor::from_vec(
                codec.basis(),
                (c.coefficients, c.resolution * c.resolution),
                &device,
            )?)
        } else {
            None
        };
        Ok(Self {
            cfg,
            model_cfg,
            inference,
            varmap,
            net,
            opt,
            schedule,
            step,
            history,
            backbone_loaded,
            mask_basis,
        })
    }

    pub fn config(&self) -> &TrainConfig {
        &self.cfg
    }

    pub fn model_config(&self) -> &ModelConfig {
        &self.model_cfg
    }

    pub fn net(&self) -> &SkuPatchNet {
        &self.net
    }

    pub fn varmap(&self) -> &VarMap {
        &self.varmap
    }

    /// Steps completed.
    pub fn step(&self) -> u64 {
        self.step
    }

    pub fn history(&self) -> &[LossRecord] {
        &self.history
    }

    /// Trunk tensors copied from `init_backbone`.
    pub fn backbone_tensors_loaded(&self) -> usize {
        self.backbone_loaded
    }

    /// The optimised variables, by name.
    pub fn trainable_vars(&self) -> Vec<(String, Var)> {
        self.opt
            .vars()
            .map(|(n, v)| (n.to_string(), v.clone()))
            .collect()
    }

    pub fn trainable_params(&self) -> usize {
        self.opt.num_params()
    }

    /// Data settings matching this model (canvas, patch size, codec) and the run's sampling options.
    pub fn data_config(&self) -> DataConfig {
        DataConfig {
            canvas: self.model_cfg.canvas,
            patch_size: self.model_cfg.patch_size,
            max_patches: self.cfg.max_patches,
            negative_fraction: self.cfg.negative_fraction,
            mask: self.model_cfg.mask,
            augment: self.cfg.augment,
            luma_patches_for_monochrome: self.cfg.luma_patches_for_monochrome,
        }
    }

    /// Forward pass and loss of a batch.
    pub fn loss(&self, batch: &Batch) -> Result<LossParts> {
        // All patches of the batch go through the trunk in one call, then are fused per sample.
        let counts: Vec<usize> = batch
            .patches
            .iter()
            .map(|p| p.dim(0))
            .collect::<candle_core::Result<_>>()?;
        let all = Tensor::cat(&batch.patches, 0)?;
        let mut each = self.net.embed_each(&all)?.into_iter();
        let mut fused: Vec<PatchEmbedding> = Vec::with_capacity(counts.len());
        for n in counts {
            let mine: Vec<PatchEmbedding> = each.by_ref().take(n).collect();
            fused.push(self.net.fuse(&mine)?);
        }
        let refs: Vec<&PatchEmbedding> = fused.iter().collect();
        let preds = self
            .net
            .forward(&batch.images, &refs, &self.inference.forward_options())?;
        let mut layers = vec![LayerPreds {
            logits: &preds.logits,
            boxes: &preds.boxes,
            masks: &preds.masks,
        }];
        layers.extend(preds.aux.iter().map(|a| LayerPreds {
            logits: &a.logits,
            boxes: &a.boxes,
            masks: &a.masks,
        }));
        let mut parts = criterion(
            &layers,
            preds.proposals.as_ref(),
            &batch.targets,
            &self.cfg.loss,
            self.mask_basis.as_ref(),
        )?;
        if let Some(r) = preds
            .refined
            .as_ref()
            .filter(|_| self.cfg.loss.mask_refine > 0.0)
        {
            let rl = refine_loss(r, &batch.targets, self.cfg.loss.refine_min_iou)?;
            parts.mask_refine = rl.total.to_scalar()?;
            let weighted = (rl.total * self.cfg.loss.mask_refine)?;
            // Trained alone, the rest of the network's losses are reported but not back-propagated.
            parts.total = match self.cfg.train_only {
                Some(_) => weighted,
                None => (parts.total + weighted)?,
            };
        }
        Ok(parts)
    }

    /// Loss and gradients of a batch, without updating anything: in two halves side by side when the
    /// config splits batches ([`TrainConfig::split_batch`]).
    pub fn loss_and_grads(&self, batch: &Batch) -> Result<(LossParts, GradStore)> {
        let n = batch.targets.len();
        if !self.cfg.split_batch || n < 2 || rayon::current_num_threads() < 2 {
            let parts = self.loss(batch)?;
            let grads = parts.total.backward()?;
            return Ok((parts, grads));
        }
        let mid = n.div_ceil(2);
        let (first, second) = (batch.slice(0..mid)?, batch.slice(mid..n)?);
        let run = |b: &Batch| -> Result<(LossParts, GradStore)> {
            let parts = self.loss(b)?;
            let grads = parts.total.backward()?;
            Ok((parts, grads))
        };
        let (a, b) = rayon::join(|| run(&first), || run(&second));
        let ((pa, mut ga), (pb, gb)) = (a?, b?);
        let (wa, wb) = (mid as f64 / n as f64, (n - mid) as f64 / n as f64);
        for (_, var) in self.opt.vars() {
            let t = var.as_tensor();
            let merged = match (ga.remove(t), gb.get(t)) {
                (Some(x), Some(y)) => Some(((x * wa)? + (y * wb)?)?),
                (Some(x), None) => Some((x * wa)?),
                (None, Some(y)) => Some((y * wb)?),
                (None, None) => None,
            };
            if let Some(g) = merged {
                ga.insert(t, g);
            }
        }
        Ok((LossParts::weighted(&pa, wa, &pb, wb)?, ga))
    }

    /// One optimisation step on `batch`.
    pub fn train_step(&mut self, batch: &Batch) -> Result<LossRecord> {
        let t0 = Instant::now();
        let (parts, grads, forward_secs, backward_secs) = if self.cfg.split_batch {
            // Forward and backward overlap across the halves: only their sum is measured.
            let (parts, grads) = self.loss_and_grads(batch)?;
            (parts, grads, t0.elapsed().as_secs_f32(), 0.0)
        } else {
            let parts = self.loss(batch)?;
            let forward_secs = t0.elapsed().as_secs_f32();
            let grads = parts.total.backward()?;
            (
                parts,
                grads,
                forward_secs,
                t0.elapsed().as_secs_f32() - forward_secs,
            )
        };
        let total: f32 = parts.total.to_scalar()?;
        if !total.is_finite() {
            bail!("loss is {total} at step {}", self.step);
        }
        let norm = global_grad_norm(&grads, self.opt.vars().map(|(_, v)| v))?;
        if !norm.is_finite() {
            bail!("gradient norm is {norm} at step {}", self.step);
        }
        let lr = self.schedule.at(self.step);
        self.opt
            .step(&grads, lr, clip_factor(norm, self.cfg.grad_clip))?;
        self.step += 1;
        let rec = LossRecord {
            step: self.step,
            total,
            class: parts.class,
            bbox_l1: parts.bbox_l1,
            giou: parts.giou,
            mask: parts.mask,
            mask_dice: parts.mask_dice,
            mask_refine: parts.mask_refine,
            proposal: parts.proposal,
            grad_norm: norm as f32,
            lr: lr as f32,
            secs: t0.elapsed().as_secs_f32(),
            forward_secs,
            backward_secs,
        };
        self.history.push(rec);
        Ok(rec)
    }

    /// Writes the run directory: f32 checkpoint, optimiser moments, `train_state.json`.
    pub fn save(&self) -> Result<()> {
        let dir = &self.cfg.out_dir;
        checkpoint::save(dir, &self.varmap, &self.model_cfg, DType::F32)?;
        self.inference.save(dir)?;
        candle_core::safetensors::save(&self.opt.state()?, dir.join(OPTIMIZER_FILE))
            .with_context(|| format!("writing optimizer state in {}", dir.display()))?;
        let state = TrainState {
            step: self.step,
            seed: self.cfg.seed,
            config: self.cfg.clone(),
            history: self.history.clone(),
        };
        // Written last and atomically: a run directory with a state file is complete.
        let tmp = dir.join(format!("{STATE_FILE}.tmp"));
        std::fs::write(&tmp, serde_json::to_vec_pretty(&state)?)?;
        std::fs::rename(&tmp, dir.join(STATE_FILE))?;
        Ok(())
    }
}

/// Refuses `init_weights` tensors the network lacks or shapes differently: they would otherwise sit in
/// the VarMap as stray variables, trained and saved, and hide a wrong file. Unused trunk tensors (the
/// pretrained classifier that `init_backbone` also copies) are let through.
fn check_init_weights(
    path: &Path,
    tensors: &HashMap<String, Tensor>,
    model_cfg: &ModelConfig,
    device: &Device,
) -> Result<()> {
    let probe = VarMap::new();
    SkuPatchNet::new(
        model_cfg,
        VarBuilder::from_varmap(&probe, DType::F32, device),
    )
    .context("building the network")?;
    let wanted = checkpoint::frozen_tensors(&probe)?;
    for (name, t) in tensors {
        match wanted.get(name) {
            None if name.starts_with(BACKBONE_PREFIX) => {}
            None => bail!(
                "{}: tensor {name} is not part of the {} network",
                path.display(),
                model_cfg.preset
            ),
            Some(w) if w.dims() != t.dims() => bail!(
                "{}: tensor {name} is {:?}, the network wants {:?}",
                path.display(),
                t.dims(),
                w.dims()
            ),
            Some(_) => {}
        }
    }
    Ok(())
}

/// The tensors of a safetensors file.
fn load_tensors(path: &Path, device: &Device) -> Result<HashMap<String, Tensor>> {
    candle_core::safetensors::load(path, device)
        .with_context(|| format!("reading {}", path.display()))
}

/// Inserts every tensor of a safetensors file into `varmap` as a variable named `prefix + name`.
/// Returns how many were inserted.
fn preload(varmap: &VarMap, path: &Path, prefix: &str, device: &Device) -> Result<usize> {
    insert_vars(varmap, load_tensors(path, device)?, prefix)
}

/// Inserts `tensors` (as f32) into `varmap` under `prefix + name`; returns how many.
fn insert_vars(varmap: &VarMap, tensors: HashMap<String, Tensor>, prefix: &str) -> Result<usize> {
    let mut data = varmap
        .data()
        .lock()
        .map_err(|_| anyhow::anyhow!("var map lock poisoned"))?;
    let n = tensors.len();
    for (name, t) in tensors {
        let t = if t.dtype() == DType::F32 {
            t
        } else {
            t.to_dtype(DType::F32)?
        };
        data.insert(format!("{prefix}{name}"), Var::from_tensor(&t)?);
    }
    Ok(n)
}

/// Makes a trunk built without pretrained weights usable: the VarMap gives every tensor its default
/// (zeros), which would feed the network all-zero features. Convolutions get He-normal weights and
/// every batch norm becomes identity (mean 0, variance 1, scale 1, shift 0), as PyTorch initialises
/// them. Returns how many tensors it set.
fn init_random_trunk(varmap: &VarMap) -> Result<usize> {
    let data = varmap
        .data()
        .lock()
        .map_err(|_| anyhow::anyhow!("var map lock poisoned"))?;
    let mut n = 0;
    let norms: Vec<String> = data
        .keys()
        .filter(|k| k.starts_with(BACKBONE_PREFIX))
        .filter_map(|k| k.strip_suffix(".running_var"))
        .map(str::to_string)
        .collect();
    for bn in &norms {
        for (suffix, value) in [
            ("running_var", 1.0),
            ("running_mean", 0.0),
            ("weight", 1.0),
            ("bias", 0.0),
        ] {
            if let Some(v) = data.get(&format!("{bn}.{suffix}")) {
                v.set(&(v.as_tensor().zeros_like()? + value)?)?;
                n += 1;
            }
        }
    }
    for (name, v) in data.iter() {
        let t = v.as_tensor();
        if !name.starts_with(BACKBONE_PREFIX) || t.rank() != 4 {
            continue;
        }
        let dims = t.dims();
        let fan_in = (dims[1] * dims[2] * dims[3]).max(1) as f64;
        v.set(&Tensor::randn(
            0f32,
            (2.0 / fan_in).sqrt() as f32,
            t.shape(),
            t.device(),
        )?)?;
        n += 1;
    }
    Ok(n)
}

/// New layers at lr x1; the trunk at `backbone_lr_mult` when the model trains it, else left out.
/// The optimiser's groups; with `only`, just the variables under that prefix.
fn param_groups(
    varmap: &VarMap,
    model: &ModelConfig,
    backbone_lr_mult: f64,
    only: Option<&str>,
) -> Vec<ParamGroup> {
    let data = varmap.data().lock().unwrap_or_else(|e| e.into_inner());
    let mut names: Vec<&String> = data.keys().collect();
    names.sort();
    let mut heads = ParamGroup {
        name: "new".into(),
        lr_mult: 1.0,
        vars: Vec::new(),
    };
    let mut trunk = ParamGroup {
        name: "backbone".into(),
        lr_mult: backbone_lr_mult,
        vars: Vec::new(),
    };
    for n in names {
        if only.is_some_and(|p| !n.starts_with(&format!("{p}."))) {
            continue;
        }
        let v = data[n].clone();
        if n.starts_with(BACKBONE_PREFIX) {
            if model.train_backbone {
                trunk.vars.push((n.clone(), v));
            }
        } else {
            heads.vars.push((n.clone(), v));
        }
    }
    vec![heads, trunk]
}

/// Runs (or resumes) training per `cfg`: data thread, optimisation, logging, checkpoints.
pub fn train(cfg: &TrainConfig) -> Result<TrainSummary> {
    let mut trainer = Trainer::new(cfg.clone())?;
    std::fs::create_dir_all(&cfg.out_dir)
        .with_context(|| format!("creating {}", cfg.out_dir.display()))?;
    let data = Arc::new(TrainData::open(&cfg.data_dir, trainer.data_config())?);
    let start = trainer.step();
    let end = cfg.stop_at.map_or(cfg.steps, |s| s.min(cfg.steps));
    if start >= end {
        return Ok(summary(&trainer, start, 0, 0.0));
    }
    let prefetch = Prefetcher::spawn(data, cfg.seed, start, end, cfg.batch_size, cfg.prefetch);
    let mut progress = Progress::new(start, end, cfg.log_every);
    let t0 = Instant::now();
    let mut warm = None;
    while trainer.step() < end {
        let (step, batch) = prefetch.next()?;
        ensure!(
            step == trainer.step(),
            "data thread at step {step}, trainer at {}",
            trainer.step()
        );
        let rec = trainer.train_step(&batch)?;
        if warm.is_none() {
            warm = Some((Instant::now(), trainer.step()));
        }
        progress.update(&rec);
        let done = trainer.step() == end;
        if done || (cfg.checkpoint_every > 0 && trainer.step().is_multiple_of(cfg.checkpoint_every))
        {
            trainer.save()?;
        }
    }
    progress.finish();
    let run = trainer.step() - start;
    let secs = match warm {
        Some((t, s)) if trainer.step() > s => {
            t.elapsed().as_secs_f64() / (trainer.step() - s) as f64
        }
        _ => t0.elapsed().as_secs_f64() / run.max(1) as f64,
    };
    Ok(summary(&trainer, start, run, secs))
}

fn summary(t: &Trainer, start: u64, run: u64, secs: f64) -> TrainSummary {
    let h = t.history();
    let w = (t.config().log_every.max(1) as usize).min(h.len().max(1));
    let mean = |s: &[LossRecord]| {
        if s.is_empty() {
            f32::NAN
        } else {
            s.iter().map(|r| r.total).sum::<f32>() / s.len() as f32
        }
    };
    TrainSummary {
        start_step: start,
        final_step: t.step(),
        steps_run: run,
        secs_per_step: secs,
        first_loss: mean(&h[..w.min(h.len())]),
        last_loss: mean(&h[h.len().saturating_sub(w)..]),
        trainable_params: t.trainable_params(),
        backbone_tensors_loaded: t.backbone_tensors_loaded(),
        history: h.to_vec(),
    }
}

/// A progress bar on a terminal, else a plain line every `log_every` steps (on stderr).
struct Progress {
    bar: Option<indicatif::ProgressBar>,
    every: u64,
    total: u64,
    start: u64,
    t0: Instant,
    window: Vec<LossRecord>,
}

impl Progress {
    fn new(start: u64, total: u64, every: u64) -> Self {
        let bar = (every > 0 && std::io::stderr().is_terminal()).then(|| {
            let b = indicatif::ProgressBar::new(total);
            if let Ok(style) = indicatif::ProgressStyle::with_template(
                "{bar:30} {pos}/{len} {per_sec} eta {eta} {msg}",
            ) {
                b.set_style(style);
            }
            b.set_position(start);
            b
        });
        Self {
            bar,
            every,
            total,
            start,
            t0: Instant::now(),
            window: Vec::new(),
        }
    }

    fn update(&mut self, r: &LossRecord) {
        if self.every == 0 {
            return;
        }
        self.window.push(*r);
        if !r.step.is_multiple_of(self.every) && r.step != self.total {
            return;
        }
        let n = self.window.len() as f32;
        let avg = |f: fn(&LossRecord) -> f32| self.window.iter().map(f).sum::<f32>() / n;
        let msg = format!(
            "loss {:.4} (cls {:.4} l1 {:.4} giou {:.4} mask {:.4} dice {:.4} prop {:.4} refine {:.4}) |g| {:.3} lr {:.2e} {}",
            avg(|r| r.total),
            avg(|r| r.class),
            avg(|r| r.bbox_l1),
            avg(|r| r.giou),
            avg(|r| r.mask),
            avg(|r| r.mask_dice),
            avg(|r| r.proposal),
            avg(|r| r.mask_refine),
            avg(|r| r.grad_norm),
            r.lr,
            match avg(|r| r.backward_secs) {
                // Split batches overlap the two passes and measure only their sum.
                0.0 => format!("fwd+bwd {:.2}s", avg(|r| r.forward_secs)),
                b => format!("fwd {:.2}s bwd {b:.2}s", avg(|r| r.forward_secs)),
            }
        );
        self.window.clear();
        match &self.bar {
            Some(b) => {
                b.set_position(r.step);
                b.set_message(msg);
            }
            None => {
                let done = (r.step - self.start) as f64;
                let el = self.t0.elapsed().as_secs_f64();
                let rate = done / el.max(1e-9);
                let eta = (self.total - r.step) as f64 / rate.max(1e-9);
                eprintln!(
                    "step {}/{} {msg} {:.3} it/s {:.2} s/it eta {:.0}s",
                    r.step,
                    self.total,
                    rate,
                    1.0 / rate.max(1e-9),
                    eta
                );
            }
        }
    }

    fn finish(&self) {
        if let Some(b) = &self.bar {
            b.finish();
        }
    }
}

/// Writes a shippable checkpoint of a run: same config, weights cast to `dtype` (F16 to ship),
/// optimiser state and history left behind. With several runs of one architecture, the weights are
/// their mean ([`averaging`]); the config and operating point are the first run's. Returns the
/// exported model id.
pub fn export(run_dirs: &[&Path], dest_dir: &Path, dtype: DType) -> Result<String> {
    let run_dir = *run_dirs.first().context("no run to export")?;
    let model_cfg = checkpoint::read_config(run_dir)?;
    let shape = serde_json::to_value(&model_cfg)?;
    for other in &run_dirs[1..] {
        ensure!(
            serde_json::to_value(checkpoint::read_config(other)?)? == shape,
            "{} is another architecture than {}",
            other.display(),
            run_dir.display()
        );
    }
    let weights: Vec<_> = run_dirs
        .iter()
        .map(|d| d.join(checkpoint::WEIGHTS_FILE))
        .collect();
    let weights: Vec<&Path> = weights.iter().map(|p| p.as_path()).collect();
    let varmap = VarMap::new();
    let n = insert_vars(
        &varmap,
        averaging::mean_weights(&weights, &Device::Cpu)?,
        "",
    )?;
    ensure!(n > 0, "{} has no weights", run_dir.display());
    let inference = InferenceConfig::load(run_dir)?;
    let id = checkpoint::save(dest_dir, &varmap, &model_cfg, dtype)?;
    inference.save(dest_dir)?;
    Ok(id)
}

/// Names of the variables in `vars` whose gradient is missing, all zero or not finite.
pub fn vars_without_gradient(vars: &[(String, Var)], grads: &GradStore) -> Result<Vec<String>> {
    let mut bad = Vec::new();
    for (name, v) in vars {
        let ok = match grads.get(v.as_tensor()) {
            None => false,
            Some(g) => {
                let a = g.abs()?.flatten_all()?;
                let sum: f32 = a.sum_all()?.to_scalar()?;
                sum.is_finite() && sum > 0.0
            }
        };
        if !ok {
            bad.push(name.clone());
        }
    }
    Ok(bad)
}
