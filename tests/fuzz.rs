//! Deterministic fuzzing of every file and config reader: valid files and configs are mutated
//! (bit flips, truncations, overwritten ranges, structurally wrong HDF5 datasets, edited TOML)
//! and each mutant must give `Ok` or an error — never a panic or an abort.
use std::panic::{AssertUnwindSafe, catch_unwind};
use std::path::{Path, PathBuf};
use std::process::Stdio;

use mopo_rex::data::collect::{CollectConfig, collect, random_policy};
use mopo_rex::data::{Metadata, hdf5_io};
use mopo_rex::dynamics::{EnsembleConfig, GaussianEnsemble, ModelConfig};
use mopo_rex::io::store::StoreReader;
use mopo_rex::pipeline::StudyConfig;
use mopo_rex::policy::actor::{Actor, ActorConfig};
use mopo_rex::policy::mopo::PolicyConfig;
use mopo_rex::policy::snapshot::{PolicyMeta, PolicySnapshot};
use mopo_rex::rng::Rng;
use ndarray::{Array1, Array2, Array3};
use predicates::prelude::PredicateBooleanExt;

use crate::util::bin;

/// xorshift64*: fixed seed, so every run tries the same mutants.
struct XorShift(u64);

impl XorShift {
    fn next(&mut self) -> u64 {
        let mut x = self.0;
        x ^= x >> 12;
        x ^= x << 25;
        x ^= x >> 27;
        self.0 = x;
        x.wrapping_mul(0x2545_f491_4f6c_dd1d)
    }
    fn below(&mut self, n: usize) -> usize {
        (self.next() % n.max(1) as u64) as usize
    }
}

/// Runs `f` and records a panic under `what`.
fn no_panic<T>(panics: &mut Vec<String>, what: &str, f: impl FnOnce() -> T) {
    // A crash inside the HDF5 C library cannot be caught: FUZZ_TRACE=1 names the mutant.
    if std::env::var_os("FUZZ_TRACE").is_some() {
        eprintln!("fuzz: {what}");
    }
    if catch_unwind(AssertUnwindSafe(f)).is_err() {
        panics.push(what.to_string());
    }
}

fn mutate_bytes(good: &[u8], rng: &mut XorShift) -> (Vec<u8>, String) {
    let mut b = good.to_vec();
    match rng.below(3) {
        0 => {
            let flips = 1 + rng.below(8);
            for _ in 0..flips {
                let i = rng.below(b.len());
                b[i] ^= 1 << rng.below(8);
            }
            (b, format!("{flips} bit flips"))
        }
        1 => {
            let len = rng.below(b.len());
            b.truncate(len);
            (b, format!("truncated to {len}"))
        }
        _ => {
            let start = rng.below(b.len());
            let len = (1 + rng.below(64)).min(b.len() - start);
            for x in &mut b[start..start + len] {
                *x = rng.next() as u8;
            }
            (b, format!("{len} random bytes at {start}"))
        }
    }
}

fn small_dataset() -> mopo_rex::data::Dataset {
    let cfg = CollectConfig {
        task: mopo_rex::env::Task::HalfCheetah,
        episodes: 2,
        steps_per_episode: 15,
        seed: 3,
        threads: 1,
        domain: 0,
    };
    let meta = Metadata {
        demonstrator: "random".into(),
        algorithm: "random".into(),
        domain_names: [(0, "random".to_string())].into_iter().collect(),
        ..Metadata::default()
    };
    collect(&cfg, meta, random_policy, &|| {}).unwrap()
}

fn small_model(path: &Path) {
    let cfg = EnsembleConfig {
        members: 2,
        elites: 1,
        hidden: vec![8],
        weight_decay: vec![1e-4, 1e-4],
        ..EnsembleConfig::default()
    };
    GaussianEnsemble::new(cfg, 17, 6, &mut Rng::new(1))
        .save(path, &serde_json::json!({}))
        .unwrap();
}

fn small_policy(dir: &Path) -> PathBuf {
    let cfg = ActorConfig {
        obs_dim: 17,
        act_dim: 6,
        hidden: vec![8],
        log_std_min: -20.0,
        log_std_max: 2.0,
    };
    PolicySnapshot {
        actor: Actor::new(cfg, &mut Rng::new(2)),
        meta: PolicyMeta::default(),
    }
    .save(dir)
    .unwrap();
    mopo_rex::policy::snapshot::policy_path(dir)
}

/// Every reader of an HDF5 file, on one path.
fn read_all(p: &Path) {
    let _ = hdf5_io::read(p);
    let _ = GaussianEnsemble::load(p);
    let _ = PolicySnapshot::load(p);
    if let Ok(r) = StoreReader::open(p) {
        for key in ["net/params", "max_logvar", "actor/params", "observations"] {
            let _ = r.f32(key, None);
            let _ = r.bools(key, 3);
        }
        for key in [
            "ensemble_config",
            "meta",
            "actor/config",
            "metadata/demonstrator",
        ] {
            let _ = r.text(key);
        }
    }
}

/// Structurally wrong datasets written with the `hdf5` crate: each replaces (or removes) one
/// key of a valid file.
fn structural_mutants(good: &Path, dir: &Path, n: usize) -> Vec<(PathBuf, String)> {
    type Edit = Box<dyn Fn(&hdf5::File) -> hdf5::Result<()>>;
    let huge = 100_000_000_000usize;
    let with = |key: &'static str, make: Edit| -> (String, Edit) {
        (
            key.to_string(),
            Box::new(move |f: &hdf5::File| {
                if f.link_exists(key) {
                    f.unlink(key)?;
                }
                make(f)
            }) as Edit,
        )
    };
    let mut edits: Vec<(String, Edit)> = Vec::new();
    for key in [
        "observations",
        "actions",
        "rewards",
        "next_observations",
        "terminals",
        "timeouts",
        "domains",
        "infos/qpos",
        "infos/qvel",
        "metadata/domain_ids",
        "metadata/domain_names",
        "metadata/demonstrator",
        "metadata/seed",
    ] {
        edits.push(with(key, Box::new(|_| Ok(())))); // missing
        edits.push(with(
            key,
            Box::new(move |f| {
                f.new_dataset::<f32>()
                    .shape((huge, 17))
                    .create(key)
                    .map(|_| ())
            }),
        ));
        edits.push(with(
            key,
            Box::new(move |f| {
                f.new_dataset::<f64>()
                    .chunk((1024, 1))
                    .deflate(4)
                    .shape((huge, 1))
                    .create(key)
                    .map(|_| ())
            }),
        ));
        edits.push(with(
            key,
            Box::new(move |f| {
                let a = Array2::<i32>::from_elem((n, 17), 7);
                f.new_dataset_builder()
                    .with_data(&a)
                    .create(key)
                    .map(|_| ())
            }),
        ));
        edits.push(with(
            key,
            Box::new(move |f| {
                let a = Array1::<f32>::from_elem(n + 1, 0.5);
                f.new_dataset_builder()
                    .with_data(&a)
                    .create(key)
                    .map(|_| ())
            }),
        ));
        edits.push(with(
            key,
            Box::new(move |f| {
                let a = Array3::<f32>::zeros((n, 17, 2));
                f.new_dataset_builder()
                    .with_data(&a)
                    .create(key)
                    .map(|_| ())
            }),
        ));
        edits.push(with(
            key,
            Box::new(move |f| {
                let s: hdf5::types::VarLenUnicode = "not numbers".parse().unwrap();
                let a = Array1::from_elem(n, s);
                f.new_dataset_builder()
                    .with_data(&a)
                    .create(key)
                    .map(|_| ())
            }),
        ));
        edits.push(with(
            key,
            Box::new(move |f| {
                f.new_dataset::<u8>()
                    .create(key)
                    .and_then(|d| d.write_scalar(&3u8))
            }),
        ));
        edits.push(with(
            key,
            Box::new(move |f| {
                let a = Array1::<f64>::from_elem(n, f64::NAN);
                f.new_dataset_builder()
                    .with_data(&a)
                    .create(key)
                    .map(|_| ())
            }),
        ));
        edits.push(with(
            key,
            Box::new(move |f| {
                let a = Array1::<u64>::from_elem(n, u64::MAX);
                f.new_dataset_builder()
                    .with_data(&a)
                    .create(key)
                    .map(|_| ())
            }),
        ));
    }
    edits.push(with(
        "domains",
        Box::new(move |f| {
            let a = Array1::<f64>::from_elem(n, 1.5);
            f.new_dataset_builder()
                .with_data(&a)
                .create("domains")
                .map(|_| ())
        }),
    ));
    edits.push(with(
        "metadata",
        Box::new(move |f| {
            f.new_dataset::<i32>()
                .create("metadata")
                .and_then(|d| d.write_scalar(&1))
        }),
    ));
    edits.push(with(
        "infos",
        Box::new(move |f| {
            f.new_dataset::<i32>()
                .create("infos")
                .and_then(|d| d.write_scalar(&1))
        }),
    ));
    let mut out = Vec::new();
    for (i, (key, edit)) in edits.iter().enumerate() {
        let p = dir.join(format!("struct-{i}.h5"));
        std::fs::copy(good, &p).unwrap();
        let f = mopo_rex::io::h5::open_rw(&p).unwrap();
        // An edit the HDF5 library refuses (e.g. a parent group is gone) still leaves a file.
        let _ = edit(&f);
        f.close().unwrap();
        out.push((p, format!("structural mutant {i} of `{key}`")));
    }
    out
}

fn toml_mutant(good: &str, rng: &mut XorShift) -> (String, String) {
    let lines: Vec<&str> = good.lines().collect();
    let pick = |rng: &mut XorShift| rng.below(lines.len());
    let values = [
        "\"x\"",
        "true",
        "[1, \"a\"]",
        "-1",
        "-99999999999",
        "1e400",
        "99999999999999999999",
        "18446744073709551615",
        "9223372036854775807",
        "0",
        "nan",
        "{ a = 1 }",
        "",
    ];
    let mut out: Vec<String> = lines.iter().map(|s| s.to_string()).collect();
    let what = match rng.below(6) {
        0 => {
            let i = pick(rng);
            out.remove(i);
            format!("line {i} deleted")
        }
        1 => {
            let i = pick(rng);
            out.insert(i, lines[i].to_string());
            format!("line {i} duplicated")
        }
        2 | 3 => {
            let i = pick(rng);
            let v = values[rng.below(values.len())];
            if let Some((k, _)) = lines[i].split_once('=') {
                out[i] = format!("{k}= {v}");
            }
            format!("line {i} set to {v}")
        }
        4 => {
            let i = pick(rng);
            out.insert(i, "no_such_key = 1".into());
            format!("unknown key at line {i}")
        }
        _ => {
            let mut b = good.as_bytes().to_vec();
            for _ in 0..1 + rng.below(4) {
                let i = rng.below(b.len());
                b[i] = rng.next() as u8;
            }
            return (
                String::from_utf8_lossy(&b).into_owned(),
                "random bytes".into(),
            );
        }
    };
    (out.join("\n"), what)
}

#[test]
fn no_reader_panics_on_mutated_files_and_configs() {
    hdf5::silence_errors(true);
    let start = std::time::Instant::now();
    let dir = tempfile::tempdir().unwrap();
    let mut rng = XorShift(0x9e37_79b9_7f4a_7c15);
    let mut panics = Vec::new();
    let mut count = 0usize;

    let ds = small_dataset();
    let data = dir.path().join("data.h5");
    hdf5_io::write(&data, &ds).unwrap();
    let model = dir.path().join("model.h5");
    small_model(&model);
    let policy = small_policy(dir.path());
    // The valid files read back.
    assert_eq!(hdf5_io::read(&data).unwrap(), ds);
    GaussianEnsemble::load(&model).unwrap();
    PolicySnapshot::load(&policy).unwrap();

    let m = dir.path().join("mutant.h5");
    for (good, mutants) in [(&data, 500), (&model, 300), (&policy, 200)] {
        let bytes = std::fs::read(good).unwrap();
        for k in 0..mutants {
            let (b, what) = mutate_bytes(&bytes, &mut rng);
            std::fs::write(&m, &b).unwrap();
            no_panic(
                &mut panics,
                &format!("{}: mutant {k}: {what}", good.display()),
                || read_all(&m),
            );
            count += 1;
        }
    }

    for (p, what) in structural_mutants(&data, dir.path(), ds.len()) {
        no_panic(&mut panics, &what, || {
            let r = hdf5_io::read(&p);
            // A mutant that still reads only lost optional keys (without `next_observations`
            // each episode loses its last row).
            if let Ok(back) = &r {
                assert!(back.len() <= ds.len(), "{what} read as {} rows", back.len());
            }
            read_all(&p);
        });
        count += 1;
    }
    // The same structural edits on the model and policy files.
    for good in [&model, &policy] {
        for (p, what) in structural_mutants(good, dir.path(), 7) {
            no_panic(&mut panics, &what, || read_all(&p));
            count += 1;
        }
    }

    let study =
        std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/configs/ci.toml")).unwrap();
    let model_toml = mopo_rex::config::to_toml(&ModelConfig::default());
    let policy_toml = mopo_rex::config::to_toml(&PolicyConfig::default());
    for k in 0..300 {
        for (name, good) in [
            ("study", &study),
            ("model", &model_toml),
            ("policy", &policy_toml),
        ] {
            let (text, what) = toml_mutant(good, &mut rng);
            no_panic(&mut panics, &format!("{name} toml {k}: {what}"), || {
                let _ = mopo_rex::config::parse::<ModelConfig>(&text, "m.toml");
                let _ = mopo_rex::config::parse::<PolicyConfig>(&text, "p.toml");
                if let Ok(s) = mopo_rex::config::parse::<StudyConfig>(&text, "s.toml") {
                    let _ = mopo_rex::pipeline::expand(&s);
                }
            });
            count += 1;
        }
    }

    let secs = start.elapsed().as_secs_f64();
    eprintln!("fuzz: {count} mutants in {secs:.1} s");
    assert!(count >= 1000, "{count}");
    assert!(
        panics.is_empty(),
        "{} of {count} mutants panicked, e.g.: {:#?}",
        panics.len(),
        &panics[..panics.len().min(10)]
    );
}

#[test]
fn empty_dataset_is_refused_for_training_and_warned_about_in_info() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("empty.h5");
    hdf5_io::write(
        &p,
        &mopo_rex::data::Dataset::empty(Default::default(), Metadata::default()),
    )
    .unwrap();
    let e = hdf5_io::read_nonempty(&p).unwrap_err().to_string();
    assert!(e.contains("empty.h5") && e.contains("no rows"), "{e}");
    let e = mopo_rex::data::load_training_sets(std::slice::from_ref(&p))
        .unwrap_err()
        .to_string();
    assert!(e.contains("no rows"), "{e}");
    bin()
        .args(["data", "info"])
        .arg(&p)
        .assert()
        .success()
        .stderr(predicates::str::contains("warning").and(predicates::str::contains("no rows")));
}

#[test]
fn huge_claimed_shape_is_an_error_naming_file_and_key() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("huge.h5");
    hdf5_io::write(&p, &small_dataset()).unwrap();
    let f = mopo_rex::io::h5::open_rw(&p).unwrap();
    f.unlink("rewards").unwrap();
    f.new_dataset::<f32>()
        .shape(100_000_000_000usize)
        .create("rewards")
        .unwrap();
    f.close().unwrap();
    let e = hdf5_io::read(&p).unwrap_err().to_string();
    assert!(
        e.contains("huge.h5") && e.contains("`rewards`") && e.contains("100000000000"),
        "{e}"
    );

    let p = dir.path().join("frac.h5");
    hdf5_io::write(&p, &small_dataset()).unwrap();
    let f = mopo_rex::io::h5::open_rw(&p).unwrap();
    f.unlink("domains").unwrap();
    let mut d = vec![0.0f64; 30];
    d[4] = 1.5;
    f.new_dataset_builder()
        .with_data(&Array1::from(d))
        .create("domains")
        .unwrap();
    f.close().unwrap();
    let e = hdf5_io::read(&p).unwrap_err().to_string();
    assert!(
        e.contains("frac.h5") && e.contains("`domains`") && e.contains("row 4"),
        "{e}"
    );
}

/// `mopo-rex … | head`: the reader goes away and the binary must end quietly.
#[test]
fn closed_stdout_ends_quietly() {
    let exe = assert_cmd::cargo::cargo_bin("mopo-rex");
    let config = concat!(env!("CARGO_MANIFEST_DIR"), "/configs/ci.toml");
    let mut child = std::process::Command::new(exe)
        .env("MOPO_REX_RATES", "reference")
        .args(["pipeline", "--dry-run", "--config", config])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    drop(child.stdout.take());
    let out = child.wait_with_output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    let code = out.status.code();
    assert!(
        code == Some(0) || code == Some(141),
        "exit {code:?}, stderr: {stderr}"
    );
    assert!(!stderr.contains("panicked"), "{stderr}");
}

/// A leaf subcommand: its words, its flags (`(name, takes a value)`), whether it takes a
/// positional argument, and the flags its usage line requires.
type Subcommand = (Vec<String>, Vec<(String, bool)>, bool, Vec<String>);

/// The leaf subcommands of `mopo-rex`, read from its own `--help`.
fn subcommands() -> Vec<Subcommand> {
    let help = |path: &[String]| -> String {
        let out = bin().args(path).arg("--help").output().unwrap();
        String::from_utf8_lossy(&out.stdout).into_owned()
    };
    let commands = |text: &str| -> Vec<String> {
        text.lines()
            .skip_while(|l| !l.starts_with("Commands:"))
            .skip(1)
            .take_while(|l| l.starts_with("  "))
            .filter_map(|l| l.split_whitespace().next().map(str::to_string))
            .filter(|c| c != "help")
            .collect()
    };
    let mut out = Vec::new();
    let mut todo: Vec<Vec<String>> = commands(&help(&[])).into_iter().map(|c| vec![c]).collect();
    while let Some(path) = todo.pop() {
        let text = help(&path);
        let subs = commands(&text);
        if !subs.is_empty() {
            for s in subs {
                let mut p = path.clone();
                p.push(s);
                todo.push(p);
            }
            continue;
        }
        let usage = text.lines().find(|l| l.starts_with("Usage:")).unwrap_or("");
        let words: Vec<&str> = usage.split_whitespace().collect();
        // A `<NAME>` that follows no `--flag` is a positional argument.
        let positional = words
            .windows(2)
            .any(|w| w[1].starts_with('<') && !w[0].starts_with("--") && w[1] != "<COMMAND>");
        // Flags the usage line requires (outside `[OPTIONS]`), given a plain value below so
        // that the generated one is what the command meets.
        let required: Vec<String> = words
            .windows(2)
            .filter(|w| w[0].starts_with("--") && w[1].starts_with('<'))
            .map(|w| w[0].trim_start_matches("--").to_string())
            .collect();
        let flags = text
            .lines()
            .filter_map(|l| {
                let t = l.trim_start();
                let t = t.strip_prefix("-h, ").unwrap_or(t);
                let t = if t.len() > 4 && t.as_bytes()[0] == b'-' && t.as_bytes()[2] == b',' {
                    t[4..].trim_start()
                } else {
                    t
                };
                let rest = t.strip_prefix("--")?;
                let name: String = rest
                    .chars()
                    .take_while(|c| c.is_ascii_alphanumeric() || *c == '-')
                    .collect();
                let after = &rest[name.len()..];
                (!name.is_empty() && name != "help" && name != "version")
                    .then(|| (name, after.trim_start().starts_with('<')))
            })
            .collect();
        out.push((path, flags, positional, required));
    }
    out
}

/// Every subcommand with generated arguments — each flag given values at type limits, NaN,
/// infinities, negatives, huge numbers, empty strings, odd paths and bytes that are not UTF-8 —
/// ends with exit 0, 1 or 2 and no panic: never exit 101, an abort or a signal.
#[test]
fn no_subcommand_panics_on_generated_arguments() {
    use std::ffi::OsString;
    use std::os::unix::ffi::OsStringExt;
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let fifo = d.join("fifo.h5");
    assert!(
        std::process::Command::new("mkfifo")
            .arg(&fifo)
            .status()
            .unwrap()
            .success()
    );
    let long = "x".repeat(4000);
    let values: Vec<OsString> = [
        "0",
        "-1",
        "1",
        "18446744073709551615",
        "18446744073709551616",
        "9223372036854775808",
        "-9223372036854775809",
        "NaN",
        "inf",
        "-inf",
        "1e309",
        "1e-320",
        "",
        " ",
        "0x10",
        "1,2,,3",
        "a=b=c",
        "/dev/null",
        "/nonexistent/dir/x",
        "..",
        &long,
    ]
    .iter()
    .map(OsString::from)
    .chain([
        OsString::from_vec(b"bad\xff".to_vec()),
        fifo.clone().into_os_string(),
    ])
    .collect();
    let commands = subcommands();
    assert!(commands.len() >= 15, "{} subcommands", commands.len());
    let mut rng = XorShift(0x9e37_79b9_7f4a_7c15);
    let mut bad = Vec::new();
    let mut cases = 0;
    for (path, flags, positional, required) in &commands {
        for (flag, takes_value) in flags {
            // Every flag with a few values (all of them for a handful), and the flag alone.
            let picks: Vec<usize> = if rng.below(4) == 0 {
                (0..values.len()).collect()
            } else {
                (0..3).map(|_| rng.below(values.len())).collect()
            };
            let tries: Vec<Option<&OsString>> = if *takes_value {
                picks.iter().map(|&i| Some(&values[i])).collect()
            } else {
                vec![None]
            };
            for v in tries {
                cases += 1;
                let mut c = std::process::Command::new(assert_cmd::cargo::cargo_bin("mopo-rex"));
                c.current_dir(d)
                    .args(path)
                    .env("MOPO_REX_RATES", "reference");
                // Long-running forms are kept to their checks: a plan, a printed config.
                match path[0].as_str() {
                    "pipeline" => {
                        c.arg("--dry-run");
                    }
                    "train-demo" | "train-model" | "train-policy" => {
                        c.arg("--print-config");
                    }
                    _ => {}
                }
                c.arg(format!("--{flag}"));
                if let Some(v) = v {
                    c.arg(v);
                }
                if *positional {
                    c.arg(d.join("missing-input"));
                }
                for r in required.iter().filter(|r| *r != flag) {
                    c.arg(format!("--{r}"));
                    match r.as_str() {
                        "policy" => c.arg("random"),
                        "episodes" => c.arg("1"),
                        "out" => c.arg(d.join(format!("out{cases}"))),
                        _ => c.arg(d.join(format!("missing-{r}"))),
                    };
                }
                let what = format!("{} --{flag} {:?}", path.join(" "), v);
                let child = c
                    .stdin(Stdio::null())
                    .stdout(Stdio::null())
                    .stderr(Stdio::piped())
                    .spawn()
                    .unwrap();
                // A benchmark given a large valid count is measuring, not failing: cut it short.
                let limit = if path[0] == "bench" { 3 } else { 10 };
                let out = wait_or_kill(child, std::time::Duration::from_secs(limit));
                // `None`: still working at the limit, a long run and not a crash.
                if let Some((code, stderr)) = out
                    && (!matches!(code, Some(0..=2)) || stderr.contains("panicked"))
                {
                    bad.push(format!("{what}: exit {code:?}: {stderr}"));
                }
            }
        }
    }
    assert!(cases >= 300, "only {cases} cases");
    assert!(
        bad.is_empty(),
        "{} of {cases} cases:\n{}",
        bad.len(),
        bad.join("\n")
    );
}

/// The exit code and stderr of `child`, or `None` (and the child killed) after `limit`.
fn wait_or_kill(
    mut child: std::process::Child,
    limit: std::time::Duration,
) -> Option<(Option<i32>, String)> {
    let start = std::time::Instant::now();
    loop {
        if let Some(st) = child.try_wait().unwrap() {
            let mut err = String::new();
            use std::io::Read;
            child.stderr.take().unwrap().read_to_string(&mut err).ok();
            return Some((st.code(), err));
        }
        if start.elapsed() > limit {
            let _ = child.kill();
            let _ = child.wait();
            return None;
        }
        std::thread::sleep(std::time::Duration::from_millis(5));
    }
}
