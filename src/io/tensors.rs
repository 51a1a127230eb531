//! Named, shaped tensors in a safetensors file, written beside an HDF5 weight file so that
//! PyTorch (`safetensors.torch.load_file`) or NumPy can rebuild a network without knowing the
//! flat layout of `src/nn/`. The architecture travels in the file's `__metadata__` (string
//! values, JSON where structured). Written atomically, like every other output.
use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use safetensors::Dtype;
use safetensors::tensor::TensorView;

use crate::io::store::{StoreError, StoreWriter};

/// One tensor: little-endian bytes of `dtype` in row-major order.
struct Entry {
    dtype: Dtype,
    shape: Vec<usize>,
    bytes: Vec<u8>,
    /// The f32 values, kept for the HDF5 copy.
    f32s: Option<Vec<f32>>,
}

/// Collects tensors and metadata, then writes them in one atomic step.
#[derive(Default)]
pub struct NamedTensors {
    tensors: BTreeMap<String, Entry>,
    metadata: BTreeMap<String, String>,
}

fn check_shape(name: &str, shape: &[usize], len: usize) {
    assert_eq!(
        shape.iter().product::<usize>(),
        len,
        "tensor {name}: shape {shape:?} does not hold {len} values"
    );
}

impl NamedTensors {
    pub fn new() -> NamedTensors {
        NamedTensors::default()
    }

    /// A float tensor of `shape` (row-major `data`).
    pub fn f32(&mut self, name: &str, shape: &[usize], data: &[f32]) -> &mut Self {
        check_shape(name, shape, data.len());
        let bytes = data.iter().flat_map(|x| x.to_le_bytes()).collect();
        self.tensors.insert(
            name.to_string(),
            Entry {
                dtype: Dtype::F32,
                shape: shape.to_vec(),
                bytes,
                f32s: Some(data.to_vec()),
            },
        );
        self
    }

    /// An integer tensor (indices: the elites, …).
    pub fn i64(&mut self, name: &str, shape: &[usize], data: &[i64]) -> &mut Self {
        check_shape(name, shape, data.len());
        let bytes = data.iter().flat_map(|x| x.to_le_bytes()).collect();
        self.tensors.insert(
            name.to_string(),
            Entry {
                dtype: Dtype::I64,
                shape: shape.to_vec(),
                bytes,
                f32s: None,
            },
        );
        self
    }

    /// A metadata string.
    pub fn meta(&mut self, key: &str, value: impl Into<String>) -> &mut Self {
        self.metadata.insert(key.to_string(), value.into());
        self
    }

    /// A metadata value as JSON text.
    pub fn meta_json<T: serde::Serialize + ?Sized>(&mut self, key: &str, v: &T) -> &mut Self {
        let s = serde_json::to_string(v).expect("serialisable metadata");
        self.meta(key, s)
    }

    /// Tensor names, sorted.
    pub fn names(&self) -> Vec<&str> {
        self.tensors.keys().map(|s| s.as_str()).collect()
    }

    /// The safetensors file as bytes.
    pub fn to_bytes(&self) -> Result<Vec<u8>, safetensors::SafeTensorError> {
        let views = self
            .tensors
            .iter()
            .map(|(k, e)| {
                Ok((
                    k.clone(),
                    TensorView::new(e.dtype, e.shape.clone(), &e.bytes)?,
                ))
            })
            .collect::<Result<Vec<_>, safetensors::SafeTensorError>>()?;
        let meta: HashMap<String, String> = self.metadata.clone().into_iter().collect();
        safetensors::serialize(views, Some(meta)).map(sorted_header)
    }

    /// Writes the file atomically.
    pub fn write(&self, path: &Path) -> Result<(), StoreError> {
        let bytes = self.to_bytes().map_err(|e| StoreError::File {
            file: path.to_path_buf(),
            problem: format!("safetensors: {e}"),
        })?;
        crate::io::write_bytes(path, &bytes).map_err(|e| StoreError::File {
            file: path.to_path_buf(),
            problem: e.to_string(),
        })
    }

    /// Adds every float tensor, with its shape, to an HDF5 store under `group/NAME`, and every
    /// integer one as indices.
    pub fn add_to_store(&self, w: &mut StoreWriter, group: &str) {
        for (k, e) in &self.tensors {
            let key = format!("{group}/{k}");
            match &e.f32s {
                Some(v) => {
                    w.f32_shaped(&key, &e.shape, v);
                }
                None => {
                    let idx: Vec<u32> = e
                        .bytes
                        .chunks_exact(8)
                        .map(|b| i64::from_le_bytes(b.try_into().expect("8 bytes")) as u32)
                        .collect();
                    w.u32s(&key, &idx);
                }
            }
        }
    }
}

/// `w` stored `rows × cols` row-major, returned as `cols × rows` row-major.
pub fn transposed(w: &[f32], rows: usize, cols: usize) -> Vec<f32> {
    assert_eq!(w.len(), rows * cols);
    let mut t = vec![0.0; w.len()];
    for r in 0..rows {
        for c in 0..cols {
            t[c * rows + r] = w[r * cols + c];
        }
    }
    t
}

/// The path of the safetensors file beside an HDF5 file (`model.h5` → `model.safetensors`).
pub fn beside(h5: &Path) -> std::path::PathBuf {
    h5.with_extension("safetensors")
}

/// The file with its JSON header's keys in sorted order: safetensors writes the metadata from a
/// `HashMap`, whose order changes from process to process, and the same weights should be the
/// same bytes. The data offsets are relative to the data, so they stay valid.
fn sorted_header(bytes: Vec<u8>) -> Vec<u8> {
    let parsed = bytes.get(..8).and_then(|n| {
        let n = u64::from_le_bytes(n.try_into().ok()?) as usize;
        let header = bytes.get(8..8 + n)?;
        let v: serde_json::Value = serde_json::from_slice(header).ok()?;
        Some((n, serde_json::to_string(&v).ok()?))
    });
    let Some((n, mut header)) = parsed else {
        return bytes;
    };
    // The data starts 8-byte aligned, as safetensors pads it.
    while header.len() % 8 != 0 {
        header.push(' ');
    }
    let mut out = Vec::with_capacity(8 + header.len() + bytes.len() - 8 - n);
    out.extend_from_slice(&(header.len() as u64).to_le_bytes());
    out.extend_from_slice(header.as_bytes());
    out.extend_from_slice(&bytes[8 + n..]);
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_with_shapes_and_metadata() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("t.safetensors");
        let mut t = NamedTensors::new();
        t.f32("a.weight", &[2, 3], &[1.0, 2.0, 3.0, 4.0, 5.0, 6.0])
            .i64("elites", &[2], &[0, 3])
            .meta("activation", "relu")
            .meta_json("sizes", &[3usize, 2]);
        t.write(&p).unwrap();
        let bytes = std::fs::read(&p).unwrap();
        let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
        let a = st.tensor("a.weight").unwrap();
        assert_eq!((a.dtype(), a.shape()), (Dtype::F32, &[2usize, 3][..]));
        assert_eq!(&a.data()[4..8], &2.0f32.to_le_bytes());
        assert_eq!(st.tensor("elites").unwrap().dtype(), Dtype::I64);
        let (_, m) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
        let m = m.metadata().clone().unwrap();
        assert_eq!(m["activation"], "relu");
        assert_eq!(m["sizes"], "[3,2]");
        assert_eq!(
            transposed(&[1.0, 2.0, 3.0, 4.0, 5.0, 6.0], 2, 3),
            vec![1.0, 4.0, 2.0, 5.0, 3.0, 6.0]
        );
    }

    /// The same tensors and metadata are the same bytes, whatever order the metadata's map
    /// iterates in, and the file still reads.
    #[test]
    fn the_same_weights_are_the_same_bytes() {
        let bytes = || {
            let mut t = NamedTensors::new();
            t.f32("w", &[1, 3], &[1.0, 2.0, 3.0]);
            for k in [
                "zeta", "alpha", "mid", "beta", "omega", "gamma", "kappa", "delta",
            ] {
                t.meta(k, k);
            }
            t.to_bytes().unwrap()
        };
        let first = bytes();
        for _ in 0..8 {
            assert_eq!(bytes(), first);
        }
        let st = safetensors::SafeTensors::deserialize(&first).unwrap();
        assert_eq!(st.tensor("w").unwrap().data(), &first[first.len() - 12..]);
        let (_, m) = safetensors::SafeTensors::read_metadata(&first).unwrap();
        assert_eq!(m.metadata().clone().unwrap()["kappa"], "kappa");
    }
}
