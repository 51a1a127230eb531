//! Typed rows of the CSV files that runs write and the report reads back: a train-model run's
//! and a train-policy or train-demo run's `metrics.csv`, and `eval models`' `scores.csv`. A
//! column a row needs that the file lacks, or a value that does not parse, is an error naming
//! the file and the column, not a blank in a table.
use std::path::{Path, PathBuf};

use csv::StringRecord;
use serde::Deserialize;
use serde::de::DeserializeOwned;

#[derive(Debug, thiserror::Error)]
#[error("{}: {problem}", path.display())]
pub struct RecordError {
    pub path: PathBuf,
    pub problem: String,
}

/// One epoch of a train-model run's `metrics.csv`.
#[derive(Clone, Debug, PartialEq, Deserialize)]
pub(crate) struct ModelEpochRecord {
    pub epoch: u64,
    pub sum_risks: f64,
    pub var_risks: f64,
    /// The `holdout_mse_<member>` columns, in the order of their names as text.
    #[serde(skip)]
    pub holdout_mse: Vec<f64>,
}

/// The prefix of a train-model run's per-member holdout-MSE columns.
pub(crate) const HOLDOUT_MSE_PREFIX: &str = "holdout_mse_";

/// One epoch of a train-policy run's `metrics.csv` (the columns the report reads).
#[derive(Clone, Debug, PartialEq, Deserialize)]
pub struct PolicyEpochRecord {
    pub step: u64,
    pub eval_return_mean: f64,
    pub q_mean: f64,
    pub penalty_mean: f64,
    pub penalised_reward_mean: f64,
}

/// One row of a train-demo run's `metrics.csv`; rows between evaluations have no return.
#[derive(Clone, Debug, PartialEq, Deserialize)]
pub(crate) struct DemoStepRecord {
    pub step: u64,
    pub eval_return_mean: Option<f64>,
}

/// One (model, set) row of `eval models`' `scores.csv`; a non-finite score is written empty,
/// and outputs older than `mse_of_elite_mean` lack that column.
#[derive(Clone, Debug, PartialEq, Deserialize)]
pub(crate) struct ScoreRecord {
    pub model: String,
    pub set: String,
    /// `ID` or `OOD`.
    pub split: String,
    pub rows: usize,
    pub mse: Option<f64>,
    #[serde(default)]
    pub mse_of_elite_mean: Option<f64>,
    pub log_likelihood: Option<f64>,
    pub mean_variance: Option<f64>,
}

/// The rows of the CSV at `path`, none for a file that is missing. A row of the wrong width (a
/// file cut off mid-row) is left out, as a run still writing it would leave it.
pub fn read<T: DeserializeOwned>(path: &Path) -> Result<Vec<T>, RecordError> {
    read_with(path, |header, row| row.deserialize(Some(header)))
}

/// As [`read`], for a train-model run's `metrics.csv` with its per-member columns.
pub(crate) fn read_model_epochs(path: &Path) -> Result<Vec<ModelEpochRecord>, RecordError> {
    read_with(path, |header, row| {
        let mut rec: ModelEpochRecord = row.deserialize(Some(header))?;
        let mut members: Vec<(&str, &str)> = header
            .iter()
            .zip(row.iter())
            .filter(|(k, _)| k.starts_with(HOLDOUT_MSE_PREFIX))
            .collect();
        members.sort();
        rec.holdout_mse = members
            .into_iter()
            .filter_map(|(_, v)| v.parse().ok())
            .collect();
        Ok(rec)
    })
}

fn read_with<T>(
    path: &Path,
    parse: impl Fn(&StringRecord, &StringRecord) -> Result<T, csv::Error>,
) -> Result<Vec<T>, RecordError> {
    let Ok(mut r) = csv::Reader::from_path(path) else {
        return Ok(Vec::new());
    };
    let Ok(header) = r.headers().cloned() else {
        return Ok(Vec::new());
    };
    r.records()
        .filter_map(|x| x.ok())
        .map(|row| {
            parse(&header, &row).map_err(|e| RecordError {
                path: path.to_path_buf(),
                problem: e.to_string(),
            })
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_missing_column_is_named_and_an_absent_optional_one_is_none() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("scores.csv");
        std::fs::write(
            &p,
            "model,set,split,rows,mse,log_likelihood,mean_variance\nm,s,ID,3,,1.5,2\n",
        )
        .unwrap();
        let rows: Vec<ScoreRecord> = read(&p).unwrap();
        assert_eq!((rows[0].mse, rows[0].mse_of_elite_mean), (None, None));
        assert_eq!(rows[0].log_likelihood, Some(1.5));
        let e = read::<PolicyEpochRecord>(&p).unwrap_err().to_string();
        assert!(e.contains("scores.csv") && e.contains("step"), "{e}");
        assert!(
            read::<ScoreRecord>(&dir.path().join("none.csv"))
                .unwrap()
                .is_empty()
        );
    }

    #[test]
    fn holdout_columns_are_gathered_by_name() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("metrics.csv");
        std::fs::write(
            &p,
            "phase,epoch,sum_risks,var_risks,holdout_mse_1,holdout_mse_0\n1,2,3,4,0.5,0.25\n",
        )
        .unwrap();
        let rows = read_model_epochs(&p).unwrap();
        assert_eq!(rows[0].epoch, 2);
        assert_eq!(rows[0].holdout_mse, vec![0.25, 0.5]);
    }
}
