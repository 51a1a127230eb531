use std::path::PathBuf;

use anyhow::Context;
use clap::Args;

#[derive(Debug, Args)]
pub struct ReportArgs {
    /// Directory holding run directories (searched recursively for run.json).
    pub runs_dir: PathBuf,
    /// Report directory: report.md, one CSV per table and plots/ are written into it (each file
    /// atomically); nothing else in it is touched.
    #[arg(long)]
    pub out: PathBuf,
}

pub fn run(a: ReportArgs) -> anyhow::Result<()> {
    if !a.runs_dir.is_dir() {
        anyhow::bail!(
            "{}: no such directory (the folder that holds the run directories)",
            a.runs_dir.display()
        );
    }
    if a.out.exists() && !a.out.is_dir() {
        anyhow::bail!(
            "--out {}: exists and is not a directory (the report is a folder of files)",
            a.out.display()
        );
    }
    let r = crate::eval::report::write(&a.runs_dir, &a.out)
        .with_context(|| format!("building the report of {}", a.runs_dir.display()))?;
    println!("{}", r.markdown);
    println!("wrote {}", a.out.join("report.md").display());
    Ok(())
}
