//! Work split across threads without changing a single bit of the result: callers hand over
//! independent jobs (an ensemble member's layers, a block of parameters), each computed exactly
//! as one thread would compute it, so the thread count only changes the wall time.

/// Runs every job, the first on the calling thread and the others on scoped threads, and
/// returns when all are done. One job (or none) runs inline with no thread started.
pub fn run<J: Send>(jobs: Vec<J>, f: impl Fn(J) + Sync) {
    let mut it = jobs.into_iter();
    let Some(first) = it.next() else { return };
    let rest: Vec<J> = it.collect();
    if rest.is_empty() {
        f(first);
        return;
    }
    let f = &f;
    std::thread::scope(|s| {
        for j in rest {
            s.spawn(move || f(j));
        }
        f(first);
    });
}

/// How many members each of at most `threads` workers takes (contiguous groups, the last one
/// possibly smaller); `members` when the work is too small to be worth a thread.
pub fn group_size(members: usize, threads: usize, flops: usize) -> usize {
    /// Below this much work per call a second thread costs more than it saves (starting one
    /// is ~20 µs; a 2-core AVX2 core does ~60 GFLOP/s).
    const MIN_FLOPS: usize = 4 << 20;
    let threads = threads.clamp(1, members.max(1));
    if threads == 1 || flops < MIN_FLOPS {
        members
    } else {
        members.div_ceil(threads)
    }
}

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
        assert_eq!(super::group_size(7, 2, usize::MAX), 4);
        assert_eq!(super::group_size(7, 1, usize::MAX), 7);
        assert_eq!(super::group_size(2, 8, usize::MAX), 1);
        assert_eq!(super::group_size(7, 2, 10), 7);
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
