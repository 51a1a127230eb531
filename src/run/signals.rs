//! SIGTERM (Slurm's preemption and time limit), SIGINT (Ctrl-C) and SIGUSR1 (Slurm's
//! `--signal` warning) ask a training run to stop: the trainer finishes its step (an epoch, or
//! the episode for train-demo), writes a checkpoint, records the run as interrupted and exits
//! with 128 + the signal's number. A second signal, more than two seconds after the first,
//! exits at once.
use std::sync::atomic::{AtomicBool, AtomicI32, AtomicU64, Ordering};

/// The first signal received, 0 before any.
static RECEIVED: AtomicI32 = AtomicI32::new(0);
/// When it came (monotonic milliseconds).
static RECEIVED_MS: AtomicU64 = AtomicU64::new(0);

/// A repeat within this long is the same request reaching the process twice (Slurm signals
/// every process of a step, and the pipeline forwards to its jobs): it does not force an exit.
const REPEAT_MS: u64 = 2000;

/// Monotonic milliseconds (clock_gettime is async-signal-safe).
#[allow(unsafe_code)]
fn now_ms() -> u64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: clock_gettime writes the struct it is given.
    unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    ts.tv_sec as u64 * 1000 + ts.tv_nsec as u64 / 1_000_000
}

// Signal handling is a C interface: the handler and its installation are the unsafe parts.
#[allow(unsafe_code)]
extern "C" fn on_signal(sig: libc::c_int) {
    let now = now_ms();
    if RECEIVED.swap(sig, Ordering::SeqCst) == 0 {
        RECEIVED_MS.store(now, Ordering::SeqCst);
    } else if now.saturating_sub(RECEIVED_MS.load(Ordering::SeqCst)) > REPEAT_MS {
        // SAFETY: `_exit` is async-signal-safe; nothing else runs here.
        unsafe { libc::_exit(128 + sig) }
    }
}

/// Installs the handlers (for the training commands; other commands keep the default of
/// dying on the signal).
#[allow(unsafe_code)]
pub(crate) fn install() {
    for sig in [libc::SIGTERM, libc::SIGINT, libc::SIGUSR1] {
        // SAFETY: a plain C handler that only touches an atomic (and `_exit`); the sigaction
        // struct is zeroed and then filled as sigaction(2) describes.
        unsafe {
            let mut sa: libc::sigaction = std::mem::zeroed();
            sa.sa_sigaction = on_signal as extern "C" fn(libc::c_int) as libc::sighandler_t;
            sa.sa_flags = libc::SA_RESTART;
            libc::sigemptyset(&mut sa.sa_mask);
            libc::sigaction(sig, &sa, std::ptr::null_mut());
        }
    }
}

/// Whether a run stopped short because of the signal (not one that finished while it was
/// pending).
static STOPPED: AtomicBool = AtomicBool::new(false);

/// Records that the command stopped because of the signal: it exits with 128 + the signal.
pub(crate) fn mark_stopped() {
    STOPPED.store(true, Ordering::SeqCst);
}

/// The signal the command stopped for, if it did.
pub(crate) fn stopped() -> Option<i32> {
    requested().filter(|_| STOPPED.load(Ordering::SeqCst))
}

/// The signal that asked the run to stop, if one did.
pub(crate) fn requested() -> Option<i32> {
    match RECEIVED.load(Ordering::SeqCst) {
        0 => None,
        s => Some(s),
    }
}

/// The conventional exit status after `sig` (143 for SIGTERM, 130 for SIGINT).
pub(crate) fn exit_code(sig: i32) -> u8 {
    (128 + sig).clamp(0, 255) as u8
}

/// "SIGTERM", "SIGINT", "SIGUSR1" or "signal N".
pub fn name(sig: i32) -> String {
    match sig {
        libc::SIGTERM => "SIGTERM".into(),
        libc::SIGINT => "SIGINT".into(),
        libc::SIGUSR1 => "SIGUSR1".into(),
        s => format!("signal {s}"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_and_exit_codes_follow_the_shell_convention() {
        assert_eq!(exit_code(libc::SIGTERM), 143);
        assert_eq!(exit_code(libc::SIGINT), 130);
        assert_eq!(name(libc::SIGUSR1), "SIGUSR1");
    }
}
