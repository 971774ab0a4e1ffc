//! Result buffers kept between batch calls.
//!
//! Why: a batch call allocates its result columns afresh (about 13 MB for 10^5 instances at n = 2).
//! glibc serves them from the top of the heap and trims the heap again when they are freed, so
//! every call faults its whole output in anew, page by page, each fault zeroing a page. On this
//! project's machines (VMs, 2 cores) allocating and writing the result columns of 10^5 n = 2
//! instances took 3.1 ms that way and 1.2 ms with the memory kept: more than the solve itself.
//! Freed result buffers of at least `MIN_BYTES` are kept here, up to a byte budget, and handed to
//! the next call that needs one of about their size.
//!
//! The budget is `GEARCAP_POOL_MB` megabytes (read once; default 128; 0 turns the pool off).
//! Only freed buffers count against it, and the oldest go first when it is exceeded. `take`
//! refills a buffer before it hands it out; `take_unfilled` does not, for a caller that overwrites
//! every element anyway (the optimizer clears each chunk of its columns just before it writes
//! them, while that chunk is in cache: a separate fill pass over the whole batch first cost 12 %
//! of an n = 2 diagonal batch). The A.C. kernels take theirs the same way: until session 34 they
//! allocated afresh while their freed results went into the pool, so each call faulted its
//! output in anew (n = 2, 10^6 matrices: 7.0-8.1 ms per call on 2 threads, now 3.7-4.3).
//! Either way no result of an earlier call can leak into a later one.

use std::sync::{Mutex, OnceLock};

use rayon::prelude::*;

/// Element types whose buffers are interchangeable: eight bytes, alignment eight, every bit
/// pattern a valid value.
///
/// # Safety
/// Implement only for types that satisfy exactly that.
pub unsafe trait Word: Copy + Default + Send + Sync + 'static {}
// SAFETY: plain 8-byte numbers, any bits valid.
unsafe impl Word for f64 {}
unsafe impl Word for i64 {}
unsafe impl Word for u64 {}

/// Smaller buffers are left to the allocator, whose free lists serve them well.
pub const MIN_BYTES: usize = 1 << 18;
/// A kept buffer is handed out for a request of at least this fraction of its size.
const MIN_FILL: usize = 2;

struct Kept {
    bufs: Vec<Vec<u64>>,
    bytes: usize,
}

static KEPT: Mutex<Kept> = Mutex::new(Kept {
    bufs: Vec::new(),
    bytes: 0,
});

fn budget() -> usize {
    static B: OnceLock<usize> = OnceLock::new();
    *B.get_or_init(|| {
        std::env::var("GEARCAP_POOL_MB")
            .ok()
            .and_then(|s| s.trim().parse::<usize>().ok())
            .unwrap_or(128)
            .saturating_mul(1 << 20)
    })
}

fn cast<A: Word, B: Word>(v: Vec<A>) -> Vec<B> {
    let mut v = std::mem::ManuallyDrop::new(v);
    // SAFETY: A and B have the same size and alignment (`Word`), so the allocation's layout is
    // the same, and every bit pattern of the initialised elements is a valid B.
    unsafe { Vec::from_raw_parts(v.as_mut_ptr() as *mut B, v.len(), v.capacity()) }
}

fn lock() -> std::sync::MutexGuard<'static, Kept> {
    // a panic while holding the lock leaves the list consistent (pushes and removes only)
    KEPT.lock().unwrap_or_else(|p| p.into_inner())
}

/// Fills `v` with `x`, in parallel for large buffers (the pages are resident: memory speed).
fn fill<T: Word>(v: &mut [T], x: T) {
    if v.len() * 8 >= 4 * MIN_BYTES {
        v.par_chunks_mut(1 << 15).for_each(|c| c.fill(x));
    } else {
        v.fill(x);
    }
}

/// A buffer of `len` elements, every one `x`: a kept one if one fits, else a new one.
pub fn take<T: Word>(len: usize, x: T) -> Vec<T> {
    match take_kept::<T>(len) {
        Some(mut v) => {
            fill(&mut v, x);
            v
        }
        None => vec![x; len],
    }
}

/// A buffer of `len` elements whose contents are unspecified (an earlier call's data, or the
/// default): only for a caller that writes every element before anything reads it.
pub fn take_unfilled<T: Word>(len: usize) -> Vec<T> {
    take_kept(len).unwrap_or_else(|| vec![T::default(); len])
}

/// The smallest kept buffer that holds `len` without wasting most of itself, cut (or padded with
/// the default) to length `len`.
fn take_kept<T: Word>(len: usize) -> Option<Vec<T>> {
    if len * 8 < MIN_BYTES {
        return None;
    }
    let b = {
        let mut k = lock();
        let best = k
            .bufs
            .iter()
            .enumerate()
            .filter(|(_, b)| b.capacity() >= len && b.capacity() <= MIN_FILL * len)
            .min_by_key(|(_, b)| b.capacity())
            .map(|(i, _)| i)?;
        let b = k.bufs.remove(best);
        k.bytes -= b.capacity() * 8;
        b
    };
    let mut v: Vec<T> = cast(b);
    v.truncate(len);
    v.resize(len, T::default());
    Some(v)
}

/// Gives a buffer back for a later `take` (dropped if small, or too large for the budget).
pub fn give<T: Word>(v: Vec<T>) {
    let bytes = v.capacity() * 8;
    let budget = budget();
    if bytes < MIN_BYTES || bytes > budget {
        return;
    }
    let mut k = lock();
    k.bytes += bytes;
    k.bufs.push(cast(v));
    while k.bytes > budget {
        let old = k.bufs.remove(0);
        k.bytes -= old.capacity() * 8;
    }
}

/// Bytes kept now (for tests and diagnostics).
pub fn kept_bytes() -> usize {
    lock().bytes
}

#[cfg(test)]
mod tests {
    use super::*;

    // the pool is process-wide: one test exercises it, so that tests running in parallel cannot
    // take each other's buffers
    #[test]
    fn buffers_are_reused_refilled_and_bounded() {
        let len = MIN_BYTES / 8 * 3;
        let mut a = take(len, 0.0f64);
        assert!(a.iter().all(|&x| x == 0.0));
        a.iter_mut()
            .enumerate()
            .for_each(|(i, x)| *x = i as f64 + 0.5);
        let ptr = a.as_ptr() as usize;
        let before = kept_bytes();
        give(a);
        assert_eq!(kept_bytes(), before + len * 8);
        // the same memory comes back, refilled: nothing of the earlier contents remains, even
        // under another element type and a smaller length
        let b: Vec<i64> = take(len - 5, -1);
        assert_eq!(b.as_ptr() as usize, ptr);
        assert_eq!(b.len(), len - 5);
        assert!(b.iter().all(|&x| x == -1));
        assert_eq!(kept_bytes(), before);
        // a much smaller request does not get it
        give(b);
        let c = take(MIN_BYTES / 8, 1.0f64);
        assert_ne!(c.as_ptr() as usize, ptr);
        assert!(c.iter().all(|&x| x == 1.0));
        // a larger one than any kept buffer gets a new one, fully filled
        let d = take(len * 4, 2.0f64);
        assert_eq!(d.len(), len * 4);
        assert!(d.iter().all(|&x| x == 2.0));
        // take_unfilled hands out kept memory as it is, at the length asked for
        let e = take(len, 3.0f64);
        let ptr_e = e.as_ptr() as usize;
        give(e);
        let f: Vec<f64> = take_unfilled(len - 1);
        assert_eq!(f.as_ptr() as usize, ptr_e);
        assert_eq!(f.len(), len - 1);
        let g: Vec<i64> = take_unfilled(len * 8);
        assert_eq!(g.len(), len * 8);
        // small buffers are not kept
        let k = kept_bytes();
        give(vec![0.0f64; 16]);
        assert_eq!(kept_bytes(), k);
        // the budget bounds what is kept
        for _ in 0..(budget() / (len * 8) + 3) {
            give(vec![0.0f64; len]);
        }
        assert!(kept_bytes() <= budget());
    }
}
