//! The flags the SAC training commands share after their own: threads, TensorBoard output,
//! `--print-config` and `--set`. Declared once here; each command words their help for what
//! it trains (`mut_arg` on the command).
use std::path::PathBuf;

use clap::Args;

#[derive(Debug, Args)]
pub struct RunFlags {
    #[arg(long, default_value_t = crate::config::default_threads(), value_parser = super::thread_count)]
    pub threads: usize,
    #[arg(long, value_name = "DIR")]
    pub tensorboard: Option<PathBuf>,
    /// Print the resolved config as TOML and exit without training.
    #[arg(long)]
    pub print_config: bool,
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub set: Vec<String>,
}
