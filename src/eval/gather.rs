//! Gathering for the report: the run folders under a study's root and their CSV files, read
//! once for every table.
use std::path::{Path, PathBuf};

use crate::run::RunInfo;

#[derive(Clone, Debug)]
pub struct RunEntry {
    pub dir: PathBuf,
    pub info: RunInfo,
}

/// Every run directory under `root` (a directory with a run.json).
pub fn scan(root: &Path) -> Vec<RunEntry> {
    scan_with_problems(root).0
}

/// As [`scan`], plus the run.json files that could not be read (path: problem).
pub fn scan_with_problems(root: &Path) -> (Vec<RunEntry>, Vec<String>) {
    let mut out = Vec::new();
    let mut problems = Vec::new();
    let mut stack = vec![(root.to_path_buf(), 0usize)];
    while let Some((d, depth)) = stack.pop() {
        match RunInfo::read(&d) {
            Ok(info) => out.push(RunEntry {
                dir: d.clone(),
                info,
            }),
            Err(e) if d.join(crate::run::RUN_JSON).exists() => problems.push(e),
            Err(_) => {}
        }
        if depth >= 6 {
            continue;
        }
        if let Ok(rd) = std::fs::read_dir(&d) {
            let mut subs: Vec<PathBuf> = rd
                .filter_map(|e| e.ok())
                .map(|e| e.path())
                .filter(|p| p.is_dir())
                .collect();
            subs.sort();
            for s in subs.into_iter().rev() {
                // Snapshots are a run's own; `DIR.replaced-<time>` is a run that `--overwrite`
                // (or the pipeline, for a changed config) moved aside: no longer the study's.
                if s.file_name()
                    .is_some_and(|n| n == "snapshots" || n.to_string_lossy().contains(".replaced-"))
                {
                    continue;
                }
                stack.push((s, depth + 1));
            }
        }
    }
    out.sort_by(|a, b| a.dir.cmp(&b.dir));
    problems.sort();
    (out, problems)
}

/// What is wrong with the files of a run that says it completed: its weights file that does not
/// open, a summary that does not parse, a metrics file cut short or malformed. `None` when they
/// all read (or the run does not claim to be complete).
pub fn output_problem(r: &RunEntry) -> Option<String> {
    use crate::run::{METRICS_CSV, MODEL_FILE, POLICY_FILE, RunStatus};
    if r.info.status != RunStatus::Completed {
        return None;
    }
    let file = match r.info.kind.as_str() {
        "train-model" => MODEL_FILE,
        "train-policy" | "train-demo" => POLICY_FILE,
        _ => return None,
    };
    if let Err(e) = crate::io::h5::open_existing(&r.dir.join(file)) {
        return Some(format!("{file}: {e}"));
    }
    if r.info.kind == "train-model"
        && let Err(e) = crate::run::ModelRunSummary::read(&r.dir)
    {
        return Some(e);
    }
    csv_problem(&r.dir.join(METRICS_CSV)).map(|e| format!("{METRICS_CSV}: {e}"))
}

/// Why a CSV file does not read to its end: missing, a row of the wrong width (a file cut off
/// mid-row), or no rows at all.
fn csv_problem(path: &Path) -> Option<String> {
    let mut r = match csv::Reader::from_path(path) {
        Ok(r) => r,
        Err(e) => return Some(e.to_string()),
    };
    let mut rows = 0usize;
    for rec in r.records() {
        if let Err(e) = rec {
            return Some(format!("unreadable after row {rows} ({e})"));
        }
        rows += 1;
    }
    (rows == 0).then(|| "no rows".to_string())
}
