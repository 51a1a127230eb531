//! `--emit slurm`: one sbatch job-array script per stage, chained with
//! `--dependency=afterok`. Array task i runs job i of the stage's list (`STAGE.jobs`, job ids)
//! through `mopo-rex pipeline --job ID`, which does what the local runner does: skips the job
//! when its outputs are complete and resumes it from its checkpoint when it has one — so a
//! requeued or resubmitted task continues instead of failing. `STAGE.commands` lists the
//! command lines themselves.
use std::path::Path;

use std::collections::BTreeMap;

use super::config::StudyConfig;
use super::jobs::{Job, Stage};
use super::plan::TaskResources;
use crate::io::atomic::write_bytes;

fn quote(a: &str) -> String {
    if !a.is_empty()
        && a.chars()
            .all(|c| c.is_ascii_alphanumeric() || "-_./:=,@+".contains(c))
    {
        a.to_string()
    } else {
        format!("'{}'", a.replace('\'', r"'\''"))
    }
}

/// The shell line of a job (binary from $MOPO_REX, default `mopo-rex`).
pub(crate) fn job_line(j: &Job) -> String {
    let mut s = String::from("\"${MOPO_REX:-mopo-rex}\"");
    for a in &j.args {
        s.push(' ');
        s.push_str(&quote(a));
    }
    s
}

/// Writes `STAGE.jobs`, `STAGE.sbatch` for each stage with jobs, and `submit.sh`, each stage's
/// tasks asking for the config's `[slurm]` resources, else `planned`'s. Returns the stages
/// written, in order, with their job counts.
pub fn emit(
    cfg: &StudyConfig,
    config_path: Option<&Path>,
    sets: &[String],
    jobs: &[Job],
    out: &Path,
    workdir: &Path,
    planned: &BTreeMap<&'static str, TaskResources>,
) -> std::io::Result<Vec<(Stage, usize)>> {
    let mut config_arg = match config_path {
        Some(p) => format!(" --config {}", quote(&p.display().to_string())),
        None => String::new(),
    };
    // Each array task expands the study again: it must see the same overrides.
    for x in sets {
        config_arg.push_str(&format!(" --set {}", quote(x)));
    }
    // The scripts name their own folder absolutely: sbatch resolves `--output` from where it is
    // called (submit.sh's folder), each task runs in `workdir`.
    let out = &if out.is_absolute() {
        out.to_path_buf()
    } else {
        workdir.join(out)
    };
    std::fs::create_dir_all(out)?;
    let mut stages = Vec::new();
    let mut submit = String::from(
        "#!/bin/bash\n# Submits the study's stages as job arrays, each waiting for the previous one.\nset -euo pipefail\ncd \"$(dirname \"$0\")\"\nprev=\"\"\n",
    );
    for stage in Stage::ALL {
        let of: Vec<&Job> = jobs.iter().filter(|j| j.stage == stage).collect();
        if of.is_empty() {
            continue;
        }
        let name = stage.name();
        let ids: String = of.iter().map(|j| j.id.clone() + "\n").collect();
        write_bytes(&out.join(format!("{name}.jobs")), ids.as_bytes())?;
        let lines: String = of.iter().map(|j| job_line(j) + "\n").collect();
        write_bytes(&out.join(format!("{name}.commands")), lines.as_bytes())?;
        let sb = sbatch_script(
            cfg,
            name,
            of.len(),
            out,
            workdir,
            &config_arg,
            planned.get(name),
        );
        write_bytes(&out.join(format!("{name}.sbatch")), sb.as_bytes())?;
        submit.push_str(&format!(
            "jid=$(sbatch --parsable ${{prev:+--dependency=afterok:$prev}} {name}.sbatch)\necho \"{name}: $jid ({} tasks)\"\nprev=$jid\n",
            of.len()
        ));
        stages.push((stage, of.len()));
    }
    write_bytes(&out.join("submit.sh"), submit.as_bytes())?;
    Ok(stages)
}

/// The sbatch script of stage `name`'s job array of `tasks` tasks.
fn sbatch_script(
    cfg: &StudyConfig,
    name: &str,
    tasks: usize,
    out: &Path,
    workdir: &Path,
    config_arg: &str,
    planned: Option<&TaskResources>,
) -> String {
    let sl = &cfg.slurm;
    let mut sb = String::from("#!/bin/bash\n");
    sb.push_str(&format!("#SBATCH --job-name={}-{name}\n", cfg.name));
    sb.push_str(&format!("#SBATCH --array=0-{}\n", tasks - 1));
    sb.push_str(&format!("#SBATCH --cpus-per-task={}\n", sl.cpus_per_task));
    match (sl.mem.as_str(), planned) {
        ("", Some(p)) => sb.push_str(&format!("#SBATCH --mem={}M\n", p.mem_mib)),
        ("", None) => {}
        (m, _) => sb.push_str(&format!("#SBATCH --mem={m}\n")),
    }
    match (sl.time.get(name), planned) {
        (Some(t), _) => sb.push_str(&format!("#SBATCH --time={t}\n")),
        (None, Some(p)) => sb.push_str(&format!("#SBATCH --time={}\n", p.time)),
        (None, None) => {}
    }
    if !sl.partition.is_empty() {
        sb.push_str(&format!("#SBATCH --partition={}\n", sl.partition));
    }
    sb.push_str(&format!(
        "#SBATCH --output={}\n",
        out.join(format!("slurm-{name}-%a.out")).display()
    ));
    // Five minutes before the time limit Slurm sends USR1 to this script, which hands it to
    // the job (it checkpoints) and requeues the task; a requeued task resumes.
    sb.push_str("#SBATCH --signal=B:USR1@300\n#SBATCH --requeue\n");
    for l in &sl.extra_lines {
        sb.push_str(l);
        sb.push('\n');
    }
    sb.push_str("set -euo pipefail\n");
    sb.push_str(&format!("cd {}\n", quote(&workdir.display().to_string())));
    sb.push_str(&format!(
        "job=$(sed -n \"$((SLURM_ARRAY_TASK_ID + 1))p\" {})\n",
        quote(&out.join(format!("{name}.jobs")).display().to_string())
    ));
    sb.push_str(&format!(
        "\"${{MOPO_REX:-mopo-rex}}\" pipeline{config_arg} --job \"$job\" &\n"
    ));
    sb.push_str(concat!(
        "pid=$!\n",
        "requeue=0\n",
        "trap 'kill -USR1 \"$pid\" 2>/dev/null || true; requeue=1' USR1\n",
        "trap 'kill -TERM \"$pid\" 2>/dev/null || true' TERM\n",
        "# A trapped signal ends `wait` early: wait again until the job has checkpointed and exited.\n",
        "while kill -0 \"$pid\" 2>/dev/null; do wait \"$pid\" || true; done\n",
        "status=0\n",
        "wait \"$pid\" || status=$?\n",
        "if [ \"$requeue\" = 1 ] && [ -n \"${SLURM_ARRAY_JOB_ID:-}\" ]; then\n",
        "  scontrol requeue \"${SLURM_ARRAY_JOB_ID}_${SLURM_ARRAY_TASK_ID}\" || true\n",
        "fi\n",
        "exit \"$status\"\n",
    ));
    sb
}
