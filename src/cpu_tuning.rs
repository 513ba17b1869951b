//! Process tuning for the binaries on small CPU machines: mimalloc (their global allocator) keeps freed
//! pages, candle's elementwise ops run on the calling thread, and candle's thread count is given once
//! instead of being looked up on every matmul. Call [`tune_process`] at the start of `main`, before
//! any tensor work and before any other thread starts.

/// Spin iterations of candle's barrier-pool workers before they park (candle's default is 25,000), for
/// when `CANDLE_NUM_THREADS` > 1 gives that pool workers.
/// On 2 cores an idle worker that spins takes the core from the rayon/gemm threads doing the next
/// matmul; fewer spins used less CPU (docs/ARCHITECTURE.md, "Measured choices").
pub const CANDLE_SPIN_LIMIT: &str = "2000";

/// Threads of candle's elementwise pool (`CANDLE_NUM_THREADS`; 1 = the calling thread alone, no
/// workers). candle hands every elementwise op over 64K elements (a 576 x 128 token map already) to
/// that pool: it wakes a parked worker and takes one process-wide lock, so the network's own parallel
/// branches (`rayon::join`) queue behind each other, and on 2 cores the wake costs more than the split
/// saves (docs/ARCHITECTURE.md). Matmuls keep both cores (they size themselves from
/// `RAYON_NUM_THREADS`). Applied up to [`SMALL_MACHINE_CORES`] physical cores;
/// larger machines keep candle's pool, where splitting big ops can pay.
pub const ELEMENTWISE_THREADS: &str = "1";

/// Compute threads (the physical cores, or `--threads`) up to which [`ELEMENTWISE_THREADS`] applies
/// (measured on 2).
pub const SMALL_MACHINE_CORES: usize = 4;

/// What [`tune_process`] does: the environment variables it sets and whether mimalloc keeps freed
/// pages. Worked out by [`plan`], apart from the process, so tests never touch the environment.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Tuning {
    /// Variables to set, in this order, before any tensor work.
    pub set: Vec<(&'static str, String)>,
    pub retain_freed_memory: bool,
}

/// The settings for a process computing on `threads` threads (`serve --threads`; 0: not given), given
/// the variables already in its environment (`env`) and the machine's physical core count.
///
/// - `RAYON_NUM_THREADS`: `threads` when given (it wins over the environment's), else the
///   environment's, else the physical core count. It sizes rayon's global pool (the network's parallel
///   branches and kernels) and every candle matmul's split (gemm), which otherwise counts the physical
///   cores by parsing /proc/cpuinfo on every call.
/// - `CANDLE_NUM_THREADS` [`ELEMENTWISE_THREADS`] up to [`SMALL_MACHINE_CORES`] compute threads, and
///   `CANDLE_BARRIER_POOL_SPIN_LIMIT` [`CANDLE_SPIN_LIMIT`], unless the environment has them.
/// - Freed pages kept ([`retain_freed_memory`]) unless `MIMALLOC_PURGE_DELAY` is given (mimalloc reads
///   it itself).
pub fn plan(threads: usize, env: impl Fn(&str) -> Option<String>, physical_cores: usize) -> Tuning {
    let mut set = Vec::new();
    let physical_cores = physical_cores.max(1);
    let compute_threads = if threads > 0 {
        set.push(("RAYON_NUM_THREADS", threads.to_string()));
        threads
    } else if let Some(v) = env("RAYON_NUM_THREADS") {
        // What rayon and candle make of it: a positive count, anything else the default.
        v.trim()
            .parse()
            .ok()
            .filter(|n| *n > 0)
            .unwrap_or(physical_cores)
    } else {
        set.push(("RAYON_NUM_THREADS", physical_cores.to_string()));
        physical_cores
    };
    if env("CANDLE_NUM_THREADS").is_none() && compute_threads <= SMALL_MACHINE_CORES {
        set.push(("CANDLE_NUM_THREADS", ELEMENTWISE_THREADS.to_string()));
    }
    if env("CANDLE_BARRIER_POOL_SPIN_LIMIT").is_none() {
        // Read once, when candle creates its pool on the first parallel op.
        set.push((
            "CANDLE_BARRIER_POOL_SPIN_LIMIT",
            CANDLE_SPIN_LIMIT.to_string(),
        ));
    }
    Tuning {
        set,
        retain_freed_memory: env("MIMALLOC_PURGE_DELAY").is_none(),
    }
}

/// Applies [`plan`] for `threads` (0: not given) to this process. Call it while the process is still
/// single-threaded, before any tensor work: rayon sizes its pool and candle its elementwise pool once,
/// on first use.
pub fn tune_process(threads: usize) {
    let tuning = plan(threads, |k| std::env::var(k).ok(), num_cpus::get_physical());
    for (k, v) in &tuning.set {
        std::env::set_var(k, v);
    }
    if tuning.retain_freed_memory {
        retain_freed_memory();
    }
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

#[cfg(test)]
mod tests {
    use super::*;

    /// An environment holding only `vars`.
    fn env<'a>(vars: &'a [(&'a str, &'a str)]) -> impl Fn(&str) -> Option<String> + 'a {
        move |k| {
            vars.iter()
                .find(|(name, _)| *name == k)
                .map(|(_, v)| v.to_string())
        }
    }

    fn value<'a>(t: &'a Tuning, k: &str) -> Option<&'a str> {
        t.set
            .iter()
            .find(|(name, _)| *name == k)
            .map(|(_, v)| v.as_str())
    }

    #[test]
    fn bare_environment_gets_the_physical_cores_and_the_small_machine_settings() {
        let t = plan(0, env(&[]), 2);
        assert_eq!(value(&t, "RAYON_NUM_THREADS"), Some("2"));
        assert_eq!(value(&t, "CANDLE_NUM_THREADS"), Some(ELEMENTWISE_THREADS));
        assert_eq!(
            value(&t, "CANDLE_BARRIER_POOL_SPIN_LIMIT"),
            Some(CANDLE_SPIN_LIMIT)
        );
        assert!(t.retain_freed_memory);
        // A large machine keeps candle's elementwise pool.
        let big = plan(0, env(&[]), 32);
        assert_eq!(value(&big, "RAYON_NUM_THREADS"), Some("32"));
        assert_eq!(value(&big, "CANDLE_NUM_THREADS"), None);
    }

    #[test]
    fn threads_flag_wins_over_the_environment_and_decides_the_pool_settings() {
        let t = plan(3, env(&[("RAYON_NUM_THREADS", "16")]), 32);
        assert_eq!(value(&t, "RAYON_NUM_THREADS"), Some("3"));
        // 3 compute threads on a 32-core machine: the small-machine elementwise setting applies.
        assert_eq!(value(&t, "CANDLE_NUM_THREADS"), Some(ELEMENTWISE_THREADS));
        let t = plan(8, env(&[]), 2);
        assert_eq!(value(&t, "RAYON_NUM_THREADS"), Some("8"));
        assert_eq!(value(&t, "CANDLE_NUM_THREADS"), None);
    }

    #[test]
    fn explicit_variables_are_left_alone() {
        let given = [
            ("RAYON_NUM_THREADS", "16"),
            ("CANDLE_NUM_THREADS", "4"),
            ("CANDLE_BARRIER_POOL_SPIN_LIMIT", "100"),
            ("MIMALLOC_PURGE_DELAY", "10"),
        ];
        let t = plan(0, env(&given), 2);
        assert!(t.set.is_empty(), "{:?}", t.set);
        assert!(!t.retain_freed_memory);
        // An explicit count decides the elementwise setting as the physical count would.
        let t = plan(0, env(&[("RAYON_NUM_THREADS", "2")]), 32);
        assert_eq!(value(&t, "RAYON_NUM_THREADS"), None);
        assert_eq!(value(&t, "CANDLE_NUM_THREADS"), Some(ELEMENTWISE_THREADS));
        // One that rayon and candle ignore counts as the default.
        let t = plan(0, env(&[("RAYON_NUM_THREADS", "many")]), 32);
        assert_eq!(value(&t, "CANDLE_NUM_THREADS"), None);
    }

    /// The current purge delay in milliseconds (-1: never).
    fn purge_delay_ms() -> std::os::raw::c_long {
        // SAFETY: reads a process-wide integer option.
        unsafe { libmimalloc_sys::mi_option_get(MI_OPTION_PURGE_DELAY) }
    }

    #[test]
    fn purge_delay_option_is_the_one_set() {
        // mimalloc's default is a positive delay (10 ms in v2, 1000 ms in v3): index 15 is that option.
        assert!(purge_delay_ms() > 0);
        super::retain_freed_memory();
        assert_eq!(purge_delay_ms(), -1);
    }
}
