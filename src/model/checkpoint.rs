//! Checkpoint directory: `config.json` (the architecture, `ModelConfig`) + `model.safetensors` (f16 or
//! f32 weights), and the operating point beside them (`inference.json`, `inference::config`). The
//! model id (`<preset>-<12 hex>`) hashes the architecture and the weights, so a cache keyed by it never
//! mixes models, and a new threshold or score rule keeps it (and every stored embedding).

use std::collections::HashMap;
use std::path::Path;

use anyhow::{bail, Context};
use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use sha2::{Digest, Sha256};

use crate::model::config::ModelConfig;
use crate::model::embedding::EMBEDDING_VERSION;
use crate::model::net::SkuPatchNet;

pub const CONFIG_FILE: &str = "config.json";
pub const WEIGHTS_FILE: &str = "model.safetensors";

pub struct LoadedModel {
    pub net: SkuPatchNet,
    pub config: ModelConfig,
    pub model_id: String,
}

/// The variables of `vars` as plain (detached) tensors. A network built on these runs the inference
/// path (fused layer norm and softmax), like one loaded from a checkpoint; one built on the VarMap runs
/// the slower differentiable path.
pub fn frozen_tensors(vars: &VarMap) -> candle_core::Result<HashMap<String, Tensor>> {
    let data = vars
        .data()
        .lock()
        .map_err(|_| candle_core::Error::Msg("var map lock poisoned".into()))?;
    Ok(data
        .iter()
        .map(|(k, v)| (k.clone(), v.as_tensor().detach()))
        .collect())
}

/// `preset + "-" +` the first 12 hex digits of sha256(canonical architecture JSON || weight bytes ||
/// embedding format version). The architecture is re-serialised from the parsed config, so fields
/// it does not hold (the operating point older files carry) and formatting leave the id alone. The
/// id keys the registry's embedding cache, so a new format (version 3 added the patches' local
/// features) re-embeds every SKU once.
pub fn model_id(config: &ModelConfig, weights: &[u8]) -> anyhow::Result<String> {
    let mut h = Sha256::new();
    h.update(serde_json::to_vec(config)?);
    h.update(weights);
    h.update(EMBEDDING_VERSION.to_le_bytes());
    let digest = hex::encode(h.finalize());
    Ok(format!("{}-{}", config.preset, &digest[..12]))
}

/// The architecture in `dir`'s `config.json` (a checkpoint or a training run).
pub fn read_config(dir: &Path) -> anyhow::Result<ModelConfig> {
    let path = dir.join(CONFIG_FILE);
    let bytes = std::fs::read(&path).with_context(|| format!("reading {}", path.display()))?;
    parse_config(&bytes, &path)
}

fn parse_config(bytes: &[u8], path: &Path) -> anyhow::Result<ModelConfig> {
    serde_json::from_slice(bytes).with_context(|| format!("parsing {}", path.display()))
}

/// Loads a checkpoint dir; f16 weights are cast to f32.
pub fn load(dir: &Path, device: &Device) -> anyhow::Result<LoadedModel> {
    let config_path = dir.join(CONFIG_FILE);
    let weights_path = dir.join(WEIGHTS_FILE);
    let config_json = std::fs::read(&config_path)
        .with_context(|| format!("reading {}", config_path.display()))?;
    let weights = std::fs::read(&weights_path)
        .with_context(|| format!("reading {}", weights_path.display()))?;
    let config = parse_config(&config_json, &config_path)?;
    let tensors = candle_core::safetensors::load_buffer(&weights, device)
        .with_context(|| format!("parsing {}", weights_path.display()))?;
    let mut f32_tensors = HashMap::with_capacity(tensors.len());
    for (name, t) in tensors {
        let t = match t.dtype() {
            DType::F32 => t,
            DType::F16 | DType::BF16 | DType::F64 => t.to_dtype(DType::F32)?,
            other => bail!("weight {name} has unsupported dtype {other:?}"),
        };
        f32_tensors.insert(name, t);
    }
    let vb = VarBuilder::from_tensors(f32_tensors, DType::F32, device);
    let net = SkuPatchNet::new(&config, vb).context("building the network from the checkpoint")?;
    let model_id = model_id(&config, &weights)?;
    Ok(LoadedModel {
        net,
        config,
        model_id,
    })
}

/// Writes `config.json` and `model.safetensors` (weights cast to `dtype`: F32 or F16). Returns the
/// model id of what was written.
pub fn save(
    dir: &Path,
    vars: &VarMap,
    config: &ModelConfig,
    dtype: DType,
) -> anyhow::Result<String> {
    if !matches!(dtype, DType::F32 | DType::F16) {
        bail!("checkpoints are f32 or f16, not {dtype:?}");
    }
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let config_json = serde_json::to_vec_pretty(config)?;
    let data = vars
        .data()
        .lock()
        .map_err(|_| anyhow::anyhow!("var map lock poisoned"))?;
    let mut tensors: HashMap<String, Tensor> = HashMap::with_capacity(data.len());
    for (name, var) in data.iter() {
        tensors.insert(
            name.clone(),
            var.as_tensor().to_dtype(dtype)?.to_device(&Device::Cpu)?,
        );
    }
    drop(data);
    let weights_path = dir.join(WEIGHTS_FILE);
    candle_core::safetensors::save(&tensors, &weights_path)
        .with_context(|| format!("writing {}", weights_path.display()))?;
    std::fs::write(dir.join(CONFIG_FILE), &config_json)?;
    let weights = std::fs::read(&weights_path)?;
    model_id(config, &weights)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_model_id_covers_the_architecture_not_the_operating_point() {
        let plain = serde_json::to_vec(&ModelConfig::cpu()).unwrap();
        let mut legacy: serde_json::Value = serde_json::from_slice(&plain).unwrap();
        legacy["score_threshold"] = 0.25.into();
        legacy["selection_nms"] = 0.5.into();
        let parse = |b: &[u8]| serde_json::from_slice::<ModelConfig>(b).unwrap();
        let weights = b"weights";
        let id = model_id(&parse(&plain), weights).unwrap();
        let legacy = serde_json::to_vec_pretty(&legacy).unwrap();
        assert_eq!(model_id(&parse(&legacy), weights).unwrap(), id);
        assert!(id.starts_with("cpu-"), "{id}");
        // Other weights or another architecture: another id.
        assert_ne!(model_id(&parse(&plain), b"other").unwrap(), id);
        let wider = ModelConfig {
            d_model: 256,
            ..ModelConfig::cpu()
        };
        assert_ne!(model_id(&wider, weights).unwrap(), id);
    }
}
