//! The command line: one flat floor of argument parsing and printing. Each command resolves its
//! flags into a config and calls one library function; no command module imports another.
mod bench;
mod collect;
mod data;
mod eval;
mod pipeline;
mod report;
mod select_beta;
mod train_demo;
mod train_model;
mod train_policy;

use std::process::ExitCode;

use clap::{Parser, Subcommand};

/// Offline model-based RL (MOPO) with Risk-Extrapolated dynamics ensembles on MuJoCo
/// HalfCheetah.
#[derive(Debug, Parser)]
#[command(name = "mopo-rex", version, about, long_about = None)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Debug, Subcommand)]
pub enum Command {
    /// Roll a demonstrator in HalfCheetah and write a D4RL-layout HDF5 dataset.
    Collect(collect::CollectArgs),
    /// Train a SAC demonstrator online on HalfCheetah, with snapshots and checkpoints.
    TrainDemo(train_demo::TrainDemoArgs),
    /// Train a probabilistic dynamics ensemble (MOPO's recipe, then V-REx / MM-REx / Group DRO).
    TrainModel(train_model::TrainModelArgs),
    /// Train a policy offline with MOPO (MBPO at --lambda 0) on a learned ensemble.
    TrainPolicy(train_policy::TrainPolicyArgs),
    /// Evaluate models, policies and the penalty-vs-error fit.
    #[command(subcommand)]
    Eval(eval::EvalCommand),
    /// The study's tables and plots from run directories (nothing is retrained).
    Report(report::ReportArgs),
    /// Run a whole study (default: the embedded quickstart) as parallel, resumable jobs, or emit
    /// it as Slurm job arrays.
    Pipeline(pipeline::PipelineArgs),
    /// Choose β by leave-one-domain-out cross-validation, then retrain on all domains.
    SelectBeta(select_beta::SelectBetaArgs),
    /// Inspect, check and combine dataset files.
    #[command(subcommand)]
    Data(data::DataCommand),
    /// Measure throughput.
    #[command(subcommand)]
    Bench(bench::BenchCommand),
}

pub fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Command::Collect(a) => collect::run(a),
        Command::TrainDemo(a) => train_demo::run(a),
        Command::TrainModel(a) => train_model::run(a),
        Command::TrainPolicy(a) => train_policy::run(a),
        Command::Eval(c) => eval::run(c),
        Command::Report(a) => report::run(a),
        Command::Pipeline(a) => pipeline::run(a),
        Command::SelectBeta(a) => select_beta::run(a),
        Command::Data(c) => data::run(c),
        Command::Bench(c) => bench::run(c),
    }
}

/// Resolves and validates a command line (without the binary name) exactly as the command would
/// before its first write, and runs nothing. Returns the notices the command would print. Only
/// the training commands have configs; every other command line is checked by clap alone.
pub(crate) fn check_command(args: &[String]) -> anyhow::Result<Vec<String>> {
    let cli =
        Cli::try_parse_from(std::iter::once("mopo-rex").chain(args.iter().map(|s| s.as_str())))
            .map_err(|e| anyhow::anyhow!("{}", e.render().to_string().trim()))?;
    Ok(match &cli.command {
        Command::TrainDemo(a) if a.resume.is_none() => {
            train_demo::resolve(a)?;
            a.notices()
        }
        Command::TrainModel(a) => {
            train_model::resolve(a)?;
            vec![]
        }
        Command::TrainPolicy(a) if a.resume.is_none() => {
            let mut n = a.notices();
            n.extend(train_policy::resolve(a)?.1);
            n
        }
        Command::TrainDemo(a) => a.notices(),
        Command::TrainPolicy(a) => a.notices(),
        Command::SelectBeta(a) => {
            select_beta::resolve(a)?;
            vec![]
        }
        _ => vec![],
    })
}

/// The notice for a flag given by its old name, which goes in the next release.
fn renamed_notice(used_old: bool, old: &str, new: &str) -> Option<String> {
    used_old.then(|| format!("{old} is now {new}; the old name goes in the next release"))
}

/// Entry point of the binary: 0 on success, 1 on a failed run, 2 on a usage error (clap).
/// A closed stdout (`mopo-rex report … | head`) ends the program quietly with 0.
pub fn main() -> ExitCode {
    // `println!` panics when the reader of stdout has gone, and Rust ignores SIGPIPE. Resetting
    // SIGPIPE needs unsafe code, so that one panic is recognised instead: silenced here, and
    // caught below, which covers every `println!` of every command.
    let default_hook = std::panic::take_hook();
    std::panic::set_hook(Box::new(move |info| {
        if !info.payload_as_str().is_some_and(is_broken_stdout) {
            default_hook(info);
        }
    }));
    let cli = Cli::parse();
    match std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| run(cli))) {
        Ok(Ok(())) => ExitCode::SUCCESS,
        Ok(Err(e)) => {
            eprintln!("error: {e:#}");
            ExitCode::from(1)
        }
        Err(payload) => {
            let msg = payload
                .downcast_ref::<String>()
                .map(String::as_str)
                .or_else(|| payload.downcast_ref::<&str>().copied());
            if msg.is_some_and(is_broken_stdout) {
                ExitCode::SUCCESS
            } else {
                std::panic::resume_unwind(payload)
            }
        }
    }
}

/// The message of `println!`'s panic on EPIPE.
fn is_broken_stdout(msg: &str) -> bool {
    msg.starts_with("failed printing to stdout") && msg.contains("Broken pipe")
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::CommandFactory;

    #[test]
    fn cli_is_well_formed_and_every_flag_is_documented() {
        Cli::command().debug_assert();
        fn walk(cmd: &clap::Command) {
            for a in cmd.get_arguments() {
                let id = a.get_id().as_str();
                if id == "help" || id == "version" {
                    continue;
                }
                assert!(
                    a.get_help().is_some(),
                    "flag `{id}` of `{}` has no doc",
                    cmd.get_name()
                );
            }
            for s in cmd.get_subcommands() {
                walk(s);
            }
        }
        walk(&Cli::command());
    }

    #[test]
    fn parses_collect() {
        let c = Cli::try_parse_from([
            "mopo-rex",
            "collect",
            "--policy",
            "random",
            "--episodes",
            "3",
            "--steps-per-episode",
            "10",
            "--seed",
            "1",
            "--out",
            "x.h5",
        ])
        .unwrap();
        assert!(matches!(c.command, Command::Collect(_)));
    }
}
