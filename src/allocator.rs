//! Allocator tuning for the binaries, which use mimalloc as the global allocator.

/// `mi_option_purge_delay` in mimalloc's `mi_option_t` (stable since mimalloc 2.1; the sys crate does
/// not export the constant).
const MI_OPTION_PURGE_DELAY: libmimalloc_sys::mi_option_t = 15;

/// Keeps freed pages committed instead of returning them to the OS after mimalloc's purge delay.
/// Every forward pass frees and reallocates the same multi-megabyte activations; with purging on,
/// the model benchmark took 67,101 page faults (the kernel zeroing each page again, 15 % of its
/// samples in `perf`), with it off 596, and 8 % less CPU time. Memory stays bounded by the peak of
/// one pass at the largest batch, which the batcher's `max_batch` caps. Call once at start-up.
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
    fn purge_delay_option_is_the_one_set() {
        // mimalloc's default is a positive delay (10 ms in v2, 1000 ms in v3): index 15 is that option.
        assert!(super::purge_delay_ms() > 0);
        super::retain_freed_memory();
        assert_eq!(super::purge_delay_ms(), -1);
    }
}
