//! The progress of a long command: an indicatif bar on a terminal, plain lines in a log.
//!
//! indicatif draws nothing when its stream is not a terminal, so a batch job's log (a Slurm
//! `.out`, the pipeline's `logs/<job>.log`) would show nothing between the first and the last
//! line. When stdout or stderr is not a terminal, [`Progress`] prints a plain line instead at
//! least every [`PLAIN_EVERY`] of wall time and every `every_n` units of progress, e.g.
//!
//! ```text
//! train-policy step 12000/500000 (2.4%) 85.2 updates/s elapsed 2m21s eta 1h35m eval 1234.5
//! ```
//!
//! and every event (snapshot, phase switch, checkpoint, job start and end) on its own line.
use std::io::IsTerminal;
use std::sync::Mutex;
use std::time::{Duration, Instant};

use indicatif::{ProgressBar, ProgressStyle};

/// Most wall time between two plain progress lines.
pub(crate) const PLAIN_EVERY: Duration = Duration::from_secs(30);

/// What a [`Progress`] shows.
#[derive(Clone, Debug)]
pub struct ProgressSpec {
    /// The command, first word of every plain line (`train-policy`).
    pub label: &'static str,
    /// What is counted (`step`, `epoch`, `jobs`).
    pub noun: &'static str,
    /// The number to reach; `None` for a spinner (early stopping decides).
    pub total: Option<u64>,
    /// The unit of the rate (`updates/s`); `None`: no rate or eta.
    pub rate: Option<&'static str>,
    /// A plain line at least every this many units (0 = on time only).
    pub every_n: u64,
    /// The indicatif template on a terminal.
    pub template: &'static str,
}

impl ProgressSpec {
    /// `every_n` for about 20 lines over `total`.
    pub fn twentieths(total: u64) -> u64 {
        total.div_ceil(20).max(1)
    }
}

enum Out {
    Bar(ProgressBar),
    Stdout,
    /// Tests: the lines, not printed.
    Capture(Vec<String>),
}

struct Plain {
    pos: u64,
    msg: String,
    start: Instant,
    start_pos: u64,
    last_time: Instant,
    last_pos: u64,
    /// Whether a line was printed at `last_pos`.
    printed: bool,
}

/// A progress bar on a terminal, plain lines otherwise. Every method takes `&self`, so one
/// `Progress` can be shared by threads.
pub struct Progress {
    spec: ProgressSpec,
    every: Duration,
    state: Mutex<(Plain, Out)>,
}

/// Prints a line to stdout and ignores a failure: a training run whose reader went away (`… |
/// head -1`, a closed terminal) goes on to its end, its progress lines going nowhere.
pub fn say(line: std::fmt::Arguments<'_>) {
    use std::io::Write;
    let mut out = std::io::stdout().lock();
    let _ = out.write_fmt(line).and_then(|_| out.write_all(b"\n"));
}

/// Whether progress is drawn as a bar: stdout and stderr are both terminals (indicatif draws on
/// stderr, the plain lines go to stdout).
pub(crate) fn interactive() -> bool {
    std::io::stdout().is_terminal() && std::io::stderr().is_terminal()
}

impl Progress {
    /// A bar on a terminal, plain lines otherwise, starting at `start`.
    pub fn new(spec: ProgressSpec, start: u64) -> Progress {
        let out = if interactive() {
            let bar = match spec.total {
                Some(t) => ProgressBar::new(t),
                None => ProgressBar::new_spinner(),
            };
            let bar = bar
                .with_style(ProgressStyle::with_template(spec.template).expect("static template"));
            bar.set_position(start);
            Out::Bar(bar)
        } else {
            Out::Stdout
        };
        Progress::with_out(spec, start, out, PLAIN_EVERY)
    }

    fn with_out(spec: ProgressSpec, start: u64, out: Out, every: Duration) -> Progress {
        let now = Instant::now();
        let plain = Plain {
            pos: start,
            msg: String::new(),
            start: now,
            start_pos: start,
            last_time: now,
            last_pos: start,
            printed: false,
        };
        Progress {
            spec,
            every,
            state: Mutex::new((plain, out)),
        }
    }

    /// Plain lines kept in memory (tests), a line due every `every` of wall time.
    pub fn capture(spec: ProgressSpec, start: u64, every: Duration) -> Progress {
        Progress::with_out(spec, start, Out::Capture(Vec::new()), every)
    }

    /// The captured lines so far (empty unless made by [`Progress::capture`]).
    pub fn captured(&self) -> Vec<String> {
        match &self.state.lock().unwrap().1 {
            Out::Capture(v) => v.clone(),
            _ => Vec::new(),
        }
    }

    pub fn set_position(&self, pos: u64) {
        let mut g = self.state.lock().unwrap();
        let (plain, out) = &mut *g;
        plain.pos = pos;
        match out {
            Out::Bar(b) => b.set_position(pos),
            _ => self.maybe_line(plain, out, Instant::now()),
        }
    }

    pub fn inc(&self, n: u64) {
        let pos = self.state.lock().unwrap().0.pos + n;
        self.set_position(pos);
    }

    /// The text after the numbers (`eval 1234.5`), shown from the next line or redraw on.
    pub fn set_message(&self, msg: impl Into<String>) {
        let msg = msg.into();
        let mut g = self.state.lock().unwrap();
        if let Out::Bar(b) = &g.1 {
            b.set_message(msg.clone());
        }
        g.0.msg = msg;
    }

    /// A line above the bar on a terminal, a line of the log otherwise.
    pub fn event(&self, line: impl AsRef<str>) {
        let mut g = self.state.lock().unwrap();
        match &mut g.1 {
            Out::Bar(b) => b.println(line.as_ref()),
            out => emit(out, line.as_ref()),
        }
    }

    /// A line of the log only (a terminal keeps just its bar).
    pub fn log(&self, line: impl AsRef<str>) {
        let mut g = self.state.lock().unwrap();
        if !matches!(g.1, Out::Bar(_)) {
            emit(&mut g.1, line.as_ref());
        }
    }

    /// Clears the bar, or prints the last position if no line showed it yet.
    pub fn finish(&self) {
        let mut g = self.state.lock().unwrap();
        let (plain, out) = &mut *g;
        match out {
            Out::Bar(b) => b.finish_and_clear(),
            _ => {
                if !(plain.printed && plain.last_pos == plain.pos) {
                    let line = self.line(plain, Instant::now());
                    emit(out, &line);
                    plain.printed = true;
                    plain.last_pos = plain.pos;
                }
            }
        }
    }

    fn maybe_line(&self, plain: &mut Plain, out: &mut Out, now: Instant) {
        let n = self.spec.every_n;
        let by_count = n > 0 && plain.pos >= plain.last_pos.saturating_add(n);
        let by_time = now.duration_since(plain.last_time) >= self.every;
        if by_count || by_time {
            let line = self.line(plain, now);
            emit(out, &line);
            plain.last_time = now;
            plain.last_pos = plain.pos;
            plain.printed = true;
        }
    }

    /// `label noun pos/total (pct%) rate unit elapsed … eta … msg`.
    fn line(&self, p: &Plain, now: Instant) -> String {
        let s = &self.spec;
        let mut line = format!("{} {} {}", s.label, s.noun, p.pos);
        if let Some(t) = s.total {
            let pct = if t == 0 {
                100.0
            } else {
                100.0 * p.pos as f64 / t as f64
            };
            line += &format!("/{t} ({pct:.1}%)");
        }
        let secs = now.duration_since(p.start).as_secs_f64();
        let done = p.pos.saturating_sub(p.start_pos) as f64;
        if let Some(unit) = s.rate
            && secs > 0.0
        {
            line += &format!(" {} {unit}", fmt_rate(done / secs));
        }
        line += &format!(" elapsed {}", fmt_duration(secs));
        if let (Some(t), Some(_)) = (s.total, s.rate)
            && done > 0.0
            && p.pos < t
        {
            let eta = (t - p.pos) as f64 * secs / done;
            line += &format!(" eta {}", fmt_duration(eta));
        }
        if !p.msg.is_empty() {
            line.push(' ');
            line += &p.msg;
        }
        line
    }
}

fn emit(out: &mut Out, line: &str) {
    match out {
        Out::Capture(v) => v.push(line.to_string()),
        _ => say(format_args!("{line}")),
    }
}

fn fmt_rate(r: f64) -> String {
    if r >= 100.0 {
        format!("{r:.0}")
    } else if r >= 10.0 {
        format!("{r:.1}")
    } else {
        format!("{r:.2}")
    }
}

/// `42s`, `12m05s`, `1h35m`, `3d04h`.
pub(crate) fn fmt_duration(secs: f64) -> String {
    let s = if secs.is_finite() && secs > 0.0 {
        secs.round() as u64
    } else {
        0
    };
    match s {
        0..60 => format!("{s}s"),
        60..3600 => format!("{}m{:02}s", s / 60, s % 60),
        3600..86400 => format!("{}h{:02}m", s / 3600, s % 3600 / 60),
        _ => format!("{}d{:02}h", s / 86400, s % 86400 / 3600),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec(total: Option<u64>, every_n: u64) -> ProgressSpec {
        ProgressSpec {
            label: "train-policy",
            noun: "step",
            total,
            rate: Some("updates/s"),
            every_n,
            template: "{pos}",
        }
    }

    #[test]
    fn plain_lines_come_every_n_units_and_at_the_end() {
        let p = Progress::capture(spec(Some(1000), 250), 0, Duration::from_secs(3600));
        p.set_message("eval 12.5");
        for pos in (100..=800).step_by(100) {
            p.set_position(pos);
        }
        p.event("snapshot 500");
        p.log("checkpoint 500");
        p.finish();
        let lines = p.captured();
        let heads: Vec<&str> = lines
            .iter()
            .map(|l| l.split(" elapsed").next().unwrap())
            .collect();
        assert_eq!(lines.len(), 5, "{lines:?}");
        assert_eq!(heads[2], "snapshot 500");
        assert_eq!(heads[3], "checkpoint 500");
        assert!(heads[1].starts_with("train-policy step 600/1000 (60.0%) "));
        assert!(heads[0].starts_with("train-policy step 300/1000 (30.0%) "));
        assert!(heads[0].ends_with(" updates/s"), "{}", heads[0]);
        assert!(lines[0].contains(" eta ") && lines[0].ends_with(" eval 12.5"));
        assert!(lines[4].starts_with("train-policy step 800/1000 (80.0%)"));
    }

    #[test]
    fn a_line_comes_on_time_without_progress_counts_and_finish_does_not_repeat() {
        let p = Progress::capture(spec(None, 0), 3, Duration::ZERO);
        p.set_position(4);
        p.finish();
        let lines = p.captured();
        assert_eq!(lines.len(), 1, "{lines:?}");
        assert!(lines[0].starts_with("train-policy step 4 "), "{}", lines[0]);
        assert!(!lines[0].contains("eta"));
    }

    #[test]
    fn durations_read_like_a_clock() {
        assert_eq!(fmt_duration(0.4), "0s");
        assert_eq!(fmt_duration(42.0), "42s");
        assert_eq!(fmt_duration(725.0), "12m05s");
        assert_eq!(fmt_duration(5700.0), "1h35m");
        assert_eq!(fmt_duration(3.0 * 86400.0 + 4.0 * 3600.0), "3d04h");
        assert_eq!(fmt_duration(f64::NAN), "0s");
        assert_eq!(ProgressSpec::twentieths(500_000), 25_000);
        assert_eq!(ProgressSpec::twentieths(3), 1);
    }
}
