//! What every benchmark here shares (`#[path]`-included): timing runs and reading `--flag value`.
// Each benchmark uses part of it.
#![allow(dead_code)]

use std::time::Instant;

/// (median, best) wall time in ms of `iters` runs after one warm-up run.
pub fn time_ms(iters: usize, mut f: impl FnMut()) -> (f64, f64) {
    f();
    let mut t: Vec<f64> = (0..iters.max(1))
        .map(|_| {
            let s = Instant::now();
            f();
            s.elapsed().as_secs_f64() * 1e3
        })
        .collect();
    t.sort_by(f64::total_cmp);
    (t[t.len() / 2], t[0])
}

/// Median wall time in ms of `iters` runs after one warm-up run.
pub fn median_ms(iters: usize, f: impl FnMut()) -> f64 {
    time_ms(iters, f).0
}

/// The value after `flag` on the command line, parsed, else `default`.
pub fn flag<T: std::str::FromStr>(flag: &str, default: T) -> T {
    let argv: Vec<String> = std::env::args().collect();
    argv.iter()
        .position(|a| a == flag)
        .and_then(|i| argv.get(i + 1))
        .and_then(|s| s.parse().ok())
        .unwrap_or(default)
}
