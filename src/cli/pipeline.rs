use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::{Context, bail};
use clap::Args;

use crate::config::{self, Validate};
use crate::pipeline::jobs::{Job, JobState, SKIPPED_CSV, Skip, record_done, study_states};
use crate::pipeline::lock::RunnerLock;
use crate::pipeline::plan::{PlanLine, Rates, TaskResources};
use crate::pipeline::runner::{Threads, run_jobs};
use crate::pipeline::{Stage, StudyConfig, config::QUICKSTART, jobs::expand_with_skips, slurm};

#[derive(Debug, Args)]
pub struct PipelineArgs {
    /// Study config (TOML); default: the embedded quickstart (configs/quickstart.toml).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Parallel jobs (default: the machine's cores).
    #[arg(long, default_value_t = crate::config::default_threads(), value_parser = job_count)]
    pub jobs: usize,
    /// Worker threads of each training job (passed on as its `--threads`; results do not
    /// depend on it). Default: at each training job's start, the cores no running job holds,
    /// shared among the training jobs that can start then (a lone job gets every free core);
    /// with `--job`, `$SLURM_CPUS_PER_TASK` when set.
    #[arg(long, value_parser = super::thread_count)]
    pub threads: Option<usize>,
    /// Run only this stage's jobs (their dependencies must already be complete).
    #[arg(long, value_enum)]
    pub only: Option<Stage>,
    /// List the jobs and their commands without running anything.
    #[arg(long)]
    pub dry_run: bool,
    /// Run one job by its id (as `--dry-run` lists them), the way the runner would: skip it when
    /// its outputs are complete, resume it from its checkpoint when it has one. What each Slurm
    /// array task runs, so a requeued or resubmitted task continues.
    #[arg(long, conflicts_with_all = ["dry_run", "emit", "only"])]
    pub job: Option<String>,
    /// Write cluster scripts instead of running: `--emit slurm OUT_DIR`.
    #[arg(long, num_args = 2, value_names = ["FORMAT", "OUT_DIR"])]
    pub emit: Option<Vec<String>>,
    /// Measure this machine's rates for the plan again (a few seconds) instead of using the
    /// ones cached for its CPU. `--dry-run` measures them when none are cached; `--emit` uses
    /// the cached ones, else the project's reference rates.
    #[arg(long, conflicts_with = "job")]
    pub calibrate: bool,
    /// Override a study key, e.g. `--set d4rl.dir=/data/d4rl` or `--set runs_dir=runs/x`.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub set: Vec<String>,
}

/// `--jobs N`: at least one (0 would run nothing and say it succeeded).
fn job_count(s: &str) -> Result<usize, String> {
    match s.parse::<usize>() {
        Ok(0) => Err("must be at least 1 (it is the number of jobs run at once)".into()),
        Ok(n) if n > super::MAX_THREADS => Err(format!(
            "{n} is more than {} jobs at once",
            super::MAX_THREADS
        )),
        Ok(n) => Ok(n),
        Err(e) => Err(format!("{e} (a whole number of parallel jobs, at least 1)")),
    }
}

pub fn load(path: &Option<PathBuf>, sets: &[String]) -> anyhow::Result<StudyConfig> {
    let cfg = match path {
        Some(p) => config::load(p)?,
        None => config::parse(QUICKSTART, "embedded configs/quickstart.toml")?,
    };
    Ok(config::apply_overrides(&cfg, sets)?)
}

/// Says once, on stderr, which parts of the study do not run and why, and records them in
/// `RUNS_DIR/skipped.csv` so the report can mark the cells they would have filled.
fn note_skips(cfg: &StudyConfig, skips: &[Skip], write: bool) -> anyhow::Result<()> {
    let file = PathBuf::from(&cfg.runs_dir).join(SKIPPED_CSV);
    if skips.is_empty() {
        if write && file.exists() {
            std::fs::remove_file(&file).with_context(|| format!("removing {}", file.display()))?;
        }
        return Ok(());
    }
    eprintln!(
        "note: {} part(s) of this study are skipped, their cells marked \"{}\" in the report:",
        skips.len(),
        crate::pipeline::jobs::NEEDS_D4RL
    );
    for s in skips {
        let feeds = if s.feeds.is_empty() {
            String::new()
        } else {
            format!(" [{}]", s.feeds)
        };
        eprintln!("  {:<7} {}{feeds}: {}", s.stage, s.what, s.why);
    }
    eprintln!("  {}", crate::pipeline::jobs::D4RL_HINT);
    if write {
        std::fs::create_dir_all(&cfg.runs_dir)
            .with_context(|| format!("creating {}", cfg.runs_dir))?;
        let mut w = csv::Writer::from_writer(Vec::new());
        for s in skips {
            w.serialize(s)?;
        }
        crate::io::atomic::write_bytes(&file, &w.into_inner()?)
            .with_context(|| format!("writing {}", file.display()))?;
    }
    Ok(())
}

/// Checks every job's command line as its command would (flags, `--set` keys and values), so
/// a bad value fails the whole study before its first job instead of one job hours in. Prints
/// each distinct notice once, on stderr.
fn check_jobs(jobs: &[Job]) -> anyhow::Result<()> {
    let mut notes: Vec<(String, usize)> = Vec::new();
    for j in jobs {
        for n in super::check_command(&j.args).with_context(|| format!("job {}", j.id))? {
            match notes.iter_mut().find(|(m, _)| *m == n) {
                Some((_, k)) => *k += 1,
                None => notes.push((n, 1)),
            }
        }
    }
    for (n, k) in notes {
        eprintln!("note: {n} ({k} job{})", if k == 1 { "" } else { "s" });
    }
    Ok(())
}

/// The plan: jobs, what each stage feeds, and estimated CPU-hours (see `pipeline::plan`).
/// The plan's rates: this machine's, measured now with `--calibrate` (or, when `measure`, if
/// none are cached for its CPU), else cached, else the reference rates — which
/// `MOPO_REX_RATES=reference` asks for outright.
fn plan_rates(a: &PipelineArgs, measure: bool) -> Rates {
    use crate::bench::calibrate;
    if !a.calibrate && std::env::var("MOPO_REX_RATES").is_ok_and(|v| v == "reference") {
        return Rates::reference();
    }
    let cached = if a.calibrate {
        None
    } else {
        calibrate::cached()
    };
    match cached {
        Some(r) => r,
        None if a.calibrate || measure => {
            eprintln!(
                "measuring this machine's rates for the plan (a few seconds; cached in {})",
                calibrate::cache_file().map_or("nowhere".into(), |f| f.display().to_string())
            );
            calibrate::calibrate()
        }
        None => Rates::reference(),
    }
}

/// The plan at `rates`, with the stage specs that do not run here zeroed.
fn plan_lines(cfg: &StudyConfig, skips: &[Skip], rates: &Rates) -> Vec<PlanLine> {
    let mut lines = crate::pipeline::plan::plan(cfg, rates);
    // A stage spec that does not run here still shows, so the plan lists every table.
    let need = crate::pipeline::jobs::NEEDS_D4RL;
    for l in &mut lines {
        let of_spec = |s: &&Skip| s.stage == l.stage;
        if skips.iter().filter(of_spec).any(|s| s.what == l.name) {
            l.feeds = format!("{} — skipped here: {need}", l.feeds);
            l.jobs = 0;
            l.cpu_hours = 0.0;
            l.job_hours = 0.0;
        } else if skips
            .iter()
            .filter(of_spec)
            .any(|s| s.what.starts_with(&format!("{} (", l.name)))
        {
            l.feeds = format!("{} — in part skipped here: {need}", l.feeds);
        }
    }
    lines
}

fn print_plan(lines: &[PlanLine], rates: &Rates, workers: usize) {
    let from = if rates.source == "reference" {
        "this project's reference rates (one Intel Xeon core), ± about 2×".to_string()
    } else {
        format!("rates measured on this machine's CPU ({})", rates.source)
    };
    println!("\nplan (one thread per job; {from}):");
    println!(
        "{:<7} {:<28} {:>5} {:>10} {:>9} {:>9}  feeds",
        "stage", "spec", "jobs", "CPU-h", "job h", "job MiB"
    );
    for l in lines {
        println!(
            "{:<7} {:<28} {:>5} {:>10.2} {:>9.3} {:>9.0}  {}",
            l.stage, l.name, l.jobs, l.cpu_hours, l.job_hours, l.job_mem_mib, l.feeds
        );
    }
    let total: f64 = lines.iter().map(|l| l.cpu_hours).sum();
    let cores = crate::config::default_threads();
    let wall = crate::pipeline::plan::wall_hours(lines, workers, cores, rates);
    println!(
        "total   {:<28} {:>5} {:>10.2}",
        "",
        lines.iter().map(|l| l.jobs).sum::<usize>(),
        total,
    );
    println!(
        "wall time here: ≈ {} ({cores} cores, --jobs {workers}; training and data stages)",
        crate::io::progress::fmt_duration(wall * 3600.0)
    );
}

/// `--job ID`: one job, skipped when done, resumed when it can be.
fn run_one(jobs: &[Job], id: &str, exe: &Path, threads: usize, logs: &Path) -> anyhow::Result<()> {
    let Some(pos) = jobs.iter().position(|j| j.id == id) else {
        bail!("no job `{id}` in this study (`--dry-run` lists them)");
    };
    let job = &jobs[pos];
    let states = study_states(jobs, logs, true);
    for d in &job.deps {
        if let Some(k) = jobs.iter().position(|j| &j.id == d)
            && jobs[k].stage != Stage::Report
            && states[k] != JobState::Done
        {
            bail!("job {id}: its dependency {d} is not complete (or runs again: --dry-run)");
        }
    }
    if job.stage != Stage::Report && states[pos] == JobState::Done {
        println!("job {id}: already complete");
        return Ok(());
    }
    let cmd = job.command_with_threads_in(states[pos], threads);
    println!("job {id}: {}", cmd.join(" "));
    crate::run::signals::install();
    let st = crate::pipeline::runner::run_child(exe, &cmd, None)
        .with_context(|| format!("starting job {id}"))?;
    if let Some(sig) = crate::run::signals::requested()
        && !st.success()
    {
        crate::run::signals::mark_stopped();
        println!(
            "job {id}: stopped by {} after its checkpoint; run it again to resume",
            crate::run::signals::name(sig)
        );
        return Ok(());
    }
    if !st.success() {
        bail!("job {id} failed ({st})");
    }
    record_done(logs, job).with_context(|| format!("recording job {id} as done"))?;
    Ok(())
}

pub fn run(a: PipelineArgs) -> anyhow::Result<()> {
    let cfg = load(&a.config, &a.set)?;
    cfg.validate()?;
    let (jobs, skips) = expand_with_skips(&cfg)?;
    check_jobs(&jobs)?;
    note_skips(
        &cfg,
        &skips,
        !a.dry_run && a.emit.is_none() && a.job.is_none(),
    )?;
    if let Some(e) = &a.emit {
        let rates = plan_rates(&a, false);
        let planned = crate::pipeline::plan::stage_resources(
            &plan_lines(&cfg, &skips, &rates),
            cfg.slurm.cpus_per_task,
            &rates,
        );
        return emit(&cfg, &a, &jobs, e, &planned);
    }
    let logs = PathBuf::from(&cfg.runs_dir).join("logs");
    if a.dry_run {
        dry_run(&jobs, &logs, a.only);
        let rates = plan_rates(&a, true);
        print_plan(&plan_lines(&cfg, &skips, &rates), &rates, a.jobs);
        return Ok(());
    }
    let exe = std::env::current_exe().context("locating the mopo-rex binary")?;
    if let Some(id) = &a.job {
        let threads = a.threads.unwrap_or_else(|| {
            std::env::var("SLURM_CPUS_PER_TASK")
                .ok()
                .and_then(|v| v.parse().ok())
                // The jobs refuse --threads 0.
                .filter(|&n: &usize| n > 0)
                .unwrap_or_else(crate::config::default_threads)
        });
        return run_one(&jobs, id, &exe, threads, &logs);
    }
    run_all(&cfg, &jobs, &a, &exe, &logs)
}

/// `--emit slurm OUT_DIR`: the study's cluster scripts.
fn emit(
    cfg: &StudyConfig,
    a: &PipelineArgs,
    jobs: &[Job],
    e: &[String],
    planned: &BTreeMap<&'static str, TaskResources>,
) -> anyhow::Result<()> {
    if e[0] != "slurm" {
        bail!("--emit supports `slurm`, not `{}`", e[0]);
    }
    let out = PathBuf::from(&e[1]);
    let cwd = std::env::current_dir()?;
    // An earlier emission is kept whole, never written over: its scripts may be queued.
    if out.join("submit.sh").exists() {
        let aside = crate::run::aside_path(&out);
        std::fs::rename(&out, &aside)
            .with_context(|| format!("moving the earlier {} aside", out.display()))?;
        eprintln!(
            "note: {} held an earlier emission (submit.sh); it is now {}",
            out.display(),
            aside.display()
        );
    }
    let stages = slurm::emit(cfg, a.config.as_deref(), &a.set, jobs, &out, &cwd, planned)
        .with_context(|| format!("writing {}", out.display()))?;
    for (s, n) in stages {
        println!(
            "{:<7} {n:>5} array tasks  {}",
            s.name(),
            out.join(format!("{}.sbatch", s.name())).display()
        );
    }
    println!("submit with: bash {}", out.join("submit.sh").display());
    Ok(())
}

/// `--dry-run`: each job with its state and command line, the jobs per stage, and the plan.
fn dry_run(jobs: &[Job], logs: &Path, only: Option<Stage>) {
    let states = study_states(jobs, logs, false);
    for (j, state) in jobs.iter().zip(&states) {
        if only.is_some_and(|s| s != j.stage) {
            continue;
        }
        let live = match &j.output {
            crate::pipeline::jobs::Output::RunDir(d) => {
                crate::run::RunInfo::read(d).is_ok_and(|i| {
                    i.observed() == crate::run::Observed::Recorded(crate::run::RunStatus::Running)
                })
            }
            _ => false,
        };
        let st = match state {
            _ if live => "running",
            _ if j.stage == Stage::Report => "always",
            JobState::Done => "done",
            JobState::Resumable => "resume",
            JobState::Fresh => "todo",
            JobState::Stale => "stale",
        };
        println!("[{st:<7}] {:<48} {}", j.id, slurm::job_line(j));
    }
    for s in Stage::ALL {
        let n = jobs.iter().filter(|j| j.stage == s).count();
        if n > 0 {
            println!("{:<7} {n} jobs", s.name());
        }
    }
}

/// Runs the study's jobs with the local runner (one runner per runs directory).
fn run_all(
    cfg: &StudyConfig,
    jobs: &[Job],
    a: &PipelineArgs,
    exe: &Path,
    logs: &Path,
) -> anyhow::Result<()> {
    let _lock = RunnerLock::acquire(Path::new(&cfg.runs_dir))?;
    let threads = match a.threads {
        Some(n) => Threads::Fixed(n),
        None => Threads::Share {
            cores: crate::config::default_threads(),
        },
    };
    println!(
        "pipeline {}: {} jobs, {} workers, {}, logs in {}",
        cfg.name,
        jobs.len(),
        a.jobs,
        match threads {
            Threads::Fixed(n) => format!("{n} thread(s) per training job"),
            Threads::Share { cores } => format!(
                "{cores} cores shared among the training jobs that can start (a lone job gets all)"
            ),
        },
        logs.display()
    );
    let t0 = std::time::Instant::now();
    // SIGTERM/SIGINT/SIGUSR1 go on to the running jobs, which checkpoint; then the runner stops.
    crate::run::signals::install();
    let sum = run_jobs(jobs, a.jobs, threads, exe, logs, a.only);
    println!(
        "pipeline {}: {} ran, {} already complete, {} failed, {} blocked{}, in {:.0} s",
        cfg.name,
        sum.succeeded.len(),
        sum.skipped.len(),
        sum.failed.len(),
        sum.blocked.len(),
        if sum.other_stage.is_empty() {
            String::new()
        } else {
            format!(", {} of other stages not run", sum.other_stage.len())
        },
        t0.elapsed().as_secs_f64()
    );
    for (j, why) in &sum.failed {
        println!("  failed:  {j}: {why}");
    }
    for j in &sum.blocked {
        println!("  blocked: {j} (a dependency failed or is not complete)");
    }
    if let Some(sig) = crate::run::signals::requested()
        && !sum.interrupted.is_empty()
    {
        crate::run::signals::mark_stopped();
        println!(
            "pipeline {}: stopped by {}: {} job(s) interrupted or not started; run the same \
             command again to resume them",
            cfg.name,
            crate::run::signals::name(sig),
            sum.interrupted.len()
        );
        return Ok(());
    }
    let report = PathBuf::from(&cfg.runs_dir).join("report/report.md");
    if report.exists() {
        println!("report: {}", report.display());
    }
    if !sum.failed.is_empty() || !sum.blocked.is_empty() {
        bail!(
            "{} job(s) failed and {} were blocked",
            sum.failed.len(),
            sum.blocked.len()
        );
    }
    Ok(())
}
