//! What the profiling probes share: their positional arguments and the binary's allocator.

/// The `i`-th command-line argument as a whole number, `default` when it is absent.
pub fn arg(i: usize, default: usize) -> usize {
    std::env::args()
        .nth(i)
        .map(|s| s.parse().expect("a whole number"))
        .unwrap_or(default)
}

/// The binary's allocator, so that the probes see the memory the commands see.
#[global_allocator]
static ALLOC: mopo_rex::nn::huge_pages::HugePages = mopo_rex::nn::huge_pages::HugePages;
