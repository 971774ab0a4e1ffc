//! Property tests of the pure Rust capacity kernels (issue 2), against a straightforward nalgebra
//! `DMatrix` evaluation of eq. (14) and eq. (42) written here.
//!
//! Run with `cargo test --release`.

use gearcap::broadcast::Operand;
use gearcap::capacity::{acceleration_capacity, capacity_bound, CapacityArgs};
use gearcap::shapes;
use gearcap::ErrorKind;
use nalgebra::DMatrix;
use proptest::prelude::*;

/// One mechanism (row-major buffers) and a batch of structure matrices.
#[derive(Clone, Debug)]
struct Case {
    n: usize,
    mm: DMatrix<f64>,
    jtwj: DMatrix<f64>,
    rotor: Vec<f64>,
    w: Vec<f64>,
    a: Vec<DMatrix<f64>>,
}

fn row_major(m: &DMatrix<f64>) -> Vec<f64> {
    m.transpose().as_slice().to_vec()
}

fn spd(g: &[f64], n: usize, scale: f64) -> DMatrix<f64> {
    let g = DMatrix::from_row_slice(n, n, g);
    (&g * g.transpose() + DMatrix::identity(n, n) * (0.3 * n as f64)) * scale
}

fn case_strategy(nmax: usize, batch: usize) -> impl Strategy<Value = Case> {
    (1..=nmax).prop_flat_map(move |n| {
        (
            prop::collection::vec(-1.0..1.0f64, n * n),
            prop::collection::vec(-1.0..1.0f64, n * n),
            -2.0..3.0f64,
            -2.0..3.0f64,
            prop::collection::vec(-4.0..0.0f64, n),
            prop::collection::vec(-1.0..1.0f64, n),
            prop::collection::vec(prop::collection::vec(-1.0..1.0f64, n * n), batch),
            -2.0..2.0f64,
        )
            .prop_map(move |(g, h, lm, lj, lr, lw, a, la)| {
                let mm = spd(&g, n, lm.exp());
                let jtwj = spd(&h, n, lj.exp());
                let rotor: Vec<f64> = lr.iter().map(|x| x.exp()).collect();
                let w: Vec<f64> = lw.iter().map(|x| x.exp()).collect();
                let typical = ((0..n).map(|i| mm[(i, i)]).sum::<f64>() / rotor.iter().sum::<f64>())
                    .sqrt()
                    * la.exp();
                let a = a
                    .iter()
                    .map(|v| DMatrix::from_row_slice(n, n, v) * typical)
                    .collect();
                Case {
                    n,
                    mm,
                    jtwj,
                    rotor,
                    w,
                    a,
                }
            })
    })
}

/// log A.C. the plain way: nalgebra LU determinants of J^T W J, A and M_m + A diag(I) A^T.
fn ref_log_ac(c: &Case, a: &DMatrix<f64>, with_w: bool) -> f64 {
    let n = c.n;
    let d = DMatrix::from_diagonal(&nalgebra::DVector::from_vec(c.rotor.clone()));
    let m = &c.mm + a * d * a.transpose();
    let logw: f64 = if with_w {
        c.w.iter().map(|x| x.ln()).sum()
    } else {
        0.0
    };
    let det_a = a.clone().determinant().abs();
    let _ = n;
    0.5 * c.jtwj.clone().determinant().ln() + det_a.ln() + 0.5 * logw - m.determinant().ln()
}

/// Eq. (42) the plain way.
fn ref_log_bound(c: &Case, with_w: bool) -> f64 {
    let n = c.n as f64;
    let logw: f64 = if with_w {
        c.w.iter().map(|x| x.ln()).sum()
    } else {
        0.0
    };
    let logi: f64 = c.rotor.iter().map(|x| x.ln()).sum();
    -n * std::f64::consts::LN_2
        + 0.5 * (c.jtwj.clone().determinant().ln() + logw - logi - c.mm.clone().determinant().ln())
}

fn cond(a: &DMatrix<f64>) -> f64 {
    let s = a.clone().singular_values();
    let (mx, mn) = s.iter().fold((0.0f64, f64::INFINITY), |(mx, mn), &x| {
        (mx.max(x), mn.min(x))
    });
    mx / mn
}

/// Runs the kernel on `as_` (a batch) for the mechanism of `c`.
fn run(c: &Case, as_: &[DMatrix<f64>], with_w: bool, log: bool) -> Vec<f64> {
    let n = c.n;
    let mm = row_major(&c.mm);
    let jt = row_major(&c.jtwj);
    let a: Vec<f64> = as_.iter().flat_map(row_major).collect();
    let (mm_op, nn) = shapes::square_matrices("Mm", &mm, &[n, n]).unwrap();
    assert_eq!(nn, n);
    let args = CapacityArgs {
        mm: mm_op,
        jtwj: shapes::square_matrices_n("JtWJ", &jt, &[n, n], n).unwrap(),
        rotor: shapes::vectors_n("rotor_inertia", &c.rotor, &[n], n).unwrap(),
        a: shapes::square_matrices_n("A", &a, &[as_.len(), n, n], n).unwrap(),
        w_phi: if with_w {
            Some(shapes::vectors_n("w_phi", &c.w, &[n], n).unwrap())
        } else {
            None
        },
        n,
    };
    let (shape, out) = acceleration_capacity(&args, log).unwrap();
    assert_eq!(shape, vec![as_.len()]);
    out
}

fn run_bound(c: &Case, with_w: bool, log: bool) -> f64 {
    let n = c.n;
    let mm = row_major(&c.mm);
    let jt = row_major(&c.jtwj);
    let empty: [f64; 0] = [];
    let (mm_op, _) = shapes::square_matrices("Mm", &mm, &[n, n]).unwrap();
    let args = CapacityArgs {
        mm: mm_op,
        jtwj: shapes::square_matrices_n("JtWJ", &jt, &[n, n], n).unwrap(),
        rotor: shapes::vectors_n("rotor_inertia", &c.rotor, &[n], n).unwrap(),
        a: Operand::new("A", &empty, vec![0], n * n).unwrap(),
        w_phi: if with_w {
            Some(shapes::vectors_n("w_phi", &c.w, &[n], n).unwrap())
        } else {
            None
        },
        n,
    };
    let (shape, out) = capacity_bound(&args, log).unwrap();
    assert!(shape.is_empty());
    out[0]
}

/// A with A diag(I) A^T = M_m: the Cholesky factor of M_m with column j divided by sqrt(I_j).
fn matched_a(c: &Case) -> DMatrix<f64> {
    let l = c.mm.clone().cholesky().expect("SPD").l();
    let mut a = l;
    for j in 0..c.n {
        let s = c.rotor[j].sqrt();
        for i in 0..c.n {
            a[(i, j)] /= s;
        }
    }
    a
}

fn close(a: f64, b: f64, rtol: f64) -> bool {
    (a - b).abs() <= rtol * a.abs().max(b.abs()).max(1e-300)
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 200, ..ProptestConfig::default() })]

    #[test]
    fn agrees_with_nalgebra_reference(c in case_strategy(12, 4), with_w in any::<bool>()) {
        let lin = run(&c, &c.a, with_w, false);
        let lg = run(&c, &c.a, with_w, true);
        for (k, a) in c.a.iter().enumerate() {
            let k_cond = cond(a);
            prop_assume!(k_cond < 1e8);
            let want = ref_log_ac(&c, a, with_w);
            let tol = 1e-13 * k_cond + 1e-11 * want.abs().max(1.0);
            prop_assert!((lg[k] - want).abs() < tol, "log: {} vs {} (n = {}, cond {})", lg[k], want, c.n, k_cond);
            prop_assert!(close(lin[k], want.exp(), tol * 2.0), "linear: {} vs {}", lin[k], want.exp());
        }
    }

    #[test]
    fn bound_inequality(c in case_strategy(8, 3), with_w in any::<bool>()) {
        let lb = run_bound(&c, with_w, true);
        let b = run_bound(&c, with_w, false);
        let want = ref_log_bound(&c, with_w);
        prop_assert!((lb - want).abs() < 1e-11 * want.abs().max(1.0));
        prop_assert!(close(b, want.exp(), 1e-10));
        let lin = run(&c, &c.a, with_w, false);
        let lg = run(&c, &c.a, with_w, true);
        for k in 0..c.a.len() {
            prop_assert!(lin[k] <= b * (1.0 + 1e-12), "A.C. {} above the bound {}", lin[k], b);
            prop_assert!(lg[k] <= lb + 1e-12 * lb.abs().max(1.0));
        }
    }

    #[test]
    fn equality_at_matched_inertia(c in case_strategy(12, 1), with_w in any::<bool>()) {
        let a = matched_a(&c);
        let b = run_bound(&c, with_w, false);
        let lin = run(&c, &[a.clone(), &a * 0.8, &a * 1.25], with_w, false);
        prop_assert!(close(lin[0], b, 1e-9), "{} vs bound {} (n = {})", lin[0], b, c.n);
        // and strictly below it away from M_r = M_m
        prop_assert!(lin[1] < b * (1.0 - 1e-6));
        prop_assert!(lin[2] < b * (1.0 - 1e-6));
    }

    #[test]
    fn log_and_linear_agree(c in case_strategy(12, 4), with_w in any::<bool>()) {
        let lin = run(&c, &c.a, with_w, false);
        let lg = run(&c, &c.a, with_w, true);
        for k in 0..c.a.len() {
            if lin[k] == 0.0 {
                prop_assert_eq!(lg[k], f64::NEG_INFINITY);
            } else {
                prop_assert!((lin[k].ln() - lg[k]).abs() < 1e-12 * lg[k].abs().max(1.0), "{} vs {}", lin[k].ln(), lg[k]);
            }
        }
    }

    #[test]
    fn column_sign_invariance(c in case_strategy(12, 2), signs in prop::collection::vec(any::<bool>(), 12)) {
        let flipped: Vec<DMatrix<f64>> = c.a.iter().map(|a| {
            let mut f = a.clone();
            for j in 0..c.n {
                if signs[j] {
                    for i in 0..c.n {
                        f[(i, j)] = -f[(i, j)];
                    }
                }
            }
            f
        }).collect();
        let x = run(&c, &c.a, true, true);
        let y = run(&c, &flipped, true, true);
        for k in 0..x.len() {
            prop_assert!((x[k] - y[k]).abs() <= 1e-13 * x[k].abs().max(1.0), "{} vs {}", x[k], y[k]);
        }
    }

    #[test]
    fn batch_equals_items(c in case_strategy(10, 5)) {
        // one mechanism against a batch gives the same numbers as one call per structure matrix
        let all = run(&c, &c.a, true, false);
        for (k, a) in c.a.iter().enumerate() {
            let one = run(&c, std::slice::from_ref(a), true, false);
            prop_assert_eq!(one[0].to_bits(), all[k].to_bits());
        }
    }
}

#[test]
fn paper_table1() {
    let mm = DMatrix::from_row_slice(2, 2, &[958.0, 29.4, 29.4, 107.0]);
    let j = DMatrix::from_row_slice(2, 2, &[0.0, 16.38, 22.86, 6.91]);
    let c = Case {
        n: 2,
        mm,
        jtwj: j.transpose() * &j,
        rotor: vec![0.088, 0.1],
        w: vec![1.0, 1.0],
        a: vec![],
    };
    let a1 = DMatrix::from_row_slice(2, 2, &[104.117088, 0.0, 0.0, -32.641679]);
    let a2 = DMatrix::from_row_slice(2, 2, &[103.896904, 8.987842, 0.0, 32.710854]);
    let v = run(&c, &[a1, a2], false, false);
    assert!(close(v[0], 3.1234358, 1e-6), "{}", v[0]);
    assert!(close(v[1], 3.130062, 1e-6), "{}", v[1]);
    assert!(close(run_bound(&c, false, false), 3.130062, 1e-6));
}

#[test]
fn singular_a_is_zero_and_broadcasting() {
    let n = 3;
    let mm = vec![4.0, 1.0, 0.0, 1.0, 3.0, 0.5, 0.0, 0.5, 2.0];
    let jt = vec![2.0, 0.0, 0.0, 0.0, 2.0, 0.0, 0.0, 0.0, 2.0];
    // two mechanisms (batch (2, 1)) against three A's (batch (3,)): output (2, 3)
    let mm2: Vec<f64> = mm
        .iter()
        .chain(mm.iter().map(|x| x * 2.0).collect::<Vec<_>>().iter())
        .copied()
        .collect();
    let rotor = vec![0.1, 0.2, 0.3];
    let a = vec![
        1.0, 2.0, 3.0, 0.0, 1.0, 4.0, 5.0, 6.0, 0.0, // regular
        1.0, 2.0, 3.0, 0.0, 0.0, 0.0, 5.0, 6.0, 0.0, // zero row
        1.0, 0.0, 3.0, 2.0, 0.0, 4.0, 5.0, 0.0, 1.0, // zero column
    ];
    let (mm_op, _) = shapes::square_matrices("Mm", &mm2, &[2, 1, n, n]).unwrap();
    let args = CapacityArgs {
        mm: mm_op,
        jtwj: shapes::square_matrices_n("JtWJ", &jt, &[n, n], n).unwrap(),
        rotor: shapes::vectors_n("rotor_inertia", &rotor, &[n], n).unwrap(),
        a: shapes::square_matrices_n("A", &a, &[3, n, n], n).unwrap(),
        w_phi: None,
        n,
    };
    let (shape, v) = acceleration_capacity(&args, false).unwrap();
    assert_eq!(shape, vec![2, 3]);
    assert!(v[0] > 0.0 && v[3] > 0.0);
    // Mm -> 2 Mm with the same A: only M_m changes; the regular ones differ, the singular ones are 0
    assert!(v[0] != v[3]);
    for k in [1, 2, 4, 5] {
        assert_eq!(v[k], 0.0);
    }
    let (_, l) = acceleration_capacity(&args, true).unwrap();
    for k in [1, 2, 4, 5] {
        assert_eq!(l[k], f64::NEG_INFINITY);
    }
}

#[test]
fn errors_name_argument_and_index() {
    let n = 2;
    let mm = vec![2.0, 0.5, 0.5, 1.0];
    let jt = vec![1.0, 0.0, 0.0, 1.0];
    let rotor = vec![0.1, 0.2];
    let mut a = vec![1.0; 5 * 4];
    a[3 * 4 + 2] = f64::NAN;
    let mk = |mm: &'static str,
              mmd: &[f64],
              ad: &[f64],
              rot: &[f64]|
     -> gearcap::Result<(Vec<usize>, Vec<f64>)> {
        let (mm_op, _) = shapes::square_matrices(mm, mmd, &[n, n])?;
        let args = CapacityArgs {
            mm: mm_op,
            jtwj: shapes::square_matrices_n("JtWJ", &jt, &[n, n], n)?,
            rotor: shapes::vectors_n("rotor_inertia", rot, &[n], n)?,
            a: shapes::square_matrices_n("A", ad, &[ad.len() / 4, n, n], n)?,
            w_phi: None,
            n,
        };
        acceleration_capacity(&args, false)
    };
    let e = mk("Mm", &mm, &a, &rotor).unwrap_err();
    assert_eq!(e.arg, "A");
    assert_eq!(e.index, Some(vec![3]));
    assert_eq!(e.kind, ErrorKind::NonFinite);
    let e = mk("Mm", &[1.0, 2.0, 2.0, 1.0], &a[..4], &rotor).unwrap_err();
    assert_eq!(e.arg, "Mm");
    assert_eq!(e.kind, ErrorKind::NotPositiveDefinite);
    let e = mk("Mm", &[1.0, 0.3, 0.2, 1.0], &a[..4], &rotor).unwrap_err();
    assert_eq!(e.kind, ErrorKind::NotSymmetric);
    let e = mk("Mm", &mm, &a[..4], &[0.1, 0.0]).unwrap_err();
    assert_eq!(e.arg, "rotor_inertia");
    assert_eq!(e.kind, ErrorKind::NotPositive);
    let e = shapes::square_matrices("Mm", &[1.0; 6], &[2, 3]).unwrap_err();
    assert_eq!(e.kind, ErrorKind::Shape);
    let e = shapes::square_matrices_n("A", &[1.0; 9], &[3, 3], 2).unwrap_err();
    assert_eq!(e.arg, "A");
    // batch shapes that do not broadcast
    let mm3: Vec<f64> = mm.iter().cycle().take(12).copied().collect();
    let a4 = vec![1.0; 16];
    let (mm_op, _) = shapes::square_matrices("Mm", &mm3, &[3, n, n]).unwrap();
    let args = CapacityArgs {
        mm: mm_op,
        jtwj: shapes::square_matrices_n("JtWJ", &jt, &[n, n], n).unwrap(),
        rotor: shapes::vectors_n("rotor_inertia", &rotor, &[n], n).unwrap(),
        a: shapes::square_matrices_n("A", &a4, &[4, n, n], n).unwrap(),
        w_phi: None,
        n,
    };
    let e = acceleration_capacity(&args, false).unwrap_err();
    assert_eq!(e.kind, ErrorKind::Shape);
    assert!(e.to_string().contains("Mm"));
}
