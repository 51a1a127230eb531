//! Gathering for the report: the run folders under a study's root and their CSV files, read
//! once for every table.
use std::collections::BTreeMap;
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

/// Rows of a CSV as maps (header → value); none for a missing file.
pub fn read_csv_maps(path: &Path) -> Vec<BTreeMap<String, String>> {
    let Ok(mut r) = csv::Reader::from_path(path) else {
        return Vec::new();
    };
    let Ok(h) = r.headers().cloned() else {
        return Vec::new();
    };
    r.records()
        .filter_map(|x| x.ok())
        .map(|rec| {
            h.iter()
                .zip(rec.iter())
                .map(|(a, b)| (a.to_string(), b.to_string()))
                .collect()
        })
        .collect()
}
