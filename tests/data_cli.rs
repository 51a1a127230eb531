//! The data subcommands through the real binary.
use mopo_rex::data::hdf5_io;
use ndarray::Array1;
use predicates::str::contains;

use crate::util::{bin, random_dataset};

#[test]
fn collect_is_the_same_for_any_thread_count() {
    let dir = tempfile::tempdir().unwrap();
    let a = random_dataset(dir.path(), "a.h5", 3, 25, 4);
    let b = dir.path().join("b.h5");
    bin()
        .args([
            "collect",
            "--policy",
            "random",
            "--episodes",
            "3",
            "--steps-per-episode",
            "25",
            "--seed",
            "4",
        ])
        .args(["--threads", "1", "--out"])
        .arg(&b)
        .assert()
        .success();
    assert_eq!(hdf5_io::read(&a).unwrap(), hdf5_io::read(&b).unwrap());
}

#[test]
fn info_prints_domains_and_returns() {
    let dir = tempfile::tempdir().unwrap();
    let a = random_dataset(dir.path(), "r.h5", 2, 30, 1);
    bin()
        .args(["data", "info"])
        .arg(&a)
        .assert()
        .success()
        .stdout(contains("rows 60"))
        .stdout(contains("episodes 2"))
        .stdout(contains("| 0 | random | 60 | 2 |"));
}

#[test]
fn combine_keeps_episode_boundaries_and_domains() {
    let dir = tempfile::tempdir().unwrap();
    let a = random_dataset(dir.path(), "a.h5", 4, 50, 1);
    let b = random_dataset(dir.path(), "b.h5", 3, 50, 2);
    let out = dir.path().join("mix.h5");
    bin()
        .args(["data", "combine", "--out"])
        .arg(&out)
        .arg(format!("{}:episodes=2,domain=0,name=alpha", a.display()))
        .arg(format!(
            "{}:episodes=3,steps=20,domain=7,name=beta",
            b.display()
        ))
        .assert()
        .success();
    let ds = hdf5_io::read(&out).unwrap();
    let src_b = hdf5_io::read(&b).unwrap();
    assert_eq!(ds.len(), 2 * 50 + 3 * 20);
    let eps = ds.episodes();
    assert_eq!(eps.len(), 5);
    assert_eq!(
        eps.iter().map(|e| e.len()).collect::<Vec<_>>(),
        vec![50, 50, 20, 20, 20]
    );
    assert_eq!(ds.domain_ids(), vec![0, 7]);
    assert_eq!(ds.domain_name(7), "beta");
    for e in &eps[2..] {
        assert!(ds.domains[e.clone()].iter().all(|&d| d == 7));
        assert!(ds.timeouts[e.end - 1]);
    }
    // The cut episodes are the sources' first 20 steps, row for row.
    assert_eq!(ds.obs(100), src_b.obs(0));
    assert_eq!(ds.obs(120), src_b.obs(50));
    bin().args(["data", "verify"]).arg(&out).assert().success();

    let e = bin()
        .args(["data", "combine", "--out"])
        .arg(dir.path().join("x.h5"))
        .arg(format!("{}:episodes=9", a.display()))
        .assert()
        .failure();
    e.stderr(contains("a.h5")).stderr(contains("9 episodes"));
    assert!(!dir.path().join("x.h5").exists());
}

#[test]
fn verify_passes_on_own_files_and_fails_on_altered_rewards() {
    let dir = tempfile::tempdir().unwrap();
    let a = random_dataset(dir.path(), "v.h5", 2, 100, 3);
    bin()
        .args(["data", "verify"])
        .arg(&a)
        .assert()
        .success()
        .stdout(contains("ok"));
    let mut rewards = hdf5_io::read(&a).unwrap().rewards;
    rewards[57] += 0.01;
    let f = mopo_rex::io::h5::open_rw(&a).unwrap();
    f.unlink("rewards").unwrap();
    f.new_dataset_builder()
        .with_data(&Array1::from(rewards))
        .create("rewards")
        .unwrap();
    f.close().unwrap();
    bin()
        .args(["data", "verify"])
        .arg(&a)
        .assert()
        .failure()
        .stdout(contains("(row 57)"))
        .stderr(contains("exceeds --tol"));
}

#[test]
fn usage_errors_are_clear() {
    bin()
        .args([
            "collect",
            "--policy",
            "expert",
            "--episodes",
            "1",
            "--out",
            "/tmp/never.h5",
        ])
        .assert()
        .failure()
        .stderr(contains("unknown --policy"));
    bin().args(["collect", "--episodes", "1"]).assert().code(2);
}
