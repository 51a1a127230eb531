use std::path::PathBuf;

use anyhow::{Context, bail};
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};

use crate::data::collect::{CollectConfig, collect, random_policy};
use crate::data::{Metadata, hdf5_io};

#[derive(Debug, Args)]
pub struct CollectArgs {
    /// Behaviour policy: `random` (uniform in [-1, 1]).
    #[arg(long)]
    pub policy: String,
    /// Number of episodes.
    #[arg(long)]
    pub episodes: usize,
    /// Steps per episode (at most 1000, HalfCheetah's time limit).
    #[arg(long, default_value_t = 1000)]
    pub steps_per_episode: usize,
    /// Seed; episode i draws from streams derived from (seed, i).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Output HDF5 file (written atomically).
    #[arg(long)]
    pub out: PathBuf,
    /// Domain id written on every row.
    #[arg(long, default_value_t = 0)]
    pub domain: i32,
    /// Demonstrator name stored in the metadata (default: the policy's name).
    #[arg(long)]
    pub name: Option<String>,
    /// Worker threads (the file is the same for any count).
    #[arg(long, default_value_t = super::default_threads())]
    pub threads: usize,
}

pub fn run(a: CollectArgs) -> anyhow::Result<()> {
    if a.episodes == 0 {
        bail!("--episodes must be at least 1");
    }
    if a.steps_per_episode == 0 || a.steps_per_episode > 1000 {
        bail!("--steps-per-episode must be in 1..=1000 (HalfCheetah truncates at 1000)");
    }
    if a.policy != "random" {
        bail!("unknown --policy `{}`: use `random`", a.policy);
    }
    let name = a.name.clone().unwrap_or_else(|| "random".to_string());
    let meta = Metadata {
        demonstrator: name.clone(),
        algorithm: "random".into(),
        seed: a.seed,
        episodes: a.episodes as u64,
        steps_per_episode: a.steps_per_episode as u64,
        tool_version: env!("CARGO_PKG_VERSION").into(),
        domain_names: [(a.domain, name)].into_iter().collect(),
        ..Metadata::default()
    };
    let cfg = CollectConfig {
        episodes: a.episodes,
        steps_per_episode: a.steps_per_episode,
        seed: a.seed,
        threads: a.threads,
        domain: a.domain,
    };
    let bar = ProgressBar::new(a.episodes as u64).with_style(
        ProgressStyle::with_template("collect {bar:30} {pos}/{len} episodes  {per_sec}  eta {eta}")
            .expect("static template"),
    );
    let ds = collect(&cfg, meta, random_policy, &|| bar.inc(1)).context("collecting episodes")?;
    bar.finish_and_clear();
    hdf5_io::write(&a.out, &ds).with_context(|| format!("writing {}", a.out.display()))?;
    println!(
        "wrote {} ({} rows, {} episodes)",
        a.out.display(),
        ds.len(),
        a.episodes
    );
    Ok(())
}
