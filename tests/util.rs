use std::path::{Path, PathBuf};

use assert_cmd::Command;

/// The binary, planning with the reference rates (a `--dry-run` measures none, caches none).
pub fn bin() -> Command {
    let mut c = Command::cargo_bin("mopo-rex").expect("binary built");
    c.env("MOPO_REX_RATES", "reference");
    c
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

/// Writes D4RL's HalfCheetah arrays into `f` as D4RL's scripts do: float64, `(N, 17)`
/// observations, `(N, 6)` actions, `(N, 1)` rewards, and `terminals`; nothing else.
pub fn write_d4rl_arrays(
    f: &hdf5::File,
    obs: &[f64],
    act: &[f64],
    rew: &[f64],
    terminals: &[bool],
) {
    use ndarray::{Array1, Array2};
    let n = rew.len();
    let obs = Array2::from_shape_vec((n, 17), obs.to_vec()).unwrap();
    let act = Array2::from_shape_vec((n, 6), act.to_vec()).unwrap();
    let rew = Array2::from_shape_vec((n, 1), rew.to_vec()).unwrap();
    let term = Array1::from_vec(terminals.to_vec());
    f.new_dataset_builder()
        .with_data(&obs)
        .create("observations")
        .unwrap();
    f.new_dataset_builder()
        .with_data(&act)
        .create("actions")
        .unwrap();
    f.new_dataset_builder()
        .with_data(&rew)
        .create("rewards")
        .unwrap();
    f.new_dataset_builder()
        .with_data(&term)
        .create("terminals")
        .unwrap();
}
