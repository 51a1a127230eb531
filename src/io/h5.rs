//! Opening HDF5 files, always without HDF5's own file locks. Every file the tool writes is
//! written to a temporary name and renamed into place, so the locks protect nothing here; and
//! they break reads when a process that has an HDF5 file open forks a child (the child inherits
//! the locked descriptor until it exits) — which the pipeline runner and the test harness do.
use std::path::Path;

fn builder() -> hdf5::FileBuilder {
    let mut b = hdf5::File::with_options();
    b.with_fapl(|p| p.file_locking(false));
    b
}

pub fn open(path: &Path) -> hdf5::Result<hdf5::File> {
    builder().open(path)
}

pub fn create(path: &Path) -> hdf5::Result<hdf5::File> {
    builder().create(path)
}

pub fn open_rw(path: &Path) -> hdf5::Result<hdf5::File> {
    builder().open_rw(path)
}

/// Opens a file that must exist and be HDF5; the error says which of the two it is not.
pub fn open_existing(path: &Path) -> Result<hdf5::File, String> {
    if !path.exists() {
        return Err("no such file".into());
    }
    open(path).map_err(|e| format!("not a readable HDF5 file ({e})"))
}

/// Deflate cannot shrink data more than about 1032:1, so a compressed dataset claiming more
/// than this many bytes per stored byte has a corrupt header (or a filter we would not trust).
const MAX_COMPRESSION: u64 = 1100;

/// The number of elements of `d`, after checking that its claimed shape could be backed by
/// what the file stores. A corrupt or hostile header can claim any shape; reading it would
/// allocate shape × element size bytes before HDF5 notices that the data is not there.
pub fn checked_len(d: &hdf5::Dataset, file_size: u64) -> Result<usize, String> {
    let shape = d.shape();
    let elems = shape
        .iter()
        .try_fold(1usize, |acc, &x| acc.checked_mul(x))
        .ok_or_else(|| format!("shape {shape:?} overflows"))?;
    let elem_size = d
        .dtype()
        .map_err(|e| format!("unreadable type ({e})"))?
        .size() as u64;
    let claimed = (elems as u64)
        .checked_mul(elem_size)
        .ok_or_else(|| format!("shape {shape:?} overflows"))?;
    let stored = d.storage_size().min(file_size);
    let ratio = if d.filters().is_empty() {
        1
    } else {
        MAX_COMPRESSION
    };
    if claimed > stored.saturating_mul(ratio) {
        return Err(format!(
            "shape {shape:?} claims {claimed} bytes, the file stores {stored} bytes for it \
             (truncated or corrupt file)"
        ));
    }
    Ok(elems)
}

/// HDF5 strings are not checked for valid UTF-8 by the `hdf5` crate (its `as_str` assumes it),
/// so a corrupt byte must be caught here before the string is used.
pub fn utf8(bytes: &[u8]) -> Result<String, String> {
    String::from_utf8(bytes.to_vec()).map_err(|e| format!("invalid UTF-8 ({e})"))
}

/// Size of the file on disk, the upper bound of what any dataset in it can store.
pub fn file_size(path: &Path) -> u64 {
    std::fs::metadata(path).map(|m| m.len()).unwrap_or(0)
}
