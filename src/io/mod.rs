//! File I/O shared by every stage: atomic writes, HDF5 without file locks, the tensor store
//! behind checkpoints and weight files, streamed CSV logs, progress
//! lines for batch logs, TensorBoard event files, named weight tensors (safetensors) and the
//! process's memory use.
pub mod atomic;
pub mod csv_log;
pub mod h5;
pub mod host;
pub mod memory;
pub mod out_lock;
pub mod progress;
pub mod store;
pub mod table;
pub mod tensorboard;
pub mod tensors;

pub use atomic::{write_bytes, write_text};
pub use csv_log::CsvLog;
