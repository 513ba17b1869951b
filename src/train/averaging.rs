//! Weight averaging of runs of one architecture (a "model soup", Wortsman et al. 2022): the element-wise
//! mean of every tensor. Runs fine-tuned one from another stay in one basin of the loss, where the mean
//! of their weights tends to generalise better than any one of them (docs/TRAINING.md, "Weight
//! averaging").

use std::collections::HashMap;
use std::path::Path;

use anyhow::{ensure, Context, Result};
use candle_core::{DType, Device, Tensor};

/// The mean (in f32) of the named tensors of `sets`, which must hold the same names and shapes.
/// The sets are taken one at a time, so only the running sum and one set are in memory.
pub fn mean_tensors(
    sets: impl IntoIterator<Item = Result<HashMap<String, Tensor>>>,
) -> Result<HashMap<String, Tensor>> {
    let mut sum: Option<HashMap<String, Tensor>> = None;
    let mut n = 0usize;
    for set in sets {
        let set = set?;
        n += 1;
        let Some(acc) = sum.as_mut() else {
            sum = Some(
                set.into_iter()
                    .map(|(k, t)| Ok((k, t.to_dtype(DType::F32)?)))
                    .collect::<Result<_>>()?,
            );
            continue;
        };
        ensure!(
            set.len() == acc.len(),
            "weights {n} have {} tensors, the first {}",
            set.len(),
            acc.len()
        );
        for (name, t) in set {
            let a = acc
                .get_mut(&name)
                .with_context(|| format!("weights {n} have {name}, the first do not"))?;
            ensure!(
                a.dims() == t.dims(),
                "{name}: shape {:?} against {:?}",
                t.dims(),
                a.dims()
            );
            *a = (&*a + t.to_dtype(DType::F32)?)?;
        }
    }
    let sum = sum.context("nothing to average")?;
    sum.into_iter()
        .map(|(k, t)| Ok((k, (t / n as f64)?)))
        .collect()
}

/// The mean weights of several runs' (or checkpoints') safetensors files, read one at a time.
pub fn mean_weights(paths: &[&Path], device: &Device) -> Result<HashMap<String, Tensor>> {
    mean_tensors(paths.iter().map(|p| {
        candle_core::safetensors::load(p, device)
            .with_context(|| format!("reading {}", p.display()))
    }))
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
        let m = mean_tensors([a.clone(), b.clone(), c].map(Ok))?;
        assert_eq!(m["w"].to_vec1::<f32>()?, vec![2.0, 3.0]);
        assert_eq!(m["b"].to_vec1::<f32>()?, vec![1.0]);
        // One set is itself; f16 inputs average in f32.
        let half: HashMap<_, _> = b
            .iter()
            .map(|(k, t)| (k.clone(), t.to_dtype(DType::F16).unwrap()))
            .collect();
        let m = mean_tensors([a.clone(), half].map(Ok))?;
        assert_eq!(m["w"].to_vec1::<f32>()?, vec![2.0, 4.0]);
        assert_eq!(
            mean_tensors([a.clone()].map(Ok))?["w"].to_vec1::<f32>()?,
            vec![1.0, 2.0]
        );
        let other_name = set(&[("w", &[1.0, 2.0]), ("x", &[0.0])]);
        assert!(mean_tensors([a.clone(), other_name].map(Ok)).is_err());
        let other_shape = set(&[("w", &[1.0]), ("b", &[0.0])]);
        assert!(mean_tensors([a.clone(), other_shape].map(Ok)).is_err());
        assert!(mean_tensors(Vec::<Result<HashMap<String, Tensor>>>::new()).is_err());
        Ok(())
    }
}
