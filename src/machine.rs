//! What machine a figure came from, printed by every benchmark: figures from two machines (or two
//! instruction sets) are not comparable.

/// `"<CPU model>, <N> cores, <ISA>"`, e.g. `"AMD EPYC, 2 cores, AVX2 + FMA (no AVX-512)"`.
pub fn describe() -> String {
    let model = std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("model name"))
                .and_then(|l| l.split_once(':'))
                .map(|(_, v)| v.trim().to_string())
        })
        .unwrap_or_else(|| std::env::consts::ARCH.to_string());
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    format!("{model}, {cores} cores, {}", isa())
}

/// The vector instruction sets the kernels can use here, detected at run time.
pub fn isa() -> String {
    #[cfg(target_arch = "x86_64")]
    {
        let avx512 = is_x86_feature_detected!("avx512f");
        let avx2 = is_x86_feature_detected!("avx2");
        let fma = is_x86_feature_detected!("fma");
        match (avx512, avx2 && fma) {
            (true, _) => "AVX-512F + AVX2 + FMA".into(),
            (false, true) => "AVX2 + FMA (no AVX-512)".into(),
            (false, false) => "SSE only (no AVX2 + FMA)".into(),
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        std::env::consts::ARCH.into()
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn describes_cores_and_instruction_set() {
        let d = super::describe();
        assert!(d.contains(" cores, "), "{d}");
        assert!(d.ends_with(&super::isa()), "{d}");
    }
}
