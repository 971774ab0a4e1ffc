//! The exact optimum of the n = 3 cyclic band, where it attains the bound, in closed form.
//!
//! A 3 x 3 pattern with two free entries in every row and every column is, after reordering rows
//! and columns, the cyclic band
//!
//! ```text
//! Y = [[y00, y01,   0],
//!      [  0, y11, y12],
//!      [y20,   0, y22]]
//! ```
//!
//! It has n (n + 1) / 2 = 6 free entries but no full triangle, so whether Y Y^T = C (the bound of
//! eq. 42) can be reached depends on C: on the benchmark's random mechanisms it can for 72 % of
//! them. Y Y^T = C reads, with d_a = C_aa,
//!
//! ```text
//! y00^2 + y01^2 = d0,   y11^2 + y12^2 = d1,   y20^2 + y22^2 = d2,
//! y01 y11 = C01,        y12 y22 = C12,        y20 y00 = C02.
//! ```
//!
//! With u = y01^2: y00^2 = d0 - u, y11^2 = C01^2 / u, y20^2 = C02^2 / (d0 - u), and
//! y12^2 y22^2 = C12^2 becomes (d1 - C01^2 / u) (d2 - C02^2 / (d0 - u)) = C12^2, which times
//! u (d0 - u) is the quadratic a2 u^2 + a1 u + a0 = 0 of `coefficients`. Every root with
//! C01^2 / d1 <= u <= d0 - C02^2 / d2 gives a solution (one per root up to column signs, which
//! fix y00, y01 and the larger of y12, y22 positive; y12 y22 has the sign of C12); there are at most two. Both attain the
//! bound, so either is a global optimum, and they are mirror images: the two transversal products
//! y00 y11 y22 and y01 y12 y20 swap (up to sign) from one to the other. The one kept has the
//! smaller largest |entry|, the less extreme gearing in the scaled variables; the set of entry
//! magnitudes, unlike "the first transversal", does not depend on how rows and columns were
//! labelled.
//!
//! Which C admit a solution: exactly those with det C~ > 0, where C~ is C with C12 (and C21)
//! negated. One way round is immediate: negating y22 turns Y into a band Y~ with Y~ Y~^T = C~, so
//! C~ is positive semidefinite. For the other, with a unit diagonal the quadratic's discriminant is
//! (p + q + r - 1)^2 - 4 p q r (p, q, r the squared off-diagonals), which with det C > 0 is
//! non-negative iff det C~ = 1 - p - q - r - 2 C01 C02 C12 >= 0; that the roots then lie in the
//! interval was checked numerically (and is tested). So the matrices Y Y^T of the band are the
//! convex cone {G > 0, G~ >= 0}, and the bound is attained iff C lies inside it.
//!
//! Outside the cone no Y reaches C. At a critical point of F with Y Y^T != C, the Jacobian of
//! Y -> Y Y^T on the band is singular (were it not, F's gradient in G = Y Y^T would vanish, and that
//! happens only at G = C). Its determinant vanishes iff y00 y11 y22 = y01 y12 y20 (in angles per row,
//! it is the difference of the squares of the two transversal products, whose sum is det Y != 0).
//! So every maximum outside the cone lies on that fold, where the two solutions meet; the Newton run
//! starts there, at the factor of the cone's point nearest to C (`nearest_fold_factor`).

/// The coefficients (a2, a1, a0) of the quadratic in u = y01^2 (module comment), and of its mirror
/// image in v = y00^2 = d0 - u (swap C01 with C02 and d1 with d2).
fn coefficients(c: &[[f64; 3]; 3]) -> [(f64, f64, f64); 2] {
    let (d0, d1, d2) = (c[0][0], c[1][1], c[2][2]);
    let p = c[0][1] * c[0][1];
    let q = c[0][2] * c[0][2];
    let r = c[1][2] * c[1][2];
    let a2 = r - d1 * d2;
    let common = d0 * d1 * d2 - r * d0;
    [
        (a2, common - d1 * q + d2 * p, p * (q - d0 * d2)),
        (a2, common - d2 * p + d1 * q, q * (p - d0 * d1)),
    ]
}

/// The two real roots of a2 x^2 + a1 x + a0, each without cancellation (t = -(a1 + sign(a1)
/// sqrt(disc)) / 2, roots t / a2 and a0 / t), larger first; `None` for complex roots.
fn roots((a2, a1, a0): (f64, f64, f64)) -> Option<[f64; 2]> {
    let disc = a1 * a1 - 4.0 * a2 * a0;
    if !(disc >= 0.0) || a2 == 0.0 {
        return None;
    }
    let t = -0.5 * (a1 + disc.sqrt().copysign(a1));
    let (x, y) = (t / a2, if t != 0.0 { a0 / t } else { 0.0 });
    Some(if x >= y { [x, y] } else { [y, x] })
}

/// The solution for one root, u = y01^2 and v = y00^2 (u + v = d0, each from its own quadratic, so
/// that the smaller one is accurate too), if it is one: every square root's argument must be
/// positive (a root on the boundary makes an entry 0 and another one 0 / 0).
fn factor_at(c: &[[f64; 3]; 3], u: f64, v: f64) -> Option<[[f64; 3]; 3]> {
    if !(u > 0.0 && v > 0.0) {
        return None;
    }
    let y01 = u.sqrt();
    let y00 = v.sqrt();
    let y11 = c[0][1] / y01;
    let y20 = c[0][2] / y00;
    let s12 = c[1][1] - y11 * y11;
    let s22 = c[2][2] - y20 * y20;
    if !(s12 > 0.0 && s22 > 0.0) {
        return None;
    }
    // y12 y22 = C12: the larger of the two from its square, the smaller from the product (a
    // small one from its square would carry the cancellation in d - y^2)
    let (y12, y22) = if s12 >= s22 {
        let y12 = s12.sqrt();
        (y12, c[1][2] / y12)
    } else {
        let y22 = s22.sqrt().copysign(c[1][2]);
        (c[1][2] / y22, y22)
    };
    Some([[y00, y01, 0.0], [0.0, y11, y12], [y20, 0.0, y22]])
}

/// The largest |(Y Y^T - C)_ab|, relative to the diagonal's largest entry.
fn residual(c: &[[f64; 3]; 3], y: &[[f64; 3]; 3]) -> f64 {
    let scale = c[0][0].max(c[1][1]).max(c[2][2]);
    let mut worst = 0.0f64;
    for a in 0..3 {
        for b in a..3 {
            let yy: f64 = (0..3).map(|k| y[a][k] * y[b][k]).sum();
            worst = worst.max((yy - c[a][b]).abs());
        }
    }
    worst / scale
}

/// The largest |entry| of a solution: the tie-break between the two (module comment).
fn largest_entry(y: &[[f64; 3]; 3]) -> f64 {
    y.iter().flatten().fold(0.0, |m, v| m.max(v.abs()))
}

/// A solution further from rounding than this is not offered (Newton would still polish it, but a
/// start this far off is no longer the closed form).
const MAX_RESIDUAL: f64 = 1e-10;

/// Y in the cyclic band (module comment) with Y Y^T = C, when there is one; C symmetric positive
/// definite. `None` when the bound cannot be attained (or only on a degenerate boundary).
pub fn exact_factor(c: &[[f64; 3]; 3]) -> Option<[[f64; 3]; 3]> {
    let [qu, qv] = coefficients(c);
    let us = roots(qu)?;
    let vs = roots(qv)?;
    // the larger u goes with the smaller v
    let [p, q] = [(us[0], vs[1]), (us[1], vs[0])].map(|(u, v)| factor_at(c, u, v));
    // the one with the smaller largest entry (the first on a tie) among those whose residual is
    // in range: the residual of the other is computed only when the preferred one fails it
    let (first, second) = match (p, q) {
        (Some(p), Some(q)) if largest_entry(&q) < largest_entry(&p) => (Some(q), Some(p)),
        both => both,
    };
    [first, second]
        .into_iter()
        .flatten()
        .find(|y| residual(c, y) <= MAX_RESIDUAL)
}

/// The smallest eigenvalue of a symmetric 3 x 3 matrix and a unit eigenvector (trigonometric
/// solution of the characteristic cubic; the vector as the longest cross product of two rows of
/// t - lambda I). `None` for a multiple of the identity, where any vector would do but none is
/// needed here.
fn smallest_eigenpair(t: &[[f64; 3]; 3]) -> Option<(f64, [f64; 3])> {
    let off = t[0][1] * t[0][1] + t[0][2] * t[0][2] + t[1][2] * t[1][2];
    let q = (t[0][0] + t[1][1] + t[2][2]) / 3.0;
    let sq = |x: f64| x * x;
    let p = ((sq(t[0][0] - q) + sq(t[1][1] - q) + sq(t[2][2] - q) + 2.0 * off) / 6.0).sqrt();
    if !(p > 0.0) {
        return None;
    }
    let b = |i: usize, j: usize| (t[i][j] - if i == j { q } else { 0.0 }) / p;
    let det_b = b(0, 0) * (b(1, 1) * b(2, 2) - b(1, 2) * b(2, 1))
        - b(0, 1) * (b(1, 0) * b(2, 2) - b(1, 2) * b(2, 0))
        + b(0, 2) * (b(1, 0) * b(2, 1) - b(1, 1) * b(2, 0));
    let phi = (det_b / 2.0).clamp(-1.0, 1.0).acos() / 3.0;
    let lambda = q + 2.0 * p * (phi + 2.0 * std::f64::consts::FRAC_PI_3).cos();
    let row = |i: usize| -> [f64; 3] {
        std::array::from_fn(|j| t[i][j] - if i == j { lambda } else { 0.0 })
    };
    let (r0, r1, r2) = (row(0), row(1), row(2));
    let cross = |a: &[f64; 3], b: &[f64; 3]| {
        [
            a[1] * b[2] - a[2] * b[1],
            a[2] * b[0] - a[0] * b[2],
            a[0] * b[1] - a[1] * b[0],
        ]
    };
    let mut v = [0.0; 3];
    let mut len2 = 0.0;
    for x in [cross(&r0, &r1), cross(&r0, &r2), cross(&r1, &r2)] {
        let l = x[0] * x[0] + x[1] * x[1] + x[2] * x[2];
        if l > len2 {
            (v, len2) = (x, l);
        }
    }
    if !(len2 > 0.0) {
        return None;
    }
    let len = len2.sqrt();
    Some((lambda, [v[0] / len, v[1] / len, v[2] / len]))
}

/// C with C12 and C21 negated (C~ of the module comment; the map is its own inverse).
fn flip(c: &[[f64; 3]; 3]) -> [[f64; 3]; 3] {
    let mut t = *c;
    t[1][2] = -t[1][2];
    t[2][1] = -t[2][1];
    t
}

/// Where C lies outside the cone: the start of the Newton run, Y on the fold (module comment) with
/// Y Y^T = G, a point of the cone's boundary near the optimum. F near its unconstrained maximum
/// G = C is, to second order, F(C) - 1/8 |C^-1/2 (G - C) C^-1/2|^2 (the Frobenius norm), so the
/// optimum is near the point of the cone nearest to C in that metric: `metric_nearest`. Where that
/// fails, the point nearest in the Frobenius norm itself (`frobenius_nearest`). `None` when C lies
/// in the cone, or neither point has a factor in floating point.
pub fn nearest_fold_factor(c: &[[f64; 3]; 3]) -> Option<[[f64; 3]; 3]> {
    // the Frobenius point (an eigenvalue problem: acos, cos) is computed only where the metric
    // point gives no factor
    metric_nearest(c)
        .and_then(|g| vertex_factor(&g))
        .or_else(|| frobenius_nearest(c).and_then(|g| vertex_factor(&g)))
}

/// The band's factor of a point G on the cone's boundary, where each quadratic has a double
/// root: its vertex.
fn vertex_factor(g: &[[f64; 3]; 3]) -> Option<[[f64; 3]; 3]> {
    let [(a2, a1, _), (b2, b1, _)] = coefficients(g);
    factor_at(g, -a1 / (2.0 * a2), -b1 / (2.0 * b2))
}

/// The point of the cone nearest to C in the Frobenius norm: the flip is an isometry that maps
/// the cone onto the positive semidefinite matrices, so it is C~ with its negative eigenvalue
/// removed, flipped back.
fn frobenius_nearest(c: &[[f64; 3]; 3]) -> Option<[[f64; 3]; 3]> {
    let t = flip(c);
    let (lambda, v) = smallest_eigenpair(&t)?;
    if !(lambda < 0.0) {
        return None;
    }
    Some(flip(&std::array::from_fn(|i| {
        std::array::from_fn(|j| t[i][j] - lambda * v[i] * v[j])
    })))
}

/// The boundary point G = C + mu C N C, N = flip(adj C~) the gradient of det G~ at C: the
/// minimiser of |C^-1/2 (G - C) C^-1/2| under the boundary condition det G~ = 0 linearised at
/// C, moved along its direction until det G~ = 0 holds (Newton on that cubic in mu, from 0, where
/// it is negative and increasing).
fn metric_nearest(c: &[[f64; 3]; 3]) -> Option<[[f64; 3]; 3]> {
    let t = flip(c);
    if !(det3(&t) < 0.0) {
        return None;
    }
    let d = mul3(&mul3(c, &flip(&adj3(&t))), c);
    let fd = flip(&d);
    let mut mu = 0.0f64;
    let mut done = false;
    for _ in 0..12 {
        let x: [[f64; 3]; 3] =
            std::array::from_fn(|i| std::array::from_fn(|j| t[i][j] + mu * fd[i][j]));
        let a = adj3(&x);
        let slope: f64 = (0..3)
            .map(|i| (0..3).map(|j| a[i][j] * fd[j][i]).sum::<f64>())
            .sum();
        if !(slope > 0.0) {
            return None;
        }
        let step = det3(&x) / slope;
        mu -= step;
        if step.abs() <= 1e-14 * mu.abs() {
            done = true;
            break;
        }
    }
    (done && mu > 0.0)
        .then(|| std::array::from_fn(|i| std::array::from_fn(|j| c[i][j] + mu * d[i][j])))
}

fn det3(m: &[[f64; 3]; 3]) -> f64 {
    m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1])
        - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
        + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0])
}

/// The adjugate (transposed cofactors; for the symmetric matrices here, the cofactors).
fn adj3(m: &[[f64; 3]; 3]) -> [[f64; 3]; 3] {
    std::array::from_fn(|i| {
        std::array::from_fn(|j| {
            let (r0, r1, c0, c1) = ((j + 1) % 3, (j + 2) % 3, (i + 1) % 3, (i + 2) % 3);
            m[r0][c0] * m[r1][c1] - m[r0][c1] * m[r1][c0]
        })
    })
}

fn mul3(a: &[[f64; 3]; 3], b: &[[f64; 3]; 3]) -> [[f64; 3]; 3] {
    std::array::from_fn(|i| std::array::from_fn(|j| (0..3).map(|k| a[i][k] * b[k][j]).sum()))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A small deterministic generator (xorshift), so the tests need no crate.
    struct Rng(u64);
    impl Rng {
        fn unit(&mut self) -> f64 {
            self.0 ^= self.0 << 13;
            self.0 ^= self.0 >> 7;
            self.0 ^= self.0 << 17;
            (self.0 >> 11) as f64 / (1u64 << 53) as f64
        }
        fn normal(&mut self) -> f64 {
            let (u, v) = (self.unit().max(1e-300), self.unit());
            (-2.0 * u.ln()).sqrt() * (2.0 * std::f64::consts::PI * v).cos()
        }
    }

    /// A random SPD matrix with a unit diagonal (a scaled mechanism's C), cond up to ~1e3.
    fn random_c(rng: &mut Rng) -> [[f64; 3]; 3] {
        let g: Vec<f64> = (0..9).map(|_| rng.normal()).collect();
        let mut m = [[0.0; 3]; 3];
        for a in 0..3 {
            for b in 0..3 {
                m[a][b] = (0..3).map(|k| g[a * 3 + k] * g[b * 3 + k]).sum::<f64>()
                    + if a == b { 0.01 } else { 0.0 };
            }
        }
        let s: Vec<f64> = (0..3).map(|a| m[a][a].sqrt()).collect();
        for a in 0..3 {
            for b in 0..3 {
                m[a][b] /= s[a] * s[b];
            }
        }
        m
    }

    /// Whether Y Y^T = C has a solution in the band, decided independently of the quadratic: in
    /// angles, y00 = cos al, y01 = sin al (al in (0, pi/2) by column signs), cos be = C01 / sin al,
    /// cos ga = C02 / cos al, and the last equation asks h(al) = |sin be sin ga| - |C12| = 0. Where
    /// both cosines are defined, h = -|C12| <= 0 at the ends of each interval, so a solution exists
    /// iff max h >= 0: a fine grid decides it (None within `margin` of the answer changing).
    fn exists_by_angles(c: &[[f64; 3]; 3], margin: f64) -> Option<bool> {
        let steps = 20_000;
        let mut hmax = f64::NEG_INFINITY;
        for k in 1..steps {
            let al = std::f64::consts::FRAC_PI_2 * k as f64 / steps as f64;
            let (cb, cg) = (c[0][1] / al.sin(), c[0][2] / al.cos());
            if cb.abs() < 1.0 && cg.abs() < 1.0 {
                let h = ((1.0 - cb * cb) * (1.0 - cg * cg)).sqrt() - c[1][2].abs();
                hmax = hmax.max(h);
            }
        }
        if hmax.abs() < margin {
            None
        } else {
            Some(hmax > 0.0)
        }
    }

    #[test]
    fn a_factor_reproduces_c_and_lies_in_the_band() {
        let mut rng = Rng(0x9e37_79b9_7f4a_7c15);
        let (mut attained, mut rounding) = (0, 0);
        for _ in 0..20_000 {
            let c = random_c(&mut rng);
            if let Some(y) = exact_factor(&c) {
                attained += 1;
                let res = residual(&c, &y);
                // a double root (or nearly) has only half the digits, and is still offered
                assert!(res <= MAX_RESIDUAL);
                rounding += (res <= 1e-14) as usize;
                assert_eq!((y[0][2], y[1][0], y[2][1]), (0.0, 0.0, 0.0));
                assert!(y.iter().flatten().all(|v| v.is_finite()));
            }
        }
        // both outcomes are common: the test exercises each
        assert!(attained > 2_000 && attained < 18_000, "{attained}");
        assert!(
            rounding as f64 >= 0.995 * attained as f64,
            "{rounding} of {attained}"
        );
    }

    #[test]
    fn existence_agrees_with_a_search_in_angles() {
        let mut rng = Rng(0x2545_f491_4f6c_dd1d);
        let (mut checked, mut yes) = (0, 0);
        for _ in 0..3_000 {
            let c = random_c(&mut rng);
            let Some(expected) = exists_by_angles(&c, 1e-3) else {
                continue;
            };
            checked += 1;
            yes += expected as usize;
            assert_eq!(exact_factor(&c).is_some(), expected, "C = {c:?}");
        }
        assert!(
            checked > 2_500 && yes > 500 && yes < checked - 500,
            "{checked} {yes}"
        );
    }

    /// det C~, C with C12 negated (module comment).
    fn det_flipped(c: &[[f64; 3]; 3]) -> f64 {
        let (d0, d1, d2) = (c[0][0], c[1][1], c[2][2]);
        let (a, b, e) = (c[0][1], c[0][2], c[1][2]);
        d0 * d1 * d2 - d0 * e * e - d1 * b * b - d2 * a * a - 2.0 * a * b * e
    }

    #[test]
    fn a_factor_exists_iff_c_with_one_entry_negated_is_positive_definite() {
        let mut rng = Rng(0x0bad_5eed_1234_5678);
        let (mut yes, mut no) = (0, 0);
        for k in 0..50_000 {
            let mut c = random_c(&mut rng);
            // a diagonal that is not one, as the scaled C has up to rounding (and beyond)
            let s = [
                1.0 + 0.5 * rng.unit(),
                0.3 + rng.unit(),
                2.0 * rng.unit() + 0.1,
            ];
            if k % 2 == 1 {
                for a in 0..3 {
                    for b in 0..3 {
                        c[a][b] *= s[a] * s[b];
                    }
                }
            }
            let det = det_flipped(&c) / (c[0][0] * c[1][1] * c[2][2]);
            if det.abs() < 1e-9 {
                continue;
            }
            let found = exact_factor(&c);
            assert_eq!(found.is_some(), det > 0.0, "C = {c:?}, det C~ = {det}");
            match found {
                Some(y) => {
                    yes += 1;
                    assert!(residual(&c, &y) <= MAX_RESIDUAL);
                }
                None => no += 1,
            }
        }
        assert!(yes > 10_000 && no > 10_000, "{yes} {no}");
    }

    fn distance(c: &[[f64; 3]; 3], y: &[[f64; 3]; 3]) -> f64 {
        let mut s = 0.0;
        for a in 0..3 {
            for b in 0..3 {
                let yy: f64 = (0..3).map(|k| y[a][k] * y[b][k]).sum();
                s += (yy - c[a][b]) * (yy - c[a][b]);
            }
        }
        s.sqrt()
    }

    #[test]
    fn outside_the_cone_the_start_lies_on_the_fold_and_the_cones_boundary() {
        let mut rng = Rng(0x5151_7777_abcd_0001);
        let (mut checked, mut metric) = (0, 0);
        for _ in 0..4_000 {
            let c = random_c(&mut rng);
            if det_flipped(&c) > -1e-6 {
                assert!(det_flipped(&c) <= 0.0 || nearest_fold_factor(&c).is_none());
                continue;
            }
            let y = nearest_fold_factor(&c).expect("outside the cone, a start");
            assert_eq!((y[0][2], y[1][0], y[2][1]), (0.0, 0.0, 0.0));
            // on the fold: the two transversal products agree
            let (t1, t2) = (y[0][0] * y[1][1] * y[2][2], y[0][1] * y[1][2] * y[2][0]);
            assert!(
                (t1 - t2).abs() <= 1e-6 * t1.abs().max(t2.abs()),
                "{t1} {t2}"
            );
            // Y Y^T on the cone's boundary
            let g: [[f64; 3]; 3] = std::array::from_fn(|a| {
                std::array::from_fn(|b| (0..3).map(|k| y[a][k] * y[b][k]).sum())
            });
            assert!(det_flipped(&g).abs() <= 1e-9 * g[0][0] * g[1][1] * g[2][2]);
            metric += (metric_nearest(&c).is_some()) as usize;
            checked += 1;
        }
        assert!(
            checked > 1_000 && metric as f64 > 0.95 * checked as f64,
            "{checked} {metric}"
        );
    }

    #[test]
    fn the_frobenius_fallback_is_the_nearest_point_of_the_band() {
        let mut rng = Rng(0x5151_7777_abcd_0002);
        let mut checked = 0;
        for _ in 0..4_000 {
            let c = random_c(&mut rng);
            if det_flipped(&c) > -1e-6 {
                continue;
            }
            let g = frobenius_nearest(&c).unwrap();
            let [(a2, a1, _), (b2, b1, _)] = coefficients(&g);
            let Some(y) = factor_at(&g, -a1 / (2.0 * a2), -b1 / (2.0 * b2)) else {
                continue;
            };
            // no small move of Y within the band brings Y Y^T closer to C (the cone is convex, so
            // a local minimum of the distance over it is the global one)
            let d0 = distance(&c, &y);
            for _ in 0..50 {
                let mut z = y;
                for (a, b) in [(0, 0), (0, 1), (1, 1), (1, 2), (2, 0), (2, 2)] {
                    z[a][b] += 1e-4 * rng.normal();
                }
                assert!(distance(&c, &z) >= d0 - 1e-9, "{} < {d0}", distance(&c, &z));
            }
            checked += 1;
        }
        assert!(checked > 1_000, "{checked}");
    }

    #[test]
    fn the_kept_root_does_not_depend_on_the_labelling() {
        // Relabellings that map the band onto itself: rows a -> sigma(a), columns b -> tau(b).
        // The shift keeps each transversal in place; the reflection swaps them.
        let shift = ([1, 2, 0], [1, 2, 0]);
        let reflect = ([0, 2, 1], [1, 0, 2]);
        let mut rng = Rng(0xdead_beef_cafe_f00d);
        let mut both = 0;
        for _ in 0..20_000 {
            let c = random_c(&mut rng);
            let Some(kept) = exact_factor(&c) else {
                continue;
            };
            // every solution, from the two roots in the textbook formula
            let (a2, a1, a0) = coefficients(&c)[0];
            let s = (a1 * a1 - 4.0 * a2 * a0).sqrt();
            let sols: Vec<_> = [(-a1 + s) / (2.0 * a2), (-a1 - s) / (2.0 * a2)]
                .iter()
                .filter_map(|&u| factor_at(&c, u, c[0][0] - u))
                .filter(|y| residual(&c, y) <= 1e-11)
                .collect();
            assert!(!sols.is_empty());
            let smallest = sols.iter().map(largest_entry).fold(f64::INFINITY, f64::min);
            assert!(largest_entry(&kept) <= smallest * (1.0 + 1e-9));
            if sols.len() < 2 || (largest_entry(&sols[0]) - largest_entry(&sols[1])).abs() < 1e-6 {
                continue;
            }
            both += 1;
            for (sigma, tau) in [shift, reflect] {
                let mut c2 = [[0.0; 3]; 3];
                for a in 0..3 {
                    for b in 0..3 {
                        c2[sigma[a]][sigma[b]] = c[a][b];
                    }
                }
                let kept2 = exact_factor(&c2).expect("a relabelled solution");
                for a in 0..3 {
                    for b in 0..3 {
                        let (x, y) = (kept2[sigma[a]][tau[b]].abs(), kept[a][b].abs());
                        assert!((x - y).abs() < 1e-9, "{kept:?} {kept2:?}");
                    }
                }
            }
        }
        assert!(both > 100, "{both}");
    }
}
