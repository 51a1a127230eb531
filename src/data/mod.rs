//! Stage 2 — offline data: the in-memory [`Dataset`], its HDF5 file format (D4RL layout),
//! export to and import from Minari datasets,
//! collection with a behaviour policy, combination into multi-demonstrator sets, and
//! re-simulation checks. Uses `env`; knows nothing of learning.
pub mod collect;
pub mod combine;
pub mod dataset;
pub mod hdf5_io;
pub mod minari;
pub mod training_sets;
pub mod verify;

pub use dataset::{DataError, Dataset, DomainStats, Metadata};
pub use training_sets::load_training_sets;
