//! What the profiling probes share: their positional arguments.

/// The `i`-th command-line argument as a whole number, `default` when it is absent.
pub fn arg(i: usize, default: usize) -> usize {
    std::env::args()
        .nth(i)
        .map(|s| s.parse().expect("a whole number"))
        .unwrap_or(default)
}
