//! The training ops with their own backward (`model::fused`, `model::conv3x3`) against the composed
//! forms they replace, forward + backward at the shapes of a batch-4 training step of the shipped
//! architecture (d 128, stride-8 tokens of a 512x384 canvas, the refinement head's 32x32 grids), with
//! a reference matmul from the same run.
//!
//! `cargo bench --bench training_ops -- [--iters 15]`

// The same allocator as the `skupatch` binary, so the figures are the trainer's.
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

use anyhow::Result;
use candle_core::{Device, Tensor, Var, D};
use skupatch::model::{conv3x3, fused};

#[path = "support/timing.rs"]
mod timing;

/// Median ms of forward + backward of `f` on `x` (gradient of the sum against a fixed random
/// upstream gradient, as the loss would give).
fn fwd_bwd(iters: usize, x: &Var, f: impl Fn(&Tensor) -> candle_core::Result<Tensor>) -> f64 {
    let up = Tensor::randn(0f32, 1.0, f(x.as_tensor()).unwrap().shape(), &Device::Cpu).unwrap();
    timing::median_ms(iters, || {
        let y = f(x.as_tensor()).unwrap();
        let grads = (y * &up).unwrap().sum_all().unwrap().backward().unwrap();
        assert!(grads.get(x).is_some());
    })
}

fn main() -> Result<()> {
    skupatch::cpu_tuning::tune_process(0);
    let iters = timing::flag("--iters", 15);
    let dev = Device::Cpu;
    let a = Tensor::randn(0f32, 1.0, (1024, 1024), &dev)?;
    let mm = timing::median_ms(iters, || {
        a.matmul(&a).unwrap();
    });
    println!(
        "training ops, forward + backward, median of {iters}\nmachine: {}\nreference matmul 1024^3: {mm:.2} ms ({:.0} GFLOP/s)",
        skupatch::machine::describe(),
        2.0 * 1024f64.powi(3) / (mm * 1e-3) / 1e9
    );
    println!(
        "| {:<44} | {:>12} | {:>9} | {:>7} |",
        "op, shape", "composed ms", "fused ms", "ratio"
    );
    println!(
        "|{}|{}|{}|{}|",
        "-".repeat(46),
        "-".repeat(14),
        "-".repeat(11),
        "-".repeat(9)
    );
    let row = |what: &str, composed: f64, ours: f64| {
        println!(
            "| {what:<44} | {composed:>12.2} | {ours:>9.2} | {:>6.2}x |",
            composed / ours
        );
    };

    // Stride-8 tokens of 4 items: 4 x 64 x 48 rows of d 128.
    let tokens = Var::randn(0f32, 1.0, (4 * 64 * 48, 128), &dev)?;
    let w = Var::randn(0f32, 1.0, 128, &dev)?;
    let b = Var::randn(0f32, 1.0, 128, &dev)?;
    row(
        "LayerNorm [12288, 128]",
        fwd_bwd(iters, &tokens, |x| {
            candle_nn::ops::layer_norm_slow(x, w.as_tensor(), b.as_tensor(), 1e-5)
        }),
        fwd_bwd(iters, &tokens, |x| {
            fused::layer_norm(x, w.as_tensor(), b.as_tensor(), 1e-5)
        }),
    );
    row(
        "bias add [12288, 128]",
        fwd_bwd(iters, &tokens, |x| x.broadcast_add(b.as_tensor())),
        fwd_bwd(iters, &tokens, |x| fused::add_bias(x, b.as_tensor())),
    );
    let fwd = |f: &dyn Fn(&Tensor) -> candle_core::Result<Tensor>| {
        timing::median_ms(iters, || {
            f(tokens.as_tensor()).unwrap();
        })
    };
    row(
        "bias add [12288, 128], forward only",
        fwd(&|x| x.broadcast_add(b.as_tensor())),
        fwd(&|x| fused::add_bias(x, b.as_tensor())),
    );
    // Object self-attention logits of 4 items x 4 heads over 50 queries, and window attention
    // (8x8 windows) over the stride-8 tokens.
    for (what, shape) in [
        ("softmax [4, 4, 50, 50]", vec![4, 4, 50, 50]),
        ("softmax [192, 4, 64, 64]", vec![192, 4, 64, 64]),
    ] {
        let logits = Var::randn(0f32, 1.0, shape, &dev)?;
        row(
            what,
            fwd_bwd(iters, &logits, |x| candle_nn::ops::softmax(x, D::Minus1)),
            fwd_bwd(iters, &logits, fused::softmax_last_dim),
        );
    }
    // The refinement head: 10 queries of 4 items on 32x32 grids of 32 channels.
    let grid = Var::randn(0f32, 1.0, (40, 32, 32, 32), &dev)?;
    row(
        "im2col 3x3 [40, 32, 32, 32]",
        fwd_bwd(iters, &grid, |x| conv3x3::im2col_reference(x, 1)),
        fwd_bwd(iters, &grid, |x| conv3x3::im2col(x, 1)),
    );
    Ok(())
}
