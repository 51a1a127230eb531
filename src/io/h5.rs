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
pub(crate) fn open_existing(path: &Path) -> Result<hdf5::File, String> {
    match std::fs::metadata(path) {
        Err(_) => return Err("no such file".into()),
        // A FIFO or a device would block HDF5's read, or feed it bytes that are not a file.
        Ok(m) if !m.is_file() => {
            return Err(if m.is_dir() {
                "a directory, not an HDF5 file".into()
            } else {
                "not a regular file (a FIFO, socket or device), so not read as HDF5".into()
            });
        }
        Ok(_) => {}
    }
    open(path).map_err(|e| format!("not a readable HDF5 file ({e})"))
}

/// Deflate cannot shrink data more than about 1032:1, so a compressed dataset claiming more
/// than this many bytes per stored byte has a corrupt header (or a filter we would not trust).
const MAX_COMPRESSION: u64 = 1100;

/// The number of elements of `d`, after checking that its claimed shape could be backed by
/// what the file stores. A corrupt or hostile header can claim any shape; reading it would
/// allocate shape × element size bytes before HDF5 notices that the data is not there.
pub(crate) fn checked_len(d: &hdf5::Dataset, file_size: u64) -> Result<usize, String> {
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
pub(crate) fn utf8(bytes: &[u8]) -> Result<String, String> {
    String::from_utf8(bytes.to_vec()).map_err(|e| format!("invalid UTF-8 ({e})"))
}

/// Size of the file on disk, the upper bound of what any dataset in it can store.
pub(crate) fn file_size(path: &Path) -> u64 {
    std::fs::metadata(path).map(|m| m.len()).unwrap_or(0)
}

/// Checks the global-heap references of a variable-length string dataset before HDF5 reads
/// them. HDF5 1.10 trusts a heap object's index and size (it only asserts them), so a corrupt
/// byte in a heap collection makes `H5Dread` read out of bounds and crash the process; no
/// error can be caught after that. Assumes the default 8-byte offsets and lengths, little
/// endian (what HDF5 and h5py write); anything else is refused rather than risked.
pub(crate) fn check_vlen_refs(
    path: &Path,
    d: &hdf5::Dataset,
    file_size: u64,
) -> Result<(), String> {
    use std::collections::HashMap;
    use std::collections::hash_map::Entry;
    use std::io::{Read, Seek, SeekFrom};

    let n = checked_len(d, file_size)?;
    if n == 0 {
        // Nothing to read, and no storage allocated (so no offset either).
        return Ok(());
    }
    // On disk each string is 16 bytes (length, heap collection address, object index),
    // whatever the in-memory type size.
    let Some(offset) = d.offset() else {
        return Err("variable-length strings not stored contiguously (cannot be checked)".into());
    };
    let mut file = std::fs::File::open(path).map_err(|e| e.to_string())?;
    let mut read_at = |at: u64, len: u64| -> Result<Vec<u8>, String> {
        if at.checked_add(len).is_none_or(|end| end > file_size) {
            return Err(format!("points past the end of the file (offset {at})"));
        }
        let mut buf = vec![0u8; len as usize];
        file.seek(SeekFrom::Start(at))
            .and_then(|_| file.read_exact(&mut buf))
            .map_err(|e| e.to_string())?;
        Ok(buf)
    };
    let refs = read_at(offset, n as u64 * 16)?;
    let mut heaps: HashMap<u64, HashMap<u16, u64>> = HashMap::new();
    for (row, r) in refs.chunks_exact(16).enumerate() {
        let len = u32::from_le_bytes([r[0], r[1], r[2], r[3]]) as u64;
        let addr = u64_at(r, 4);
        let idx = u32::from_le_bytes([r[12], r[13], r[14], r[15]]);
        if addr == 0 && len == 0 {
            continue;
        }
        let bad = |p: String| format!("row {row}: corrupt string storage ({p})");
        let objects = match heaps.entry(addr) {
            Entry::Occupied(e) => e.into_mut(),
            Entry::Vacant(slot) => {
                let head = read_at(addr, 16).map_err(bad)?;
                let size = u64_at(&head, 8);
                if &head[..4] != b"GCOL" || head[4] != 1 || size < 16 {
                    return Err(bad(format!("no heap collection at {addr}")));
                }
                let heap = read_at(addr, size).map_err(bad)?;
                slot.insert(heap_objects(&heap, size).map_err(bad)?)
            }
        };
        let size = u16::try_from(idx)
            .ok()
            .and_then(|i| objects.get(&i).copied());
        if size != Some(len) {
            return Err(bad(format!("heap object {idx} of {len} bytes not found")));
        }
    }
    Ok(())
}

fn u64_at(b: &[u8], i: usize) -> u64 {
    u64::from_le_bytes(b[i..i + 8].try_into().unwrap_or([0; 8]))
}

/// The sizes of a global heap collection's objects, by id. Walked as HDF5 walks it when it
/// loads the collection: an object (id > 0) takes a 16-byte header plus its size rounded up to
/// 8; a free-space block (id 0) takes its size, header included. A block that does not advance
/// the walk (a free-space size below 16) makes HDF5 1.10 loop forever, so every step must
/// advance and stay inside the collection.
fn heap_objects(heap: &[u8], size: u64) -> Result<std::collections::HashMap<u16, u64>, String> {
    let mut objects = std::collections::HashMap::new();
    let mut p = 16usize;
    while p + 16 <= heap.len() {
        let id = u16::from_le_bytes([heap[p], heap[p + 1]]);
        let obj = u64_at(heap, p + 8);
        let need = if id == 0 {
            Some(obj).filter(|&n| n >= 16)
        } else {
            obj.checked_add(7).map(|x| x / 8 * 8 + 16)
        };
        let need = need
            .filter(|&need| p as u64 + need <= size)
            .ok_or_else(|| {
                if id == 0 {
                    format!("free space of {obj} bytes at {p} in its collection")
                } else {
                    format!("heap object {id} overruns its collection")
                }
            })?;
        if id != 0 && objects.insert(id, obj).is_some() {
            return Err(format!("heap object {id} twice in its collection"));
        }
        p += need as usize;
    }
    Ok(objects)
}
