//! Expanding a study into jobs: each job is one `mopo-rex` command line with the jobs it
//! depends on and the output that tells whether it is done.
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use super::config::StudyConfig;
use crate::run::{CHECKPOINT, RunInfo};

#[derive(
    Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash, clap::ValueEnum, serde::Serialize,
)]
#[serde(rename_all = "kebab-case")]
pub enum Stage {
    Demo,
    Data,
    Mix,
    Model,
    Policy,
    Eval,
    Report,
}

impl Stage {
    pub fn name(self) -> &'static str {
        match self {
            Stage::Demo => "demo",
            Stage::Data => "data",
            Stage::Mix => "mix",
            Stage::Model => "model",
            Stage::Policy => "policy",
            Stage::Eval => "eval",
            Stage::Report => "report",
        }
    }
    pub const ALL: [Stage; 7] = [
        Stage::Demo,
        Stage::Data,
        Stage::Mix,
        Stage::Model,
        Stage::Policy,
        Stage::Eval,
        Stage::Report,
    ];
}

#[derive(Clone, Debug, PartialEq)]
pub enum Output {
    /// A run directory: done when run.json says completed or diverged; resumable from its
    /// checkpoint otherwise.
    RunDir(PathBuf),
    /// A file written atomically: done when it exists.
    File(PathBuf),
}

#[derive(Clone, Debug, PartialEq)]
pub struct Job {
    pub id: String,
    pub stage: Stage,
    /// Arguments after the binary name.
    pub args: Vec<String>,
    /// Arguments to continue an interrupted run, when the command can resume.
    pub resume_args: Option<Vec<String>>,
    pub deps: Vec<String>,
    pub output: Output,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum JobState {
    Done,
    Resumable,
    Fresh,
}

impl Job {
    pub fn state(&self) -> JobState {
        match &self.output {
            Output::File(p) => {
                if p.exists() {
                    JobState::Done
                } else {
                    JobState::Fresh
                }
            }
            Output::RunDir(d) => match RunInfo::read(d) {
                Ok(i) if i.status == "completed" || i.status == "diverged" => JobState::Done,
                _ if self.resume_args.is_some() && d.join(CHECKPOINT).exists() => {
                    JobState::Resumable
                }
                _ => JobState::Fresh,
            },
        }
    }

    /// The command line to run now (resume when possible).
    pub fn command(&self) -> Vec<String> {
        match (self.state(), &self.resume_args) {
            (JobState::Resumable, Some(r)) => r.clone(),
            _ => self.args.clone(),
        }
    }
}

#[derive(Debug, thiserror::Error)]
#[error("study config: {0}")]
pub struct ExpandError(pub String);

fn s<T: ToString>(v: T) -> String {
    v.to_string()
}

fn with_sets(mut args: Vec<String>, sets: &[String]) -> Vec<String> {
    for x in sets {
        args.push("--set".into());
        args.push(x.clone());
    }
    args
}

/// All jobs of a study, in dependency order.
pub fn expand(cfg: &StudyConfig) -> Result<Vec<Job>, ExpandError> {
    let root = PathBuf::from(&cfg.runs_dir);
    let mut jobs = Vec::new();
    let p = |x: &Path| x.display().to_string();

    // Demonstrators.
    let mut demo_dirs: BTreeMap<(String, u64), (String, PathBuf)> = BTreeMap::new();
    for d in &cfg.demonstrators {
        for &seed in &d.seeds {
            let dir = root.join(format!("demo-{}-s{seed}", d.name));
            let id = format!("demo/{}-s{seed}", d.name);
            let snaps = d
                .snapshots
                .iter()
                .map(|x| x.to_string())
                .collect::<Vec<_>>()
                .join(",");
            let args = with_sets(
                vec![
                    s("train-demo"),
                    s("--out"),
                    p(&dir),
                    s("--flavour"),
                    d.flavour.clone(),
                    s("--steps"),
                    s(d.steps),
                    s("--snapshots"),
                    snaps,
                    s("--seed"),
                    s(seed),
                ],
                &d.set,
            );
            let resume = vec![
                s("train-demo"),
                s("--resume"),
                p(&dir),
                s("--steps"),
                s(d.steps),
            ];
            jobs.push(Job {
                id: id.clone(),
                stage: Stage::Demo,
                args,
                resume_args: Some(resume),
                deps: vec![],
                output: Output::RunDir(dir.clone()),
            });
            demo_dirs.insert((d.name.clone(), seed), (id, dir));
        }
    }

    // Datasets and mixes.
    let mut data_files: BTreeMap<String, (String, PathBuf)> = BTreeMap::new();
    for ds in &cfg.datasets {
        let file = root.join("data").join(format!("{}.h5", ds.name));
        let id = format!("data/{}", ds.name);
        let (policy, deps) = if ds.policy == "random" {
            (s("random"), vec![])
        } else {
            let (name, step) = ds.policy.split_once('@').ok_or_else(|| {
                ExpandError(format!(
                    "dataset {}: policy `{}` is neither `random` nor NAME@STEP",
                    ds.name, ds.policy
                ))
            })?;
            let (did, dir) = demo_dirs
                .get(&(name.to_string(), ds.demo_seed))
                .ok_or_else(|| {
                    ExpandError(format!(
                        "dataset {}: no demonstrator `{name}` with seed {}",
                        ds.name, ds.demo_seed
                    ))
                })?;
            let d = cfg
                .demonstrators
                .iter()
                .find(|d| d.name == name)
                .expect("found above");
            let st: u64 = step.parse().map_err(|_| {
                ExpandError(format!("dataset {}: bad snapshot step `{step}`", ds.name))
            })?;
            if !d.snapshots.contains(&st) {
                return Err(ExpandError(format!(
                    "dataset {}: demonstrator `{name}` has no snapshot at {st} (it has {:?})",
                    ds.name, d.snapshots
                )));
            }
            (p(&dir.join("snapshots").join(step)), vec![did.clone()])
        };
        let args = vec![
            s("collect"),
            s("--policy"),
            policy,
            s("--episodes"),
            s(ds.episodes),
            s("--steps-per-episode"),
            s(ds.steps_per_episode),
            s("--seed"),
            s(ds.seed),
            s("--domain"),
            s(ds.domain),
            s("--out"),
            p(&file),
        ];
        if data_files.contains_key(&ds.name) {
            return Err(ExpandError(format!(
                "dataset name `{}` is used twice",
                ds.name
            )));
        }
        jobs.push(Job {
            id: id.clone(),
            stage: Stage::Data,
            args,
            resume_args: None,
            deps,
            output: Output::File(file.clone()),
        });
        data_files.insert(ds.name.clone(), (id, file));
    }
    for m in &cfg.mixes {
        let file = root.join("data").join(format!("{}.h5", m.name));
        let id = format!("mix/{}", m.name);
        let mut args = vec![
            s("data"),
            s("combine"),
            s("--out"),
            p(&file),
            s("--name"),
            m.name.clone(),
        ];
        let mut deps = Vec::new();
        for part in &m.parts {
            let (name, opts) = part.split_once(':').unwrap_or((part, ""));
            let (did, f) = data_files
                .get(name)
                .ok_or_else(|| ExpandError(format!("mix {}: unknown dataset `{name}`", m.name)))?;
            deps.push(did.clone());
            args.push(if opts.is_empty() {
                p(f)
            } else {
                format!("{}:{opts}", p(f))
            });
        }
        jobs.push(Job {
            id: id.clone(),
            stage: Stage::Mix,
            args,
            resume_args: None,
            deps,
            output: Output::File(file.clone()),
        });
        data_files.insert(m.name.clone(), (id, file));
    }
    let data = |owner: &str, name: &str| {
        data_files
            .get(name)
            .cloned()
            .ok_or_else(|| ExpandError(format!("{owner}: unknown dataset `{name}`")))
    };

    // Models.
    let mut model_runs: BTreeMap<String, Vec<(f64, u64, String, PathBuf)>> = BTreeMap::new();
    for m in &cfg.models {
        for &beta in &m.betas {
            for &seed in &m.seeds {
                let dir = root.join(format!("model-{}-{}-b{beta}-s{seed}", m.name, m.objective));
                let id = format!("model/{}-{}-b{beta}-s{seed}", m.name, m.objective);
                let mut args = vec![s("train-model")];
                let mut deps = Vec::new();
                for d in &m.data {
                    let (did, f) = data(&format!("model {}", m.name), d)?;
                    args.push(s("--data"));
                    args.push(p(&f));
                    deps.push(did);
                }
                args.extend([
                    s("--objective"),
                    m.objective.clone(),
                    s("--beta"),
                    s(beta),
                    s("--rex-epochs-multiplier"),
                    s(m.rex_epochs_multiplier),
                    s("--seed"),
                    s(seed),
                    s("--out"),
                    p(&dir),
                ]);
                let args = with_sets(args, &m.set);
                jobs.push(Job {
                    id: id.clone(),
                    stage: Stage::Model,
                    args,
                    resume_args: None,
                    deps,
                    output: Output::RunDir(dir.clone()),
                });
                model_runs
                    .entry(m.name.clone())
                    .or_default()
                    .push((beta, seed, id, dir));
            }
        }
    }

    // Policies: policy seed k is paired with model seed k (cycling when fewer model seeds).
    let mut policy_dirs = Vec::new();
    for pol in &cfg.policies {
        let models = model_runs.get(&pol.model).ok_or_else(|| {
            ExpandError(format!(
                "policy {}: unknown model group `{}`",
                pol.name, pol.model
            ))
        })?;
        let (real_id, real) = data(&format!("policy {}", pol.name), &pol.data)?;
        let starts: Vec<String> = if pol.start_data.is_empty() {
            vec![pol.data.clone()]
        } else {
            pol.start_data.clone()
        };
        let mut betas: Vec<f64> = models.iter().map(|m| m.0).collect();
        betas.dedup();
        for start in &starts {
            let (start_id, start_file) = data(&format!("policy {}", pol.name), start)?;
            for &lambda in &pol.lambdas {
                for &h in &pol.horizons {
                    for &beta in &betas {
                        let seeds_of_beta: Vec<&(f64, u64, String, PathBuf)> =
                            models.iter().filter(|m| m.0 == beta).collect();
                        for (k, &seed) in pol.seeds.iter().enumerate() {
                            let (_, mseed, mid, mdir) = seeds_of_beta[k % seeds_of_beta.len()];
                            let dir = root.join(format!(
                                "policy-{}-{start}-l{lambda}-h{h}-b{beta}-ms{mseed}-s{seed}",
                                pol.name
                            ));
                            let id = format!(
                                "policy/{}-{start}-l{lambda}-h{h}-b{beta}-ms{mseed}-s{seed}",
                                pol.name
                            );
                            let args = with_sets(
                                vec![
                                    s("train-policy"),
                                    s("--model"),
                                    p(mdir),
                                    s("--data"),
                                    p(&real),
                                    s("--start-data"),
                                    p(&start_file),
                                    s("--lambda"),
                                    s(lambda),
                                    s("--horizon"),
                                    s(h),
                                    s("--steps"),
                                    s(pol.steps),
                                    s("--seed"),
                                    s(seed),
                                    s("--out"),
                                    p(&dir),
                                ],
                                &pol.set,
                            );
                            let resume = vec![
                                s("train-policy"),
                                s("--resume"),
                                p(&dir),
                                s("--steps"),
                                s(pol.steps),
                            ];
                            let mut deps = vec![mid.clone(), real_id.clone()];
                            if start_id != real_id {
                                deps.push(start_id.clone());
                            }
                            jobs.push(Job {
                                id,
                                stage: Stage::Policy,
                                args,
                                resume_args: Some(resume),
                                deps,
                                output: Output::RunDir(dir.clone()),
                            });
                            policy_dirs.push(dir);
                        }
                    }
                }
            }
        }
    }

    // Evaluation and report.
    let all_models: Vec<&(f64, u64, String, PathBuf)> = model_runs.values().flatten().collect();
    let mut eval_ids = Vec::new();
    if !cfg.eval.model_sets.is_empty() && !all_models.is_empty() {
        let dir = root.join("eval-models");
        let mut args = vec![s("eval"), s("models"), s("--models")];
        args.extend(all_models.iter().map(|m| p(&m.3)));
        args.push(s("--datasets"));
        let mut deps: Vec<String> = all_models.iter().map(|m| m.2.clone()).collect();
        for name in &cfg.eval.model_sets {
            let (did, f) = data("eval.model_sets", name)?;
            args.push(p(&f));
            deps.push(did);
        }
        args.extend([s("--out"), p(&dir)]);
        jobs.push(Job {
            id: "eval/models".into(),
            stage: Stage::Eval,
            args,
            resume_args: None,
            deps,
            output: Output::RunDir(dir),
        });
        eval_ids.push("eval/models".to_string());
    }
    if cfg.eval.policy_episodes > 0 && !policy_dirs.is_empty() {
        let dir = root.join("eval-policies");
        let mut args = vec![s("eval"), s("policies"), s("--policies")];
        args.extend(policy_dirs.iter().map(|d| p(d)));
        args.push(s("--models"));
        args.extend(all_models.iter().map(|m| p(&m.3)));
        args.extend([
            s("--episodes"),
            s(cfg.eval.policy_episodes),
            s("--out"),
            p(&dir),
        ]);
        let deps = jobs
            .iter()
            .filter(|j| j.stage == Stage::Policy)
            .map(|j| j.id.clone())
            .collect();
        jobs.push(Job {
            id: "eval/policies".into(),
            stage: Stage::Eval,
            args,
            resume_args: None,
            deps,
            output: Output::RunDir(dir),
        });
        eval_ids.push("eval/policies".to_string());
    }
    let report_deps: Vec<String> = if eval_ids.is_empty() {
        jobs.iter().map(|j| j.id.clone()).collect()
    } else {
        eval_ids
    };
    let report_dir = root.join("report");
    jobs.push(Job {
        id: "report".into(),
        stage: Stage::Report,
        args: vec![s("report"), p(&root), s("--out"), p(&report_dir)],
        resume_args: None,
        deps: report_deps,
        output: Output::File(report_dir.join("report.md")),
    });
    Ok(jobs)
}
