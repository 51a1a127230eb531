//! Work split across threads without changing a single bit of the result: callers hand over
//! independent jobs (an ensemble member's layers, a block of parameters), each computed exactly
//! as one thread would compute it, so the thread count only changes the wall time.
use std::sync::Mutex;

/// Runs every job, the calling thread taking part, and returns when all are done. Jobs go to
/// the process's worker pool ([`units`]), so a call costs a wake-up, not a thread start; one
/// job (or none) runs inline.
pub fn run<J: Send>(jobs: Vec<J>, f: impl Fn(J) + Sync) {
    let n = jobs.len();
    run_on(jobs, n, f)
}

/// [`run`] on at most `threads` threads, however many jobs there are.
pub(crate) fn run_on<J: Send>(jobs: Vec<J>, threads: usize, f: impl Fn(J) + Sync) {
    if jobs.len() <= 1 || threads <= 1 {
        jobs.into_iter().for_each(f);
        return;
    }
    let n = jobs.len();
    let slots: Vec<Mutex<Option<J>>> = jobs.into_iter().map(|j| Mutex::new(Some(j))).collect();
    units(n, threads, &|u| {
        let job = slots[u]
            .lock()
            .expect("job slot")
            .take()
            .expect("each job runs once");
        f(job)
    });
}

/// Runs `f(0..n)` over at most `threads` threads (this one and pool workers) and returns when
/// every unit is done. Which thread runs a unit is left to chance, so `f` must compute each
/// unit the same way wherever it runs; then the result does not depend on `threads`.
pub(crate) fn units(n: usize, threads: usize, f: &(dyn Fn(usize) + Sync)) {
    let helpers = threads.min(n).saturating_sub(1);
    if helpers == 0 {
        (0..n).for_each(f);
        return;
    }
    let pool = pool::get(helpers);
    // A second caller at the same time (another training in this process) runs alone rather
    // than wait: it gets the same numbers either way.
    match pool.try_lock() {
        Ok(pool) => pool.run(n, helpers, f),
        // A call that panicked left the lock poisoned but the pool sound (`Pool::run` waits
        // for every worker and clears the job before it unwinds).
        Err(std::sync::TryLockError::Poisoned(p)) => p.into_inner().run(n, helpers, f),
        Err(std::sync::TryLockError::WouldBlock) => (0..n).for_each(f),
    }
}

/// Worker threads that live as long as the process and wait between calls: spinning for a
/// few milliseconds (the phases of a training step follow each other within microseconds, and
/// a parked worker takes tens of microseconds to wake), then parked.
mod pool {
    use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
    use std::sync::{Arc, Condvar, Mutex, OnceLock};

    /// The job of the current call, its lifetime erased: `Pool::run` does not return before
    /// every worker has finished with it.
    #[derive(Clone, Copy)]
    struct JobRef(*const (dyn Fn(usize) + Sync));
    // SAFETY: the pointee is Sync and outlives every use (see Pool::run).
    #[allow(unsafe_code)]
    unsafe impl Send for JobRef {}

    struct Shared {
        /// Bumped once per call; a worker joins a call when it sees a new value.
        epoch: AtomicU64,
        job: Mutex<Option<(JobRef, usize)>>,
        /// How many workers may join the current call, and how many are still in it.
        seats: AtomicUsize,
        busy: AtomicUsize,
        next: AtomicUsize,
        panicked: AtomicBool,
        park: Mutex<()>,
        wake: Condvar,
    }

    pub struct Pool {
        shared: Arc<Shared>,
        workers: usize,
    }

    static POOL: OnceLock<Mutex<Pool>> = OnceLock::new();

    /// The process's pool, grown to at least `helpers` workers.
    pub fn get(helpers: usize) -> &'static Mutex<Pool> {
        let pool = POOL.get_or_init(|| {
            Mutex::new(Pool {
                shared: Arc::new(Shared {
                    epoch: AtomicU64::new(0),
                    job: Mutex::new(None),
                    seats: AtomicUsize::new(0),
                    busy: AtomicUsize::new(0),
                    next: AtomicUsize::new(0),
                    panicked: AtomicBool::new(false),
                    park: Mutex::new(()),
                    wake: Condvar::new(),
                }),
                workers: 0,
            })
        });
        if let Ok(mut p) = pool.lock() {
            while p.workers < helpers {
                let shared = p.shared.clone();
                std::thread::Builder::new()
                    .name(format!("mopo-rex-worker-{}", p.workers))
                    .spawn(move || worker(&shared))
                    .expect("could not start a worker thread");
                p.workers += 1;
            }
        }
        pool
    }

    /// Takes units until none is left.
    fn drain(s: &Shared, job: JobRef, n: usize) {
        loop {
            let u = s.next.fetch_add(1, Ordering::Relaxed);
            if u >= n {
                break;
            }
            // SAFETY: the call that published `job` is still waiting for this worker.
            #[allow(unsafe_code)]
            let f = unsafe { &*job.0 };
            f(u);
        }
    }

    fn worker(s: &Shared) {
        let mut seen = 0u64;
        loop {
            let mut spins = 0u32;
            while s.epoch.load(Ordering::Acquire) == seen {
                spins += 1;
                if spins < 50_000 {
                    std::hint::spin_loop();
                } else {
                    let g = s.park.lock().expect("pool lock");
                    if s.epoch.load(Ordering::Acquire) == seen {
                        drop(s.wake.wait_timeout(g, std::time::Duration::from_millis(50)));
                    }
                }
            }
            seen = s.epoch.load(Ordering::Acquire);
            // Take a seat in this call, or sit it out when enough workers joined.
            if s.seats
                .fetch_update(Ordering::AcqRel, Ordering::Acquire, |x| x.checked_sub(1))
                .is_err()
            {
                continue;
            }
            let job = *s.job.lock().expect("pool lock");
            if let Some((job, n)) = job {
                let r = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| drain(s, job, n)));
                if r.is_err() {
                    s.panicked.store(true, Ordering::Release);
                }
            }
            s.busy.fetch_sub(1, Ordering::AcqRel);
        }
    }

    impl Pool {
        /// `f(0..n)` on this thread and up to `helpers` workers.
        pub fn run(&self, n: usize, helpers: usize, f: &(dyn Fn(usize) + Sync)) {
            let s = &*self.shared;
            let helpers = helpers.min(self.workers);
            // SAFETY (lifetime erasure): every worker that takes a seat decrements `busy`
            // only after its last use of the job, and this function waits for busy = 0, and
            // clears the job, before it returns.
            #[allow(unsafe_code)]
            let job = JobRef(unsafe {
                std::mem::transmute::<
                    *const (dyn Fn(usize) + Sync + '_),
                    *const (dyn Fn(usize) + Sync),
                >(f)
            });
            *s.job.lock().expect("pool lock") = Some((job, n));
            s.next.store(0, Ordering::Relaxed);
            s.panicked.store(false, Ordering::Relaxed);
            s.busy.store(helpers, Ordering::Release);
            s.seats.store(helpers, Ordering::Release);
            {
                let _g = s.park.lock().expect("pool lock");
                s.epoch.fetch_add(1, Ordering::AcqRel);
                s.wake.notify_all();
            }
            let mine = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| drain(s, job, n)));
            // Workers that never took their seat (still parked) give it back here: close the
            // seats, and count the unused ones as done.
            let unused = s.seats.swap(0, Ordering::AcqRel);
            s.busy.fetch_sub(unused, Ordering::AcqRel);
            while s.busy.load(Ordering::Acquire) != 0 {
                std::hint::spin_loop();
            }
            *s.job.lock().expect("pool lock") = None;
            if let Err(p) = mine {
                std::panic::resume_unwind(p);
            }
            assert!(
                !s.panicked.load(Ordering::Acquire),
                "a worker thread panicked"
            );
        }
    }
}

/// Below this much work per call a second thread costs more than it saves: one core gets
/// through it in little more time than a worker takes to wake and join.
pub(crate) const MIN_FLOPS: usize = 4 << 20;

/// Element-wise work over `len` items in at most `threads` contiguous blocks (one block when
/// `len < 2·min_len`): the ranges, in order.
pub fn blocks(len: usize, threads: usize, min_len: usize) -> Vec<std::ops::Range<usize>> {
    let threads = threads.max(1);
    if threads == 1 || len < 2 * min_len {
        return std::iter::once(0..len).collect();
    }
    let per = len.div_ceil(threads).next_multiple_of(64);
    (0..len)
        .step_by(per)
        .map(|s| s..(s + per).min(len))
        .collect()
}

#[cfg(test)]
mod tests {
    #[test]
    fn groups_and_blocks_cover_everything() {
        let b = super::blocks(1000, 3, 10);
        assert_eq!(b.first().unwrap().start, 0);
        assert_eq!(b.last().unwrap().end, 1000);
        assert!(b.windows(2).all(|w| w[0].end == w[1].start));
        assert_eq!(super::blocks(10, 2, 10), vec![0..10]);
        let sum = std::sync::atomic::AtomicUsize::new(0);
        super::run((1..=4).collect(), |j: usize| {
            sum.fetch_add(j, std::sync::atomic::Ordering::SeqCst);
        });
        assert_eq!(sum.into_inner(), 10);
    }
}
