//! A global allocator that backs large buffers with transparent huge pages (Linux).
//!
//! A train step of the ensemble touches ≈ 26 MB (weights, gradients, Adam's moments, the
//! activations kept for the backward pass) in 4 KiB pages: ≈ 6 500 of them, three times what the
//! second-level TLB holds, so the matrix kernels stall on page walks, which a virtual machine
//! makes twice as deep. Allocations of [`THRESHOLD`] or more therefore get mappings of their own
//! in whole, aligned 2 MiB pages marked `MADV_HUGEPAGE`, which Debian's default
//! `transparent_hugepage=madvise` honours, each starting a different cache colour into its
//! mapping; a few freed ones are kept for reuse. Smaller ones, and every allocation off Linux, go
//! to the system allocator unchanged. Where the kernel has huge pages off, the advice is ignored
//! and only the rounding remains.
//!
//! The binary installs it (`#[global_allocator]` in `main.rs`); a library user may do the same.
use std::alloc::{GlobalAlloc, Layout, System};

/// Allocations from this size up get huge pages (smaller ones would waste most of a page).
pub(crate) const THRESHOLD: usize = 1 << 20;
const HUGE_PAGE: usize = 2 << 20;

/// The allocator: [`System`] for small blocks, huge-page mappings for large ones.
pub struct HugePages;

/// Large blocks start this far apart in cache colours: block i at (i · 11 mod 32) · [`COLOUR`]
/// past its 2 MiB boundary. Blocks that all started on the boundary would share their low 21
/// address bits, so that element j of every array lands in the same L1 and L2 sets and a load
/// of one array waits on a store to another at the same 4 KiB offset (Adam's four arrays, a
/// kernel's operands).
const COLOUR: usize = 4096 + 64;
const COLOURS: usize = 32;

/// Freed large blocks kept for reuse, at most this many bytes (glibc keeps up to 64 MiB of freed
/// heap likewise): a pass that allocates and frees the same large buffers (an inference call's
/// outputs) would otherwise fault in and zero fresh pages every time.
const KEEP_BYTES: usize = 64 << 20;
const KEEP_BLOCKS: usize = 8;

/// The bytes mapped for a large `layout`: room for the colour offset, rounded to whole huge
/// pages. `None` for small layouts, for alignments the colour offsets (multiples of 64) would
/// not keep, and off Linux.
fn block_size(layout: Layout) -> Option<usize> {
    if !cfg!(target_os = "linux") || layout.size() < THRESHOLD || layout.align() > 64 {
        return None;
    }
    layout
        .size()
        .checked_add(COLOURS * COLOUR)?
        .checked_next_multiple_of(HUGE_PAGE)
}

/// Freed blocks (address, bytes), oldest first.
struct Kept {
    blocks: [(usize, usize); KEEP_BLOCKS],
    len: usize,
    bytes: usize,
}

static KEPT: std::sync::Mutex<Kept> = std::sync::Mutex::new(Kept {
    blocks: [(0, 0); KEEP_BLOCKS],
    len: 0,
    bytes: 0,
});

static NEXT_COLOUR: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);

#[cfg(target_os = "linux")]
#[allow(unsafe_code)]
mod os {
    use std::ffi::c_void;
    unsafe extern "C" {
        fn mmap(
            addr: *mut c_void,
            len: usize,
            prot: i32,
            flags: i32,
            fd: i32,
            off: i64,
        ) -> *mut c_void;
        fn munmap(addr: *mut c_void, len: usize) -> i32;
        fn madvise(addr: *mut c_void, len: usize, advice: i32) -> i32;
    }
    const PROT_READ_WRITE: i32 = 1 | 2;
    const MAP_PRIVATE_ANONYMOUS: i32 = 0x02 | 0x20;
    const MADV_HUGEPAGE: i32 = 14;

    /// `len` fresh zeroed bytes starting on an `align` boundary (a power of two, a multiple of
    /// the page size), advised onto huge pages; null when the system has no memory.
    pub fn map_aligned(len: usize, align: usize) -> *mut u8 {
        let Some(span) = len.checked_add(align) else {
            return std::ptr::null_mut();
        };
        // SAFETY: an anonymous private mapping at an address of the kernel's choosing; the
        // head and tail trimmed off lie inside it; advice changes only how pages are backed
        // (a failure, huge pages unsupported, is harmless).
        unsafe {
            let p = mmap(
                std::ptr::null_mut(),
                span,
                PROT_READ_WRITE,
                MAP_PRIVATE_ANONYMOUS,
                -1,
                0,
            );
            if p as isize == -1 {
                return std::ptr::null_mut();
            }
            let start = p as usize;
            let base = start.next_multiple_of(align);
            if base > start {
                munmap(p, base - start);
            }
            let tail = start + span - (base + len);
            if tail > 0 {
                munmap((base + len) as *mut c_void, tail);
            }
            madvise(base as *mut c_void, len, MADV_HUGEPAGE);
            base as *mut u8
        }
    }

    /// Returns a block of [`map_aligned`].
    pub fn unmap(p: *mut u8, len: usize) {
        // SAFETY: [p, p + len) is a whole mapping made by map_aligned and no longer used.
        unsafe {
            munmap(p.cast(), len);
        }
    }
}

#[cfg(not(target_os = "linux"))]
mod os {
    // Never called: block_size is None off Linux.
    pub fn map_aligned(_: usize, _: usize) -> *mut u8 {
        std::ptr::null_mut()
    }
    pub fn unmap(_: *mut u8, _: usize) {}
}

impl HugePages {
    /// A large block of `len` mapped bytes, and whether it is fresh (hence zero); the caller's
    /// pointer is a colour into it.
    #[allow(unsafe_code)]
    fn alloc_large(len: usize) -> (*mut u8, bool) {
        let reused = KEPT.lock().ok().and_then(|mut k| {
            let i = k.blocks[..k.len].iter().rposition(|&(_, l)| l == len)?;
            let (p, _) = k.blocks[i];
            let n = k.len;
            k.blocks.copy_within(i + 1..n, i);
            k.len -= 1;
            k.bytes -= len;
            Some(p as *mut u8)
        });
        let (base, fresh) = match reused {
            Some(p) => (p, false),
            None => (os::map_aligned(len, HUGE_PAGE), true),
        };
        if base.is_null() {
            return (base, fresh);
        }
        let i = NEXT_COLOUR.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        // SAFETY: the offset is below COLOURS · COLOUR, which the block has room for.
        (unsafe { base.add(i * 11 % COLOURS * COLOUR) }, fresh)
    }

    /// Keeps a freed large block for reuse, or returns it (and the oldest kept ones) to the
    /// system when the keep is full.
    fn free_large(ptr: *mut u8, len: usize) {
        // The colour is under 2 MiB and the block starts on a 2 MiB boundary.
        let base = ptr as usize - ptr as usize % HUGE_PAGE;
        let mut unmap = [(0usize, 0usize); KEEP_BLOCKS + 1];
        let mut n_unmap = 0;
        match KEPT.lock() {
            Ok(mut k) if len <= KEEP_BYTES => {
                while k.len == KEEP_BLOCKS || k.bytes + len > KEEP_BYTES {
                    let oldest = k.blocks[0];
                    let n = k.len;
                    k.blocks.copy_within(1..n, 0);
                    k.len -= 1;
                    k.bytes -= oldest.1;
                    unmap[n_unmap] = oldest;
                    n_unmap += 1;
                }
                let n = k.len;
                k.blocks[n] = (base, len);
                k.len += 1;
                k.bytes += len;
            }
            _ => {
                unmap[0] = (base, len);
                n_unmap = 1;
            }
        }
        for &(p, l) in &unmap[..n_unmap] {
            os::unmap(p as *mut u8, l);
        }
    }
}

// SAFETY: small blocks are the system allocator's, passed through unchanged. A large block is a
// mapping of `block_size(layout)` bytes (a pure function of the caller's layout, so that
// `dealloc` knows it), with room for the caller's size past its colour offset; it is used by
// one caller at a time, kept or unmapped once freed.
#[allow(unsafe_code)]
unsafe impl GlobalAlloc for HugePages {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        match block_size(layout) {
            Some(len) => Self::alloc_large(len).0,
            // SAFETY: the caller's non-zero layout.
            None => unsafe { System.alloc(layout) },
        }
    }

    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        match block_size(layout) {
            Some(len) => {
                let (p, fresh) = Self::alloc_large(len);
                if !p.is_null() && !fresh {
                    // SAFETY: the block has `layout.size()` bytes from `p`.
                    unsafe { std::ptr::write_bytes(p, 0, layout.size()) };
                }
                p
            }
            // SAFETY: as in `alloc`; calloc keeps fresh pages untouched.
            None => unsafe { System.alloc_zeroed(layout) },
        }
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        match block_size(layout) {
            Some(len) => Self::free_large(ptr, len),
            // SAFETY: `ptr` came from `System` with this `layout`.
            None => unsafe { System.dealloc(ptr, layout) },
        }
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        // SAFETY: the caller guarantees `new_size` is non-zero and, rounded to the alignment,
        // does not overflow; `ptr` is a live block of `layout`.
        unsafe {
            let new = Layout::from_size_align_unchecked(new_size, layout.align());
            match (block_size(layout), block_size(new)) {
                (None, None) => System.realloc(ptr, layout, new_size),
                // The same block (it has room for any colour).
                (Some(old), Some(grown)) if old == grown => ptr,
                _ => {
                    let p = self.alloc(new);
                    if !p.is_null() {
                        std::ptr::copy_nonoverlapping(ptr, p, layout.size().min(new_size));
                        self.dealloc(ptr, layout);
                    }
                    p
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn blocks_keep_their_contents_across_every_size_class() {
        let a = HugePages;
        // Small, large, and growth across the threshold and within one rounded block.
        let sizes = [
            64,
            THRESHOLD - 8,
            THRESHOLD,
            THRESHOLD + 4096,
            3 * HUGE_PAGE + 12,
        ];
        for (&s, align) in sizes.iter().flat_map(|s| [8, 64, 4096].map(|a| (s, a))) {
            let l = Layout::from_size_align(s, align).unwrap();
            #[allow(unsafe_code)]
            // SAFETY: non-zero layouts; every pointer is used within its block and freed once.
            unsafe {
                let p = a.alloc_zeroed(l);
                assert!(!p.is_null());
                assert_eq!(p as usize % align, 0, "a {s}-byte block aligned to {align}");
                assert!((0..s).step_by(4093).all(|i| *p.add(i) == 0));
                for i in (0..s).step_by(997) {
                    *p.add(i) = (i % 251) as u8;
                }
                let grown = s * 2 + 1;
                let q = a.realloc(p, l, grown);
                assert!(!q.is_null());
                assert_eq!(
                    q as usize % align,
                    0,
                    "grown to {grown} bytes, aligned to {align}"
                );
                for i in (0..s).step_by(997) {
                    assert_eq!(*q.add(i), (i % 251) as u8, "byte {i} of a {s}-byte block");
                }
                a.dealloc(q, Layout::from_size_align(grown, align).unwrap());
            }
        }
    }

    #[test]
    fn a_reused_large_block_comes_back_zeroed() {
        let a = HugePages;
        let l = Layout::from_size_align(3 * THRESHOLD, 64).unwrap();
        #[allow(unsafe_code)]
        // SAFETY: non-zero layouts, each block freed once.
        unsafe {
            let p = a.alloc(l);
            std::ptr::write_bytes(p, 0xff, l.size());
            a.dealloc(p, l);
            let q = a.alloc_zeroed(l);
            assert!((0..l.size()).step_by(511).all(|i| *q.add(i) == 0));
            assert_eq!(*q.add(l.size() - 1), 0);
            a.dealloc(q, l);
        }
    }
}
