//! The natural logarithm by fdlibm's algorithm, in a form that vectorises: one function for a
//! scalar and for eight SIMD lanes that gives the same bits in both. Why: the optimizer's
//! objective takes a logarithm at every evaluation, and the lane kernels (the matching kernel's
//! `log_ac`, the lockstep solver's F) take eight at a time; eight libm calls were 7 % of an n = 2
//! matching batch and 10 % of an n = 3 lockstep batch. The lockstep lanes must compute what the
//! scalar path computes bit for bit, so the scalar objective uses the same function.
//!
//! The algorithm of fdlibm's `__ieee754_log` (the reduction x = 2^k (1 + f), sqrt(2)/2 <= 1 + f <
//! sqrt(2), s = f / (2 + f), and its degree-14 polynomial in s), with its branches turned into
//! selects. Plain multiplications and additions in a fixed order (Rust never contracts them into
//! FMA), so every instruction set gives the same bits. fdlibm documents an error below 1 ulp; the
//! test below holds it to 1 ulp of `f64::ln` over the whole normal range.

// fdlibm's constants by their bit patterns (as e_log.c gives them in its comments)
const LN2_HI: f64 = f64::from_bits(0x3fe6_2e42_fee0_0000);
const LN2_LO: f64 = f64::from_bits(0x3dea_39ef_3579_3c76);
const LG1: f64 = f64::from_bits(0x3fe5_5555_5555_5593);
const LG2: f64 = f64::from_bits(0x3fd9_9999_9997_fa04);
const LG3: f64 = f64::from_bits(0x3fd2_4924_9422_9359);
const LG4: f64 = f64::from_bits(0x3fcc_71c5_1d8e_78af);
const LG5: f64 = f64::from_bits(0x3fc7_4664_96cb_03de);
const LG6: f64 = f64::from_bits(0x3fc3_9a09_d078_c69f);
const LG7: f64 = f64::from_bits(0x3fc2_f112_df3e_5244);

/// ln x for a positive normal finite x (what the callers' range checks guarantee); any other
/// input gives an unspecified finite or NaN value, without a panic.
#[inline(always)]
pub fn ln_normal(x: f64) -> f64 {
    let bits = x.to_bits();
    let hx = (bits >> 32) as i64;
    let mut k = (hx >> 20) - 1023;
    let hm = hx & 0x000f_ffff;
    // i = 0x100000 where the mantissa is at least sqrt(2): then x is halved into range
    let i = (hm + 0x95f64) & 0x10_0000;
    let m = f64::from_bits((((hm | (i ^ 0x3ff0_0000)) as u64) << 32) | (bits & 0xffff_ffff));
    k += i >> 20;
    let f = m - 1.0;
    let s = f / (2.0 + f);
    let dk = k as f64;
    let z = s * s;
    let w = z * z;
    let t1 = w * (LG2 + w * (LG4 + w * LG6));
    let t2 = z * (LG1 + w * (LG3 + w * (LG5 + w * LG7)));
    let r = t2 + t1;
    // fdlibm's two forms (k = 0 is the same formula with dk = 0, exactly)
    let big = ((hm - 0x6147a) | (0x6b851 - hm)) > 0;
    let hfsq = 0.5 * f * f;
    let a = dk * LN2_HI - ((hfsq - (s * (hfsq + r) + dk * LN2_LO)) - f);
    let b = dk * LN2_HI - ((s * (f - r) - dk * LN2_LO) - f);
    if big {
        a
    } else {
        b
    }
}

/// ln x: `ln_normal` for positive normal finite x, libm otherwise (zero, subnormals, infinities,
/// NaN and negative numbers keep libm's answers).
#[inline(always)]
pub fn ln(x: f64) -> f64 {
    if x.is_normal() && x > 0.0 {
        ln_normal(x)
    } else {
        x.ln()
    }
}

/// `ln_normal` of each lane (the loop vectorises).
#[inline(always)]
pub fn ln_lanes<const L: usize>(x: &[f64; L]) -> [f64; L] {
    let mut out = [0.0; L];
    for q in 0..L {
        out[q] = ln_normal(x[q]);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ulps(a: f64, b: f64) -> u64 {
        if a == b {
            return 0;
        }
        // the two are within a binade of each other here; the distance in representable values
        let (ia, ib) = (a.to_bits() as i64, b.to_bits() as i64);
        if (ia < 0) != (ib < 0) {
            return ((ia & i64::MAX) + (ib & i64::MAX)) as u64;
        }
        (ia - ib).unsigned_abs()
    }

    #[test]
    fn within_one_ulp_of_libm_over_the_normal_range() {
        let mut lcg = crate::test_rng::Lcg(12345);
        let mut worst = 0;
        for round in 0..40_000 {
            let mut v = [0.0; 8];
            for x in v.iter_mut() {
                let u = lcg.unit();
                *x = if round % 4 == 0 {
                    // near 1, where the result is small and relative accuracy is hardest
                    1.0 + (u - 0.5) * 1e-3
                } else {
                    // anywhere in the kernels' range, uniform in the exponent
                    (u * 1289.0 - 644.5).exp()
                };
            }
            // exact special points
            if round == 0 {
                v.copy_from_slice(&[
                    1.0,
                    2.0,
                    0.5,
                    std::f64::consts::SQRT_2,
                    1e-280,
                    1e280,
                    3.0,
                    0.1,
                ]);
            }
            // f below 2^-20, where fdlibm takes a shortcut that this version does not
            if round == 1 {
                v.copy_from_slice(&[
                    1.0 + 1e-9,
                    1.0 - 1e-12,
                    1.0 + f64::EPSILON,
                    1.0 - f64::EPSILON / 2.0,
                    2.0 * (1.0 + 1e-7),
                    0.5 * (1.0 - 3e-8),
                    1.0 + 2f64.powi(-21),
                    1.0 - 2f64.powi(-22),
                ]);
            }
            let got = ln_lanes(&v);
            for q in 0..8 {
                assert_eq!(got[q].to_bits(), ln(v[q]).to_bits(), "lanes and scalar");
                let d = ulps(got[q], v[q].ln());
                worst = worst.max(d);
                assert!(d <= 1, "ln({:e}): {} vs libm {}", v[q], got[q], v[q].ln());
            }
        }
        assert!(worst <= 1);
        assert_eq!(ln_lanes(&[1.0; 8])[0], 0.0);
        // outside the normal range: libm's answers
        for x in [
            0.0,
            -1.0,
            f64::INFINITY,
            f64::NAN,
            1e-310,
            f64::MIN_POSITIVE / 4.0,
        ] {
            assert_eq!(ln(x).to_bits(), x.ln().to_bits());
        }
    }
}
