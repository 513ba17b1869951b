//! Weight averaging of runs of one architecture (a "model soup", Wortsman et al. 2022): the element-wise
//! mean of every tensor. Runs fine-tuned one from another stay in one basin of the loss, where the mean
//! of their weights tends to generalise better than any one of them (docs/TRAINING.md, "Weight
//! averaging").

use std::collections::HashMap;
use std::path::Path;

use anyhow::{ensure, Context, Result};
use candle_core::{DType, Device, Tensor};

/// The mean (in f32) of the named tensors of `sets`, which must hold the same names and shapes.
pub fn mean_tensors(sets: Vec<HashMap<String, Tensor>>) -> Result<HashMap<String, Tensor>> {
    ensure!(!sets.is_empty(), "nothing to average");
    let n = sets.len();
    let mut iter = sets.into_iter();
    let mut sum: HashMap<String, Tensor> = iter
        .next()
        .unwrap_or_default()
        .into_iter()
        .map(|(k, t)| Ok((k, t.to_dtype(DType::F32)?)))
        .collect::<Result<_>>()?;
    for (i, set) in iter.enumerate() {
        ensure!(
            set.len() == sum.len(),
            "weights {} have {} tensors, the first {}",
            i + 2,
            set.len(),
            sum.len()
        );
        for (name, t) in set {
            let acc = sum
                .get_mut(&name)
                .with_context(|| format!("weights {} have {name}, the first do not", i + 2))?;
            ensure!(
                acc.dims() == t.dims(),
                "{name}: shape {:?} against {:?}",
                t.dims(),
                acc.dims()
            );
            *acc = (&*acc + t.to_dtype(DType::F32)?)?;
        }
    }
    sum.into_iter()
        .map(|(k, t)| Ok((k, (t / n as f64)?)))
        .collect()
}

/// The mean weights of several runs' (or checkpoints') safetensors files.
pub fn mean_weights(paths: &[&Path], device: &Device) -> Result<HashMap<String, Tensor>> {
    let sets = paths
        .iter()
        .map(|p| {
            candle_core::safetensors::load(p, device)
                .with_context(|| format!("reading {}", p.display()))
        })
        .collect::<Result<Vec<_>>>()?;
    mean_tensors(sets)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn set(pairs: &[(&str, &[f32])]) -> HashMap<String, Tensor> {
        pairs
            .iter()
            .map(|(k, v)| {
                (
                    k.to_string(),
                    Tensor::from_slice(v, v.len(), &Device::Cpu).unwrap(),
                )
            })
            .collect()
    }

    #[test]
    fn the_mean_is_taken_per_element_and_mismatches_are_refused() -> Result<()> {
        let a = set(&[("w", &[1.0, 2.0]), ("b", &[0.0])]);
        let b = set(&[("w", &[3.0, 6.0]), ("b", &[1.0])]);
        let c = set(&[("w", &[2.0, 1.0]), ("b", &[2.0])]);
        let m = mean_tensors(vec![a.clone(), b.clone(), c])?;
        assert_eq!(m["w"].to_vec1::<f32>()?, vec![2.0, 3.0]);
        assert_eq!(m["b"].to_vec1::<f32>()?, vec![1.0]);
        // One set is itself; f16 inputs average in f32.
        let half: HashMap<_, _> = b
            .iter()
            .map(|(k, t)| (k.clone(), t.to_dtype(DType::F16).unwrap()))
            .collect();
        let m = mean_tensors(vec![a.clone(), half])?;
        assert_eq!(m["w"].to_vec1::<f32>()?, vec![2.0, 4.0]);
        assert_eq!(
            mean_tensors(vec![a.clone()])?["w"].to_vec1::<f32>()?,
            vec![1.0, 2.0]
        );
        let other_name = set(&[("w", &[1.0, 2.0]), ("x", &[0.0])]);
        assert!(mean_tensors(vec![a.clone(), other_name]).is_err());
        let other_shape = set(&[("w", &[1.0]), ("b", &[0.0])]);
        assert!(mean_tensors(vec![a.clone(), other_shape]).is_err());
        assert!(mean_tensors(vec![]).is_err());
        Ok(())
    }
}
