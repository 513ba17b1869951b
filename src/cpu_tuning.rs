//! Process tuning for the binaries on small CPU machines: mimalloc (their global allocator) keeps freed
//! pages, candle's elementwise ops run on the calling thread, and candle's thread count is given once
//! instead of being looked up on every matmul. Call [`tune_process`] first thing in `main`,
//! before any tensor work.

/// Spin iterations of candle's barrier-pool workers before they park (candle's default is 25,000), for
/// when `CANDLE_NUM_THREADS` > 1 gives that pool workers.
/// On 2 cores an idle worker that spins takes the core from the rayon/gemm threads doing the next
/// matmul. 60 forward passes (`benches/model.rs --loop-forward 60`, runs alternated) used 7.5, 7.4,
/// 8.2 and 7.2 s of CPU with the default, 6.2, 5.9, 7.6 and 6.7 s at 2,000; wall time on this shared
/// machine was too noisy to rank them.
pub const CANDLE_SPIN_LIMIT: &str = "2000";

/// Threads of candle's elementwise pool (`CANDLE_NUM_THREADS`; 1 = the calling thread alone, no
/// workers). candle hands every elementwise op over 64K elements (a 576 x 128 token map already) to
/// that pool: it wakes a parked worker and takes one process-wide lock, so the network's own parallel
/// branches (`rayon::join`) queue behind each other, and on 2 cores the wake costs more than the split
/// saves. Matmuls keep both cores (they size themselves from `RAYON_NUM_THREADS`). Alternated runs,
/// training paused: batch-1 forward ~95 -> ~80 ms wall (~126 -> ~106 ms CPU), batch 8 ~550 -> ~530 ms,
/// a training step unchanged within the noise. Applied up to [`SMALL_MACHINE_CORES`] physical cores;
/// larger machines keep candle's pool, where splitting big ops can pay.
pub const ELEMENTWISE_THREADS: &str = "1";

/// Physical cores up to which [`ELEMENTWISE_THREADS`] applies (measured on 2).
pub const SMALL_MACHINE_CORES: usize = 4;

/// Applies the settings; an explicit `MIMALLOC_PURGE_DELAY`, `CANDLE_NUM_THREADS`,
/// `CANDLE_BARRIER_POOL_SPIN_LIMIT` or `RAYON_NUM_THREADS` in the environment wins (mimalloc reads
/// its variable itself).
pub fn tune_process() {
    if std::env::var_os("RAYON_NUM_THREADS").is_none() {
        set_thread_count();
    }
    let cores = candle_core::utils::get_num_threads();
    if std::env::var_os("CANDLE_NUM_THREADS").is_none() && cores <= SMALL_MACHINE_CORES {
        std::env::set_var("CANDLE_NUM_THREADS", ELEMENTWISE_THREADS);
    }
    if std::env::var_os("MIMALLOC_PURGE_DELAY").is_none() {
        retain_freed_memory();
    }
    if std::env::var_os("CANDLE_BARRIER_POOL_SPIN_LIMIT").is_none() {
        // Read once, when candle creates its pool on the first parallel op: still single-threaded here.
        std::env::set_var("CANDLE_BARRIER_POOL_SPIN_LIMIT", CANDLE_SPIN_LIMIT);
    }
}

/// Sets `RAYON_NUM_THREADS` to the physical core count. candle sizes every matmul's parallelism with
/// `get_num_threads()`, which without that variable counts the physical cores by opening and parsing
/// /proc/cpuinfo, on every call. The same count, given once: a forward pass at batch 1 took ~20 ms
/// less CPU (alternated runs, ~115 against ~138 ms per pass).
pub fn set_thread_count() {
    std::env::set_var(
        "RAYON_NUM_THREADS",
        num_cpus::get_physical().max(1).to_string(),
    );
}

/// `mi_option_purge_delay` in mimalloc's `mi_option_t` (stable since mimalloc 2.1; the sys crate does
/// not export the constant).
const MI_OPTION_PURGE_DELAY: libmimalloc_sys::mi_option_t = 15;

/// Keeps freed pages committed instead of returning them to the OS after mimalloc's purge delay.
/// Every forward pass frees and reallocates the same multi-megabyte activations; with purging on,
/// the model benchmark took 67,101 page faults (the kernel zeroing each page again, 15 % of its
/// samples in `perf`), with it off 596, and 8 % less CPU time. Memory stays bounded by the peak of
/// one pass at the largest batch, which the batcher's `max_batch` caps.
pub fn retain_freed_memory() {
    // SAFETY: sets a process-wide integer option; mimalloc reads it when it next considers purging.
    unsafe { libmimalloc_sys::mi_option_set(MI_OPTION_PURGE_DELAY, -1) }
}

/// The current purge delay in milliseconds (-1: never), for tests and diagnostics.
pub fn purge_delay_ms() -> std::os::raw::c_long {
    // SAFETY: reads a process-wide integer option.
    unsafe { libmimalloc_sys::mi_option_get(MI_OPTION_PURGE_DELAY) }
}

#[cfg(test)]
mod tests {
    #[test]
    fn thread_count_is_given_to_candle_once() {
        super::set_thread_count();
        let n: usize = std::env::var("RAYON_NUM_THREADS")
            .expect("tune_process sets RAYON_NUM_THREADS")
            .parse()
            .expect("a number");
        assert!(n >= 1);
        assert_eq!(candle_core::utils::get_num_threads(), n);
    }

    #[test]
    fn purge_delay_option_is_the_one_set() {
        // mimalloc's default is a positive delay (10 ms in v2, 1000 ms in v3): index 15 is that option.
        assert!(super::purge_delay_ms() > 0);
        super::retain_freed_memory();
        assert_eq!(super::purge_delay_ms(), -1);
    }
}
