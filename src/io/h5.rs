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
