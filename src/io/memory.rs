//! This process's memory, from `/proc/self/status`: resident set now and its peak, so runs and
//! benchmarks can report what they held (Linux only; elsewhere nothing is reported).

/// A `/proc/self/status` field in bytes (`VmRSS`, `VmHWM`, …).
fn status_bytes(field: &str) -> Option<u64> {
    let text = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = text.lines().find(|l| l.starts_with(field))?;
    let kb: u64 = line
        .trim_start_matches(field)
        .trim_start_matches(':')
        .trim()
        .trim_end_matches("kB")
        .trim()
        .parse()
        .ok()?;
    Some(kb * 1024)
}

/// Resident set size now.
pub(crate) fn rss_bytes() -> Option<u64> {
    status_bytes("VmRSS")
}

/// Peak resident set size of the process so far.
pub(crate) fn peak_rss_bytes() -> Option<u64> {
    status_bytes("VmHWM")
}

/// Bytes as MiB, for reports.
pub(crate) fn mib(b: u64) -> f64 {
    b as f64 / (1024.0 * 1024.0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_large_allocation_shows_in_the_resident_set() {
        let before = rss_bytes().unwrap();
        let v = std::hint::black_box(vec![1u8; 64 << 20]);
        let after = rss_bytes().unwrap();
        assert!(after >= before + (60 << 20), "{before} → {after}");
        assert!(peak_rss_bytes().unwrap() >= after);
        drop(v);
    }
}
