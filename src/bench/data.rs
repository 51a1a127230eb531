//! `bench memory`: what a dataset costs in memory once loaded, against its arrays' own size.
use std::path::Path;

use crate::data::{DataError, hdf5_io};
use crate::io::memory::{mib, peak_rss_bytes, rss_bytes};

#[derive(Clone, Debug, serde::Serialize)]
pub(crate) struct MemoryBench {
    pub file: String,
    pub rows: usize,
    pub file_mib: f64,
    /// The row arrays at their element sizes.
    pub array_mib: f64,
    /// Resident set growth from before the read to after it (the dataset held).
    pub resident_mib: f64,
    /// Peak resident set growth during the read (transient copies included).
    pub peak_mib: f64,
    pub resident_over_arrays: f64,
    pub peak_over_arrays: f64,
}

/// Reads `path` once and measures the process's memory around it (Linux `/proc`).
pub(crate) fn bench_memory(path: &Path) -> Result<MemoryBench, DataError> {
    let before = rss_bytes().unwrap_or(0);
    let ds = hdf5_io::read(path)?;
    let held = rss_bytes().unwrap_or(0).saturating_sub(before);
    let peak = peak_rss_bytes().unwrap_or(0).saturating_sub(before);
    let arrays = ds.array_bytes() as f64;
    let r = MemoryBench {
        file: path.display().to_string(),
        rows: ds.len(),
        file_mib: std::fs::metadata(path).map_or(0.0, |m| mib(m.len())),
        array_mib: arrays / (1024.0 * 1024.0),
        resident_mib: mib(held),
        peak_mib: mib(peak),
        resident_over_arrays: held as f64 / arrays,
        peak_over_arrays: peak as f64 / arrays,
    };
    drop(ds);
    Ok(r)
}
