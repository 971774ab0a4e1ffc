//! Choose the matrix dimension type once per batch: fixed-size nalgebra matrices (stack, unrolled)
//! for n <= 8, the dynamic path above.

/// `dispatch_n!(n, f, args...)` calls `f(Const::<n>, args...)` for n in 1..=8 and `f(Dyn(n), args...)`
/// otherwise. `f` must be generic over `D: Size`.
#[macro_export]
macro_rules! dispatch_n {
    ($n:expr, $f:ident $(, $arg:expr)* $(,)?) => {{
        use nalgebra::{Const, Dyn};
        match $n {
            1 => $f(Const::<1>, $($arg),*),
            2 => $f(Const::<2>, $($arg),*),
            3 => $f(Const::<3>, $($arg),*),
            4 => $f(Const::<4>, $($arg),*),
            5 => $f(Const::<5>, $($arg),*),
            6 => $f(Const::<6>, $($arg),*),
            7 => $f(Const::<7>, $($arg),*),
            8 => $f(Const::<8>, $($arg),*),
            n => $f(Dyn(n), $($arg),*),
        }
    }};
}

/// Items per rayon task. Fixed (not derived from the thread count) so that work splitting, and
/// with it every result, is the same for any number of threads.
pub const CHUNK: usize = 1024;
