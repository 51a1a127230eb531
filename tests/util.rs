use std::path::{Path, PathBuf};

use assert_cmd::Command;

pub fn bin() -> Command {
    Command::cargo_bin("mopo-rex").expect("binary built")
}

/// Collects a small random dataset with the binary and returns its path.
pub fn random_dataset(dir: &Path, name: &str, episodes: usize, steps: usize, seed: u64) -> PathBuf {
    let out = dir.join(name);
    bin()
        .args([
            "collect",
            "--policy",
            "random",
            "--episodes",
            &episodes.to_string(),
        ])
        .args([
            "--steps-per-episode",
            &steps.to_string(),
            "--seed",
            &seed.to_string(),
        ])
        .arg("--out")
        .arg(&out)
        .assert()
        .success();
    out
}
