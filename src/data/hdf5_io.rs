//! Datasets as HDF5 files in the D4RL layout (REFERENCE §4.2).
//!
//! Written: `observations` (N×17), `actions` (N×6), `rewards` (N), `next_observations` (N×17),
//! `terminals`, `timeouts` (N, bool) as float32 / bool; `domains` (N, int32); `infos/qpos`,
//! `infos/qvel` (N×9, float64, so that `data verify` can re-simulate exactly); `metadata/*`
//! scalar datasets (D4RL keeps its metadata the same way).
//!
//! Read: our files and real D4RL files unchanged — float32 or float64 arrays, `(N,)` or `(N, 1)`
//! vectors, `next_observations` optional (derived within episodes, as OfflineRL-Kit does, dropping
//! each episode's last row), `timeouts` optional (every 1000th step of an episode, as
//! `d4rl.qlearning_dataset` assumes), `domains` optional (one domain for the whole file).
use std::collections::BTreeMap;
use std::path::Path;

use hdf5::types::{TypeDescriptor, VarLenAscii, VarLenUnicode};
use ndarray::{ArrayView1, ArrayView2};

use super::dataset::{DataError, Dataset, Metadata};
use crate::env::half_cheetah::MAX_EPISODE_STEPS;
use crate::env::{ACT_DIM, NQ, NV, OBS_DIM};
use crate::io::atomic::write_atomically;

fn h5err(file: &Path, key: &str, e: hdf5::Error) -> DataError {
    DataError::invalid(file, key, e.to_string())
}

/// Writes `ds` to `path` atomically (temp file + rename), after validating it.
pub fn write(path: &Path, ds: &Dataset) -> Result<(), DataError> {
    ds.validate(path)?;
    write_atomically(path, |tmp| write_unchecked(tmp, ds)).map_err(|e| retarget(e, path))
}

impl From<std::io::Error> for DataError {
    fn from(e: std::io::Error) -> DataError {
        // The path is filled in by `retarget` at the call site.
        DataError::File {
            file: Default::default(),
            problem: e.to_string(),
        }
    }
}

fn retarget(e: DataError, path: &Path) -> DataError {
    match e {
        DataError::Invalid { key, problem, .. } => DataError::Invalid {
            file: path.to_path_buf(),
            key,
            problem,
        },
        DataError::File { problem, .. } => DataError::File {
            file: path.to_path_buf(),
            problem,
        },
        other => other,
    }
}

fn write_unchecked(path: &Path, ds: &Dataset) -> Result<(), DataError> {
    let n = ds.len();
    let f = crate::io::h5::create(path).map_err(|e| h5err(path, "/", e))?;
    let put2 = |g: &hdf5::Group, key: &str, data: &[f32], cols: usize| -> Result<(), DataError> {
        let v = ArrayView2::from_shape((n, cols), data).expect("validated shape");
        g.new_dataset_builder()
            .with_data(v)
            .create(key)
            .map_err(|e| h5err(path, key, e))?;
        Ok(())
    };
    put2(&f, "observations", &ds.observations, OBS_DIM)?;
    put2(&f, "actions", &ds.actions, ACT_DIM)?;
    put2(&f, "next_observations", &ds.next_observations, OBS_DIM)?;
    let put1 = |key: &str, r: Result<hdf5::Dataset, hdf5::Error>| {
        r.map(|_| ()).map_err(|e| h5err(path, key, e))
    };
    put1(
        "rewards",
        f.new_dataset_builder()
            .with_data(ArrayView1::from(&ds.rewards))
            .create("rewards"),
    )?;
    put1(
        "terminals",
        f.new_dataset_builder()
            .with_data(ArrayView1::from(&ds.terminals))
            .create("terminals"),
    )?;
    put1(
        "timeouts",
        f.new_dataset_builder()
            .with_data(ArrayView1::from(&ds.timeouts))
            .create("timeouts"),
    )?;
    put1(
        "domains",
        f.new_dataset_builder()
            .with_data(ArrayView1::from(&ds.domains))
            .create("domains"),
    )?;
    if let (Some(qpos), Some(qvel)) = (&ds.qpos, &ds.qvel) {
        let infos = f
            .create_group("infos")
            .map_err(|e| h5err(path, "infos", e))?;
        for (key, q, w) in [("qpos", qpos, NQ), ("qvel", qvel, NV)] {
            let v = ArrayView2::from_shape((n, w), &q[..]).expect("validated shape");
            infos
                .new_dataset_builder()
                .with_data(v)
                .create(key)
                .map_err(|e| h5err(path, &format!("infos/{key}"), e))?;
        }
    }
    write_metadata(path, &f, &ds.metadata)?;
    // Closed explicitly (not on drop) so that everything is on disk before the rename.
    f.close().map_err(|e| h5err(path, "/", e))
}

fn write_metadata(path: &Path, f: &hdf5::File, m: &Metadata) -> Result<(), DataError> {
    let g = f
        .create_group("metadata")
        .map_err(|e| h5err(path, "metadata", e))?;
    let put_str = |key: &str, v: &str| -> Result<(), DataError> {
        let s: VarLenUnicode = v
            .parse()
            .map_err(|e| DataError::invalid(path, key, format!("{e:?}")))?;
        let d = g
            .new_dataset::<VarLenUnicode>()
            .create(key)
            .map_err(|e| h5err(path, key, e))?;
        d.write_scalar(&s).map_err(|e| h5err(path, key, e))
    };
    let put_int = |key: &str, v: i64| -> Result<(), DataError> {
        let d = g
            .new_dataset::<i64>()
            .create(key)
            .map_err(|e| h5err(path, key, e))?;
        d.write_scalar(&v).map_err(|e| h5err(path, key, e))
    };
    put_str("demonstrator", &m.demonstrator)?;
    put_str("algorithm", &m.algorithm)?;
    put_str("flavour", &m.flavour)?;
    put_str("tool_version", &m.tool_version)?;
    put_str("source", &m.source)?;
    put_int("training_steps", m.training_steps as i64)?;
    put_int("seed", m.seed as i64)?;
    put_int("episodes", m.episodes as i64)?;
    put_int("steps_per_episode", m.steps_per_episode as i64)?;
    put_int("deterministic", m.deterministic as i64)?;
    let ids: Vec<i32> = m.domain_names.keys().copied().collect();
    let names: Vec<VarLenUnicode> = m
        .domain_names
        .values()
        .map(|s| {
            s.parse()
                .map_err(|e| DataError::invalid(path, "metadata/domain_names", format!("{e:?}")))
        })
        .collect::<Result<_, _>>()?;
    g.new_dataset_builder()
        .with_data(ArrayView1::from(&ids))
        .create("domain_ids")
        .map_err(|e| h5err(path, "metadata/domain_ids", e))?;
    g.new_dataset_builder()
        .with_data(ArrayView1::from(&names))
        .create("domain_names")
        .map_err(|e| h5err(path, "metadata/domain_names", e))?;
    Ok(())
}

/// Reads and validates a dataset file (ours or D4RL's).
pub fn read(path: &Path) -> Result<Dataset, DataError> {
    let f = crate::io::h5::open_existing(path).map_err(|problem| DataError::File {
        file: path.to_path_buf(),
        problem,
    })?;
    let rewards = read_floats(path, &f, "rewards", None)?;
    let n = rewards.len();
    let observations = read_floats(path, &f, "observations", Some((n, OBS_DIM)))?;
    let actions = read_floats(path, &f, "actions", Some((n, ACT_DIM)))?;
    let terminals = read_flags(path, &f, "terminals", n)?.unwrap_or_else(|| vec![false; n]);
    let timeouts = match read_flags(path, &f, "timeouts", n)? {
        Some(t) => t,
        None => default_timeouts(&terminals),
    };
    let domains = if f.link_exists("domains") {
        let d = f
            .dataset("domains")
            .map_err(|e| h5err(path, "domains", e))?;
        check_vector_shape(path, "domains", &d.shape(), n)?;
        d.read_raw::<i32>().map_err(|e| h5err(path, "domains", e))?
    } else {
        vec![0; n]
    };
    let mut qpos = None;
    let mut qvel = None;
    if f.link_exists("infos") && f.link_exists("infos/qpos") && f.link_exists("infos/qvel") {
        qpos = Some(read_f64(path, &f, "infos/qpos", (n, NQ))?);
        qvel = Some(read_f64(path, &f, "infos/qvel", (n, NV))?);
    }
    let mut metadata = read_metadata(path, &f)?;
    if metadata.domain_names.is_empty() {
        let name = if metadata.demonstrator.is_empty() {
            path.file_stem()
                .map(|s| s.to_string_lossy().into_owned())
                .unwrap_or_default()
        } else {
            metadata.demonstrator.clone()
        };
        let mut ids = domains.clone();
        ids.sort_unstable();
        ids.dedup();
        for id in ids {
            metadata.domain_names.insert(id, name.clone());
        }
    }
    let has_next = f.link_exists("next_observations");
    let mut ds = Dataset {
        next_observations: if has_next {
            read_floats(path, &f, "next_observations", Some((n, OBS_DIM)))?
        } else {
            Vec::new()
        },
        observations,
        actions,
        rewards,
        terminals,
        timeouts,
        domains,
        qpos,
        qvel,
        metadata,
    };
    if !has_next {
        // Validate the columns that exist first so NaN is reported against its real key.
        ds.next_observations = ds.observations.clone();
        ds.validate(path)?;
        ds = derive_next_observations(&ds);
    }
    ds.validate(path)?;
    Ok(ds)
}

fn check_vector_shape(path: &Path, key: &str, shape: &[usize], n: usize) -> Result<(), DataError> {
    let ok = matches!(shape, [m] if *m == n) || matches!(shape, [m, 1] if *m == n);
    if ok {
        Ok(())
    } else {
        Err(DataError::invalid(
            path,
            key,
            format!("shape {shape:?}, expected ({n},) to match `rewards`"),
        ))
    }
}

fn check_float(path: &Path, key: &str, d: &hdf5::Dataset) -> Result<(), DataError> {
    let desc = d
        .dtype()
        .and_then(|t| t.to_descriptor())
        .map_err(|e| h5err(path, key, e))?;
    match desc {
        TypeDescriptor::Float(_) | TypeDescriptor::Integer(_) | TypeDescriptor::Unsigned(_) => {
            Ok(())
        }
        other => Err(DataError::invalid(
            path,
            key,
            format!("type {other:?}, expected float32 or float64"),
        )),
    }
}

/// Reads a float array. `shape = None` means a vector of any length (N or N×1).
fn read_floats(
    path: &Path,
    f: &hdf5::File,
    key: &str,
    shape: Option<(usize, usize)>,
) -> Result<Vec<f32>, DataError> {
    if !f.link_exists(key) {
        return Err(DataError::invalid(
            path,
            key,
            "missing (required in the D4RL layout)",
        ));
    }
    let d = f.dataset(key).map_err(|e| h5err(path, key, e))?;
    check_float(path, key, &d)?;
    let s = d.shape();
    match shape {
        None => {
            let n = s.first().copied().unwrap_or(0);
            check_vector_shape(path, key, &s, n)?;
        }
        Some((n, cols)) => {
            if s != [n, cols] {
                return Err(DataError::invalid(
                    path,
                    key,
                    format!(
                        "shape {s:?}, expected [{n}, {cols}] (rows must match `rewards`, {cols} columns for HalfCheetah)"
                    ),
                ));
            }
        }
    }
    d.read_raw::<f32>().map_err(|e| h5err(path, key, e))
}

fn read_f64(
    path: &Path,
    f: &hdf5::File,
    key: &str,
    (n, cols): (usize, usize),
) -> Result<Vec<f64>, DataError> {
    let d = f.dataset(key).map_err(|e| h5err(path, key, e))?;
    check_float(path, key, &d)?;
    let s = d.shape();
    if s != [n, cols] {
        return Err(DataError::invalid(
            path,
            key,
            format!("shape {s:?}, expected [{n}, {cols}]"),
        ));
    }
    d.read_raw::<f64>().map_err(|e| h5err(path, key, e))
}

fn read_flags(
    path: &Path,
    f: &hdf5::File,
    key: &str,
    n: usize,
) -> Result<Option<Vec<bool>>, DataError> {
    if !f.link_exists(key) {
        return Ok(None);
    }
    let d = f.dataset(key).map_err(|e| h5err(path, key, e))?;
    check_vector_shape(path, key, &d.shape(), n)?;
    let desc = d
        .dtype()
        .and_then(|t| t.to_descriptor())
        .map_err(|e| h5err(path, key, e))?;
    let flags = match desc {
        TypeDescriptor::Boolean => d.read_raw::<bool>(),
        TypeDescriptor::Float(_) => d
            .read_raw::<f64>()
            .map(|v| v.into_iter().map(|x| x != 0.0).collect()),
        TypeDescriptor::Integer(_) | TypeDescriptor::Unsigned(_) => d
            .read_raw::<i64>()
            .map(|v| v.into_iter().map(|x| x != 0).collect()),
        other => {
            return Err(DataError::invalid(
                path,
                key,
                format!("type {other:?}, expected bool"),
            ));
        }
    };
    flags.map(Some).map_err(|e| h5err(path, key, e))
}

/// Without `timeouts`, an episode is cut after every 1000 consecutive non-terminal steps.
fn default_timeouts(terminals: &[bool]) -> Vec<bool> {
    let mut t = 0;
    terminals
        .iter()
        .map(|&term| {
            t += 1;
            let out = !term && t == MAX_EPISODE_STEPS;
            if term || out {
                t = 0;
            }
            out
        })
        .collect()
}

/// next_obs[i] = obs[i+1] inside each episode; the last row of an episode has no successor and
/// is dropped; the new last row of each episode becomes its timeout.
fn derive_next_observations(ds: &Dataset) -> Dataset {
    let mut out = Dataset::empty(ds.metadata.clone());
    let with_state = ds.qpos.is_some() && ds.qvel.is_some();
    if !with_state {
        out.qpos = None;
        out.qvel = None;
    }
    for ep in ds.episodes() {
        for i in ep.start..ep.end.saturating_sub(1) {
            out.observations.extend_from_slice(ds.obs(i));
            out.actions.extend_from_slice(ds.action(i));
            out.rewards.push(ds.rewards[i]);
            out.next_observations.extend_from_slice(ds.obs(i + 1));
            out.terminals.push(false);
            out.timeouts.push(i + 2 == ep.end);
            out.domains.push(ds.domains[i]);
            if let (Some(dq), Some(dv), Some(sq), Some(sv)) =
                (&mut out.qpos, &mut out.qvel, &ds.qpos, &ds.qvel)
            {
                dq.extend_from_slice(&sq[i * NQ..(i + 1) * NQ]);
                dv.extend_from_slice(&sv[i * NV..(i + 1) * NV]);
            }
        }
    }
    out
}

fn read_metadata(path: &Path, f: &hdf5::File) -> Result<Metadata, DataError> {
    let mut m = Metadata::default();
    if !f.link_exists("metadata") {
        return Ok(m);
    }
    let g = f
        .group("metadata")
        .map_err(|e| h5err(path, "metadata", e))?;
    let text = |key: &str| -> Option<String> {
        let d = g.dataset(key).ok()?;
        match d.dtype().ok()?.to_descriptor().ok()? {
            TypeDescriptor::VarLenUnicode => {
                d.read_scalar::<VarLenUnicode>().ok().map(|s| s.to_string())
            }
            TypeDescriptor::VarLenAscii => {
                d.read_scalar::<VarLenAscii>().ok().map(|s| s.to_string())
            }
            _ => None,
        }
    };
    let int = |key: &str| -> Option<i64> { g.dataset(key).ok()?.read_scalar::<i64>().ok() };
    m.demonstrator = text("demonstrator").unwrap_or_default();
    m.algorithm = text("algorithm").unwrap_or_default();
    m.flavour = text("flavour").unwrap_or_default();
    m.tool_version = text("tool_version").unwrap_or_default();
    m.source = text("source").unwrap_or_default();
    m.training_steps = int("training_steps").unwrap_or(0).max(0) as u64;
    m.seed = int("seed").unwrap_or(0).max(0) as u64;
    m.episodes = int("episodes").unwrap_or(0).max(0) as u64;
    m.steps_per_episode = int("steps_per_episode").unwrap_or(0).max(0) as u64;
    m.deterministic = int("deterministic").unwrap_or(0) != 0;
    if g.link_exists("domain_ids") && g.link_exists("domain_names") {
        let ids = g
            .dataset("domain_ids")
            .and_then(|d| d.read_raw::<i32>())
            .map_err(|e| h5err(path, "metadata/domain_ids", e))?;
        let names = g
            .dataset("domain_names")
            .and_then(|d| d.read_raw::<VarLenUnicode>())
            .map_err(|e| h5err(path, "metadata/domain_names", e))?;
        if ids.len() != names.len() {
            return Err(DataError::invalid(
                path,
                "metadata/domain_names",
                "length differs from metadata/domain_ids",
            ));
        }
        m.domain_names = ids
            .into_iter()
            .zip(names.iter().map(|s| s.to_string()))
            .collect::<BTreeMap<_, _>>();
    }
    Ok(m)
}
