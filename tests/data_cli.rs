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

#[test]
fn minari_export_and_import_give_back_the_same_arrays() {
    let dir = tempfile::tempdir().unwrap();
    let a = random_dataset(dir.path(), "a.h5", 3, 40, 1);
    let b = random_dataset(dir.path(), "b.h5", 2, 30, 2);
    let mix = dir.path().join("mix.h5");
    // Two domains, a cut episode (ends in a timeout) and an incomplete-free file.
    bin()
        .args(["data", "combine", "--out"])
        .arg(&mix)
        .arg(format!("{}:domain=3,name=alpha", a.display()))
        .arg(format!(
            "{}:episodes=1,steps=25,domain=5,name=beta",
            b.display()
        ))
        .assert()
        .success();
    let mds = dir.path().join("minari");
    bin()
        .args(["data", "export", "--minari"])
        .arg(&mds)
        .arg(&mix)
        .assert()
        .success()
        .stdout(contains("mopo-rex/mix-v0"))
        .stdout(contains("4 episodes, 145 steps"));
    let data = mds.join("data");
    assert!(data.join("main_data.hdf5").is_file());
    let meta: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(data.join("metadata.json")).unwrap())
            .unwrap();
    assert_eq!(meta["dataset_id"], "mopo-rex/mix-v0");
    assert_eq!(meta["total_episodes"], 4);
    assert_eq!(meta["total_steps"], 145);
    assert_eq!(meta["data_format"], "hdf5");
    assert_eq!(meta["minari_version"], "0.5.4");
    assert!(
        meta["env_spec"]
            .as_str()
            .unwrap()
            .contains("\"id\": \"HalfCheetah-v5\"")
    );
    assert!(
        meta["observation_space"]
            .as_str()
            .unwrap()
            .starts_with("{\"type\": \"Box\", \"dtype\": \"float64\", \"shape\": [17]")
    );
    assert_eq!(meta["mopo_rex"]["demonstrator"], "mix");
    // Minari's episode layout: T+1 observations, T of the rest.
    let f = mopo_rex::io::h5::open(&data.join("main_data.hdf5")).unwrap();
    let ep = f.group("episode_3").unwrap();
    assert_eq!(ep.dataset("observations").unwrap().shape(), vec![26, 17]);
    assert_eq!(ep.dataset("actions").unwrap().shape(), vec![25, 6]);
    assert_eq!(ep.dataset("rewards").unwrap().shape(), vec![25]);
    assert!(
        ep.dataset("truncations")
            .unwrap()
            .read_raw::<bool>()
            .unwrap()[24]
    );
    assert_eq!(
        ep.attr("total_steps")
            .unwrap()
            .read_scalar::<i64>()
            .unwrap(),
        25
    );
    assert_eq!(ep.attr("id").unwrap().read_scalar::<i64>().unwrap(), 3);
    assert_eq!(ep.attr("domain").unwrap().read_scalar::<i32>().unwrap(), 5);
    drop(f);

    let back = dir.path().join("back.h5");
    bin()
        .args(["data", "import", "--minari"])
        .arg(&mds)
        .arg("--out")
        .arg(&back)
        .assert()
        .success()
        .stdout(contains("145 rows, 4 episodes"));
    let (orig, back) = (hdf5_io::read(&mix).unwrap(), hdf5_io::read(&back).unwrap());
    // Every array and the metadata (demonstrator, domain names, env id) come back exactly.
    assert_eq!(orig, back);
    assert_eq!(back.metadata.env_id, "HalfCheetah-v5");
    assert_eq!(back.domain_name(5), "beta");

    // A dataset directory is never overwritten.
    bin()
        .args(["data", "export", "--minari"])
        .arg(&mds)
        .arg(&mix)
        .assert()
        .failure()
        .stderr(contains("already exists"));
    bin()
        .args(["data", "import", "--minari"])
        .arg(dir.path())
        .arg("--out")
        .arg(dir.path().join("x.h5"))
        .assert()
        .failure()
        .stderr(contains("not a Minari dataset"));
}

#[test]
fn collect_and_combine_keep_an_existing_out_unless_told_to_move_it_aside() {
    let dir = tempfile::tempdir().unwrap();
    let a = random_dataset(dir.path(), "a.h5", 1, 20, 1);
    let before = std::fs::read(&a).unwrap();
    let collect = |extra: &[&str]| {
        let mut c = bin();
        c.args(["collect", "--policy", "random", "--episodes", "2"])
            .args(["--steps-per-episode", "20", "--seed", "2", "--out"])
            .arg(&a)
            .args(extra);
        c.assert()
    };
    collect(&[])
        .failure()
        .stderr(contains("exists; pass --overwrite"));
    assert_eq!(std::fs::read(&a).unwrap(), before);
    collect(&["--overwrite"]).success();
    let aside: Vec<_> = std::fs::read_dir(dir.path())
        .unwrap()
        .filter_map(|e| e.ok())
        .filter(|e| {
            e.file_name()
                .to_string_lossy()
                .starts_with("a.h5.replaced-")
        })
        .collect();
    assert_eq!(aside.len(), 1);
    assert_eq!(std::fs::read(aside[0].path()).unwrap(), before);
    assert_eq!(hdf5_io::read(&a).unwrap().len(), 40);

    let mix = dir.path().join("mix.h5");
    let combine = |extra: &[&str]| {
        let mut c = bin();
        c.args(["data", "combine", "--out"])
            .arg(&mix)
            .arg(&a)
            .args(extra);
        c.assert()
    };
    combine(&[]).success();
    let first = std::fs::read(&mix).unwrap();
    combine(&[])
        .failure()
        .stderr(contains("exists; pass --overwrite"));
    assert_eq!(std::fs::read(&mix).unwrap(), first);
    combine(&["--overwrite"]).success();
}

#[test]
fn domain_ids_are_whole_numbers_from_zero() {
    let dir = tempfile::tempdir().unwrap();
    bin()
        .args([
            "collect",
            "--policy",
            "random",
            "--episodes",
            "1",
            "--domain",
            "-3",
        ])
        .arg("--out")
        .arg(dir.path().join("n.h5"))
        .assert()
        .code(2)
        .stderr(contains("-3 is not in 0.."));
    let a = random_dataset(dir.path(), "a.h5", 1, 20, 1);
    bin()
        .args(["data", "combine", "--out"])
        .arg(dir.path().join("m.h5"))
        .arg(format!("{}:domain=-1", a.display()))
        .assert()
        .failure()
        .stderr(contains("`domain` wants a whole number ≥ 0"));
    // In a file, too.
    let f = hdf5::File::open_rw(&a).unwrap();
    f.unlink("domains").unwrap();
    f.new_dataset_builder()
        .with_data(&Array1::from(vec![-3i32; 20]))
        .create("domains")
        .unwrap();
    drop(f);
    bin()
        .args(["data", "info"])
        .arg(&a)
        .assert()
        .failure()
        .stderr(contains("`domains`: row 0: domain id -3"));
}

/// A file without `timeouts` (nor `terminals`): episodes end where the domain changes and where
/// a row's next observation is not the next row's observation, and `data info` says so.
#[test]
fn episode_ends_are_inferred_where_a_file_has_no_timeouts() {
    let dir = tempfile::tempdir().unwrap();
    let a = random_dataset(dir.path(), "a.h5", 2, 30, 1);
    let b = random_dataset(dir.path(), "b.h5", 2, 30, 2);
    let mix = dir.path().join("mix.h5");
    bin()
        .args(["data", "combine", "--out"])
        .arg(&mix)
        .arg(format!("{}:domain=0,name=alpha", a.display()))
        .arg(format!("{}:domain=1,name=beta", b.display()))
        .assert()
        .success();
    let f = hdf5::File::open_rw(&mix).unwrap();
    f.unlink("timeouts").unwrap();
    f.unlink("terminals").unwrap();
    drop(f);
    bin()
        .args(["data", "info"])
        .arg(&mix)
        .assert()
        .success()
        .stdout(contains("rows 120  episodes 4  domains 2"))
        .stdout(contains("| 0 | alpha | 60 | 2 |"))
        .stdout(contains("| 1 | beta | 60 | 2 |"))
        .stderr(contains("no `timeouts`"));
}

#[test]
fn two_writers_of_one_output_the_second_is_refused_with_the_holder() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("x.h5");
    let args = |seed: &str| -> Vec<String> {
        [
            "collect",
            "--policy",
            "random",
            "--episodes",
            "60",
            "--steps-per-episode",
            "1000",
            "--threads",
            "1",
            "--seed",
            seed,
            "--out",
        ]
        .iter()
        .map(|s| s.to_string())
        .chain([out.display().to_string()])
        .collect()
    };
    let mut first = std::process::Command::new(assert_cmd::cargo::cargo_bin("mopo-rex"))
        .args(args("1"))
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let lock = dir.path().join(".x.h5.lock");
    let t0 = std::time::Instant::now();
    while !std::fs::read_to_string(&lock).is_ok_and(|s| s.contains("pid")) {
        assert!(
            t0.elapsed().as_secs() < 60,
            "the first writer never took its lock"
        );
        std::thread::sleep(std::time::Duration::from_millis(5));
    }
    let second = bin().args(args("2")).assert().failure();
    let err = String::from_utf8_lossy(&second.get_output().stderr).into_owned();
    assert!(
        err.contains("x.h5 is being written by another mopo-rex (pid"),
        "{err}"
    );
    assert!(first.wait().unwrap().success());
    // The first writer finished its file whole.
    assert_eq!(hdf5_io::read(&out).unwrap().len(), 60_000);
}

#[test]
fn overwrite_keeps_the_old_file_until_the_new_one_is_written_and_replaces_only_files() {
    let dir = tempfile::tempdir().unwrap();
    let a = random_dataset(dir.path(), "a.h5", 1, 20, 1);
    let before = std::fs::read(&a).unwrap();
    let aside = || -> Vec<std::path::PathBuf> {
        std::fs::read_dir(dir.path())
            .unwrap()
            .filter_map(|e| e.ok())
            .map(|e| e.path())
            .filter(|p| p.to_string_lossy().contains("a.h5.replaced-"))
            .collect()
    };
    // A combine that fails after the check (a part that does not exist) leaves the old file
    // where it was and no copy beside it.
    bin()
        .args(["data", "combine", "--overwrite", "--out"])
        .arg(&a)
        .arg(dir.path().join("missing.h5"))
        .assert()
        .failure();
    assert_eq!(std::fs::read(&a).unwrap(), before);
    assert!(aside().is_empty());
    // Two overwrites in the same second keep both earlier files under two names.
    for seed in ["2", "3"] {
        bin()
            .args(["collect", "--policy", "random", "--episodes", "1"])
            .args([
                "--steps-per-episode",
                "20",
                "--seed",
                seed,
                "--overwrite",
                "--out",
            ])
            .arg(&a)
            .assert()
            .success()
            .stderr(contains("is kept as"));
    }
    let kept = aside();
    assert_eq!(kept.len(), 2, "{kept:?}");
    assert!(kept.iter().any(|p| std::fs::read(p).unwrap() == before));
    // A folder at --out is never moved aside as "the old file".
    let folder = dir.path().join("folder.h5");
    std::fs::create_dir(&folder).unwrap();
    bin()
        .args([
            "collect",
            "--policy",
            "random",
            "--episodes",
            "1",
            "--overwrite",
            "--out",
        ])
        .arg(&folder)
        .assert()
        .code(1)
        .stderr(contains("not a regular file"));
    assert!(folder.is_dir());
}

#[test]
fn a_fifo_or_a_folder_as_a_dataset_is_refused_at_once() {
    let dir = tempfile::tempdir().unwrap();
    let fifo = dir.path().join("pipe.h5");
    let ok = std::process::Command::new("mkfifo")
        .arg(&fifo)
        .status()
        .unwrap()
        .success();
    assert!(ok);
    bin()
        .args(["data", "info"])
        .arg(&fifo)
        .timeout(std::time::Duration::from_secs(20))
        .assert()
        .code(1)
        .stderr(contains("pipe.h5"))
        .stderr(contains("not a regular file"));
    bin()
        .args(["data", "info"])
        .arg(dir.path())
        .assert()
        .code(1)
        .stderr(contains("a directory, not an HDF5 file"));
}

#[test]
fn actions_outside_the_action_space_are_reported_on_reading() {
    let dir = tempfile::tempdir().unwrap();
    let a = random_dataset(dir.path(), "a.h5", 1, 20, 1);
    let mut ds = hdf5_io::read(&a).unwrap();
    ds.actions[3] = 1.5;
    ds.actions[7] = -2.0;
    let b = dir.path().join("b.h5");
    hdf5_io::write(&b, &ds).unwrap();
    bin()
        .args(["data", "info"])
        .arg(&b)
        .assert()
        .success()
        .stderr(contains(
            "b.h5: `actions`: 2 of 120 values lie outside [-1, 1]",
        ))
        .stderr(contains("largest |a| = 2"));
}

#[test]
fn an_output_name_at_the_file_systems_limit_is_written_and_replaced() {
    let dir = tempfile::tempdir().unwrap();
    // 255 bytes, the most a name may have: its temporary, lock and moved-aside names still fit.
    let out = dir.path().join(format!("{}.h5", "n".repeat(252)));
    for extra in [&[][..], &["--overwrite"][..]] {
        bin()
            .args(["collect", "--policy", "random", "--episodes", "1"])
            .args(["--steps-per-episode", "10", "--out"])
            .arg(&out)
            .args(extra)
            .assert()
            .success();
    }
    assert_eq!(hdf5_io::read(&out).unwrap().len(), 10);
    assert_eq!(
        std::fs::read_dir(dir.path())
            .unwrap()
            .filter(|e| e
                .as_ref()
                .unwrap()
                .file_name()
                .to_string_lossy()
                .contains(".replaced-"))
            .count(),
        1
    );
}
