//! Named arrays in one HDF5 file: weights, optimiser moments, replay buffers, RNG states. A
//! researcher can open any of them with h5py. Files are written atomically; reads check every
//! array's length and name the file and key when something is off.
use std::path::{Path, PathBuf};

use hdf5::types::{TypeDescriptor, VarLenUnicode};
use ndarray::{ArrayView1, ArrayViewD, IxDyn};

use crate::io::atomic::write_atomically;

#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    #[error("{file}: `{key}`: {problem}")]
    Key {
        file: PathBuf,
        key: String,
        problem: String,
    },
    #[error("{file}: {problem}")]
    File { file: PathBuf, problem: String },
}

impl From<std::io::Error> for StoreError {
    fn from(e: std::io::Error) -> StoreError {
        StoreError::File {
            file: PathBuf::new(),
            problem: e.to_string(),
        }
    }
}

/// Collects arrays in memory, then writes them in one atomic step.
#[derive(Default)]
pub struct StoreWriter {
    /// Name, shape (empty: 1-D) and values.
    f32s: Vec<(String, Vec<usize>, Vec<f32>)>,
    u64s: Vec<(String, u64)>,
    u8s: Vec<(String, Vec<u8>)>,
    u32s: Vec<(String, Vec<u32>)>,
    strs: Vec<(String, String)>,
}

impl StoreWriter {
    pub fn new() -> StoreWriter {
        StoreWriter::default()
    }
    pub fn f32(&mut self, key: &str, data: &[f32]) -> &mut Self {
        self.f32s.push((key.to_string(), Vec::new(), data.to_vec()));
        self
    }
    /// A float array with a shape (row-major); readers see its values flat.
    pub fn f32_shaped(&mut self, key: &str, shape: &[usize], data: &[f32]) -> &mut Self {
        assert_eq!(
            shape.iter().product::<usize>(),
            data.len(),
            "{key}: shape {shape:?} does not hold {} values",
            data.len()
        );
        self.f32s
            .push((key.to_string(), shape.to_vec(), data.to_vec()));
        self
    }
    /// A scalar count (an optimiser's step, …).
    pub fn u64(&mut self, key: &str, value: u64) -> &mut Self {
        self.u64s.push((key.to_string(), value));
        self
    }
    pub fn bools(&mut self, key: &str, data: &[bool]) -> &mut Self {
        self.u8s
            .push((key.to_string(), data.iter().map(|&b| b as u8).collect()));
        self
    }
    /// Indices (row numbers of a bootstrap, …).
    pub fn u32s(&mut self, key: &str, data: &[u32]) -> &mut Self {
        self.u32s.push((key.to_string(), data.to_vec()));
        self
    }
    /// A UTF-8 string (JSON for structured values: configs, RNG states, counters).
    pub fn text(&mut self, key: &str, s: &str) -> &mut Self {
        self.strs.push((key.to_string(), s.to_string()));
        self
    }
    pub fn json<T: serde::Serialize>(&mut self, key: &str, v: &T) -> &mut Self {
        let s = serde_json::to_string(v).expect("serialisable state");
        self.text(key, &s)
    }

    pub fn write(&self, path: &Path) -> Result<(), StoreError> {
        write_atomically(path, |tmp| self.write_to(tmp, path)).map_err(|e| match e {
            StoreError::File { problem, .. } => StoreError::File {
                file: path.to_path_buf(),
                problem,
            },
            other => other,
        })
    }

    fn write_to(&self, tmp: &Path, shown: &Path) -> Result<(), StoreError> {
        let err = |key: &str, e: hdf5::Error| StoreError::Key {
            file: shown.to_path_buf(),
            key: key.to_string(),
            problem: e.to_string(),
        };
        let f = crate::io::h5::create(tmp).map_err(|e| err("/", e))?;
        let group_of = |key: &str| -> Result<hdf5::Group, StoreError> {
            let mut g: hdf5::Group = (*f).clone();
            if let Some((dirs, _)) = key.rsplit_once('/') {
                for part in dirs.split('/') {
                    g = if g.link_exists(part) {
                        g.group(part)
                    } else {
                        g.create_group(part)
                    }
                    .map_err(|e| err(key, e))?;
                }
            }
            Ok(g)
        };
        let leaf = |key: &str| key.rsplit('/').next().unwrap().to_string();
        for (k, shape, v) in &self.f32s {
            let b = group_of(k)?.new_dataset_builder();
            if shape.is_empty() {
                b.with_data(ArrayView1::from(v)).create(leaf(k).as_str())
            } else {
                let a = ArrayViewD::from_shape(IxDyn(shape), v).expect("shape checked when added");
                b.with_data(a).create(leaf(k).as_str())
            }
            .map_err(|e| err(k, e))?;
        }
        for (k, v) in &self.u64s {
            let d = group_of(k)?
                .new_dataset::<u64>()
                .create(leaf(k).as_str())
                .map_err(|e| err(k, e))?;
            d.write_scalar(v).map_err(|e| err(k, e))?;
        }
        for (k, v) in &self.u32s {
            group_of(k)?
                .new_dataset_builder()
                .with_data(ArrayView1::from(v))
                .create(leaf(k).as_str())
                .map_err(|e| err(k, e))?;
        }
        for (k, v) in &self.u8s {
            group_of(k)?
                .new_dataset_builder()
                .with_data(ArrayView1::from(v))
                .create(leaf(k).as_str())
                .map_err(|e| err(k, e))?;
        }
        for (k, v) in &self.strs {
            let s: VarLenUnicode = v.parse().map_err(|e| StoreError::Key {
                file: shown.to_path_buf(),
                key: k.clone(),
                problem: format!("{e:?}"),
            })?;
            let d = group_of(k)?
                .new_dataset::<VarLenUnicode>()
                .create(leaf(k).as_str())
                .map_err(|e| err(k, e))?;
            d.write_scalar(&s).map_err(|e| err(k, e))?;
        }
        f.close().map_err(|e| err("/", e))?;
        Ok(())
    }
}

/// What a key must hold.
#[derive(Clone, Copy, Debug)]
enum Class {
    Number,
    Text,
}

impl Class {
    fn name(self) -> &'static str {
        match self {
            Class::Number => "a numeric array",
            Class::Text => "a UTF-8 string",
        }
    }
}

pub struct StoreReader {
    path: PathBuf,
    file: hdf5::File,
    file_size: u64,
}

impl StoreReader {
    pub fn open(path: &Path) -> Result<StoreReader, StoreError> {
        let file = crate::io::h5::open_existing(path).map_err(|problem| StoreError::File {
            file: path.to_path_buf(),
            problem,
        })?;
        Ok(StoreReader {
            path: path.to_path_buf(),
            file,
            file_size: crate::io::h5::file_size(path),
        })
    }

    fn err(&self, key: &str, problem: impl Into<String>) -> StoreError {
        StoreError::Key {
            file: self.path.clone(),
            key: key.to_string(),
            problem: problem.into(),
        }
    }

    /// The dataset, its element count checked against the file's size (so that no read can
    /// allocate more than the file could hold) and its type class against `want`.
    fn dataset(&self, key: &str, want: Class) -> Result<(hdf5::Dataset, usize), StoreError> {
        if !self.has(key) {
            return Err(self.err(key, "missing"));
        }
        let d = self
            .file
            .dataset(key)
            .map_err(|e| self.err(key, e.to_string()))?;
        let desc = d
            .dtype()
            .and_then(|t| t.to_descriptor())
            .map_err(|e| self.err(key, format!("unreadable type ({e})")))?;
        let ok = match want {
            Class::Number => matches!(
                desc,
                TypeDescriptor::Float(_) | TypeDescriptor::Integer(_) | TypeDescriptor::Unsigned(_)
            ),
            Class::Text => matches!(
                desc,
                TypeDescriptor::VarLenUnicode | TypeDescriptor::VarLenAscii
            ),
        };
        if !ok {
            return Err(self.err(key, format!("type {desc:?}, expected {}", want.name())));
        }
        let n = crate::io::h5::checked_len(&d, self.file_size).map_err(|p| self.err(key, p))?;
        if let Class::Text = want {
            crate::io::h5::check_vlen_refs(&self.path, &d, self.file_size)
                .map_err(|p| self.err(key, p))?;
        }
        Ok((d, n))
    }

    /// Checks, before a network is built from a file's config, that `key` holds as many values
    /// as that config needs (`None`: the config describes no buildable network).
    pub fn expect_len(&self, key: &str, needed: Option<usize>) -> Result<(), StoreError> {
        let stored = self.len(key)?;
        match needed {
            Some(n) if n == stored => Ok(()),
            Some(n) => Err(self.err(
                key,
                format!("has {stored} values, its stored config needs {n}"),
            )),
            None => Err(self.err(
                key,
                format!("has {stored} values, its stored config describes no valid network"),
            )),
        }
    }

    /// A problem with the stored value of `key` found by the caller.
    pub fn invalid(&self, key: &str, problem: impl Into<String>) -> StoreError {
        self.err(key, problem)
    }

    /// How many values `key` holds, without reading them.
    pub fn len(&self, key: &str) -> Result<usize, StoreError> {
        Ok(self.dataset(key, Class::Number)?.1)
    }

    pub fn has(&self, key: &str) -> bool {
        // link_exists on a nested path fails when a parent is absent; walk it.
        let mut prefix = String::new();
        for part in key.split('/') {
            if !prefix.is_empty() {
                prefix.push('/');
            }
            prefix.push_str(part);
            if !self.file.link_exists(&prefix) {
                return false;
            }
        }
        true
    }

    /// A float array that must hold exactly `len` values (None: any length).
    pub fn f32(&self, key: &str, len: Option<usize>) -> Result<Vec<f32>, StoreError> {
        let v = self
            .dataset(key, Class::Number)?
            .0
            .read_raw::<f32>()
            .map_err(|e| self.err(key, e.to_string()))?;
        if let Some(n) = len
            && v.len() != n
        {
            return Err(self.err(key, format!("has {} values, expected {n}", v.len())));
        }
        if let Some(i) = v.iter().position(|x| !x.is_finite()) {
            return Err(self.err(key, format!("non-finite value at index {i}")));
        }
        Ok(v)
    }

    /// A scalar count written by [`StoreWriter::u64`].
    pub fn u64(&self, key: &str) -> Result<u64, StoreError> {
        let (d, n) = self.dataset(key, Class::Number)?;
        if n != 1 {
            return Err(self.err(key, format!("has {n} values, expected one")));
        }
        d.read_raw::<u64>()
            .map_err(|e| self.err(key, e.to_string()))?
            .first()
            .copied()
            .ok_or_else(|| self.err(key, "empty"))
    }

    pub fn bools(&self, key: &str, len: usize) -> Result<Vec<bool>, StoreError> {
        let v = self
            .dataset(key, Class::Number)?
            .0
            .read_raw::<u8>()
            .map_err(|e| self.err(key, e.to_string()))?;
        if v.len() != len {
            return Err(self.err(key, format!("has {} values, expected {len}", v.len())));
        }
        Ok(v.into_iter().map(|b| b != 0).collect())
    }

    /// An index array that must hold exactly `len` values.
    pub fn u32s(&self, key: &str, len: usize) -> Result<Vec<u32>, StoreError> {
        let (d, n) = self.dataset(key, Class::Number)?;
        if n != len {
            return Err(self.err(key, format!("has {n} values, expected {len}")));
        }
        d.read_raw::<u32>()
            .map_err(|e| self.err(key, e.to_string()))
    }

    pub fn text(&self, key: &str) -> Result<String, StoreError> {
        let s = self
            .dataset(key, Class::Text)?
            .0
            .read_scalar::<VarLenUnicode>()
            .map_err(|e| self.err(key, e.to_string()))?;
        crate::io::h5::utf8(s.as_bytes()).map_err(|p| self.err(key, p))
    }

    pub fn json<T: serde::de::DeserializeOwned>(&self, key: &str) -> Result<T, StoreError> {
        let s = self.text(key)?;
        serde_json::from_str(&s).map_err(|e| self.err(key, e.to_string()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A corrupt global heap that HDF5 1.10 would walk forever (a free-space block that does
    /// not advance, behind an object whose size grew by one) is refused before HDF5 reads it.
    #[test]
    fn strings_behind_a_heap_hdf5_would_loop_on_are_refused() {
        let dir = tempfile::tempdir().unwrap();
        let good = dir.path().join("g.h5");
        StoreWriter::new()
            .text("a", "first string")
            .text("b", &"x".repeat(112))
            .write(&good)
            .unwrap();
        let bytes = std::fs::read(&good).unwrap();
        let at = bytes.windows(4).position(|w| w == b"GCOL").unwrap();
        let u64_at = |b: &[u8], i: usize| u64::from_le_bytes(b[i..i + 8].try_into().unwrap());
        // The second object's size field.
        let first = u64_at(&bytes, at + 16 + 8) as usize;
        let second = at + 16 + first.div_ceil(8) * 8 + 16;
        assert_eq!(u64_at(&bytes, second + 8), 112);
        let bad = dir.path().join("b.h5");
        let mut b = bytes.clone();
        b[second + 8] = 113;
        std::fs::write(&bad, &b).unwrap();
        let r = StoreReader::open(&bad).unwrap();
        let e = r.text("a").unwrap_err().to_string();
        assert!(e.contains("`a`") && e.contains("free space"), "{e}");
        // A free-space block of size 0 after the last object.
        let free = second + 16 + 112;
        let mut b = bytes;
        assert_eq!(u16::from_le_bytes([b[free], b[free + 1]]), 0);
        b[free + 8..free + 16].fill(0);
        std::fs::write(&bad, &b).unwrap();
        assert!(StoreReader::open(&bad).unwrap().text("a").is_err());
        assert_eq!(
            StoreReader::open(&good).unwrap().text("a").unwrap(),
            "first string"
        );
    }

    const FLOATS: [f64; 4] = [
        0.496_865_017_164_146_44,
        -3.562_036_622_953_279,
        1e-300,
        0.1,
    ];

    #[test]
    fn round_trip_and_errors_name_keys() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("s.h5");
        StoreWriter::new()
            .f32("actor/params", &[1.0, 2.5, -3.0])
            .bools("replay/done", &[true, false])
            .f32_shaped("tensors/w", &[2, 3], &[1.0, 2.0, 3.0, 4.0, 5.0, 6.0])
            .u64("opt/step", 1 << 40)
            .json("rng", &crate::rng::Rng::new(3))
            .json("floats", &FLOATS)
            .text("note", "hello")
            .write(&p)
            .unwrap();
        let r = StoreReader::open(&p).unwrap();
        // JSON values come back as the bits written (a policy's evaluation std read one ulp
        // off with serde_json's default float parser).
        let floats: Vec<f64> = r.json("floats").unwrap();
        assert_eq!(
            floats.iter().map(|x| x.to_bits()).collect::<Vec<_>>(),
            FLOATS.iter().map(|x| x.to_bits()).collect::<Vec<_>>()
        );
        assert_eq!(
            r.f32("actor/params", Some(3)).unwrap(),
            vec![1.0, 2.5, -3.0]
        );
        assert_eq!(r.bools("replay/done", 2).unwrap(), vec![true, false]);
        assert_eq!(r.f32("tensors/w", Some(6)).unwrap()[4], 5.0);
        assert_eq!(r.file.dataset("tensors/w").unwrap().shape(), vec![2, 3]);
        assert_eq!(r.u64("opt/step").unwrap(), 1 << 40);
        assert_eq!(
            r.json::<crate::rng::Rng>("rng").unwrap(),
            crate::rng::Rng::new(3)
        );
        assert_eq!(r.text("note").unwrap(), "hello");
        let e = r.f32("actor/params", Some(4)).unwrap_err().to_string();
        assert!(
            e.contains("s.h5") && e.contains("`actor/params`") && e.contains("expected 4"),
            "{e}"
        );
        let e = r.f32("critic/params", None).unwrap_err().to_string();
        assert!(e.contains("`critic/params`: missing"), "{e}");
    }
}
