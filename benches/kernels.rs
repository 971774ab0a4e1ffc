//! Criterion benches of the capacity kernel: one mechanism, and one mechanism against batches of
//! structure matrices, at n = 2, 3 and 6. Small sample sizes: `cargo bench --bench kernels` takes
//! about a minute.

use std::hint::black_box;
use std::time::Duration;

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};
use gearcap::capacity::{acceleration_capacity, CapacityArgs};
use gearcap::shapes;

/// A small deterministic generator (splitmix64), so the bench needs no extra dependency.
struct Rng(u64);

impl Rng {
    fn next_f64(&mut self) -> f64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^= z >> 31;
        (z >> 11) as f64 / (1u64 << 53) as f64 * 2.0 - 1.0
    }
}

struct Mech {
    n: usize,
    mm: Vec<f64>,
    jtwj: Vec<f64>,
    rotor: Vec<f64>,
}

fn spd(rng: &mut Rng, n: usize, scale: f64) -> Vec<f64> {
    let g: Vec<f64> = (0..n * n).map(|_| rng.next_f64()).collect();
    let mut m = vec![0.0; n * n];
    for i in 0..n {
        for j in 0..n {
            let mut s = if i == j { 0.5 * n as f64 } else { 0.0 };
            for k in 0..n {
                s += g[i * n + k] * g[j * n + k];
            }
            m[i * n + j] = s * scale;
        }
    }
    m
}

fn mechanism(n: usize) -> Mech {
    let mut rng = Rng(42 + n as u64);
    Mech {
        n,
        mm: spd(&mut rng, n, 100.0),
        jtwj: spd(&mut rng, n, 300.0),
        rotor: (0..n).map(|i| 0.05 + 0.01 * i as f64).collect(),
    }
}

fn structure_matrices(n: usize, count: usize) -> Vec<f64> {
    let mut rng = Rng(7 * n as u64 + count as u64);
    (0..n * n * count).map(|_| 40.0 * rng.next_f64()).collect()
}

fn eval(m: &Mech, a: &[f64], count: usize, log: bool) -> Vec<f64> {
    let n = m.n;
    let (mm, _) = shapes::square_matrices("Mm", &m.mm, &[n, n]).unwrap();
    let args = CapacityArgs {
        mm,
        jtwj: shapes::square_matrices_n("JtWJ", &m.jtwj, &[n, n], n).unwrap(),
        rotor: shapes::vectors_n("rotor_inertia", &m.rotor, &[n], n).unwrap(),
        a: shapes::square_matrices_n("A", a, &[count, n, n], n).unwrap(),
        w_phi: None,
        n,
    };
    acceleration_capacity(&args, log).unwrap().1
}

fn bench_single(c: &mut Criterion) {
    let mut g = c.benchmark_group("capacity_single");
    g.sample_size(20)
        .warm_up_time(Duration::from_millis(300))
        .measurement_time(Duration::from_secs(1));
    for n in [2usize, 3, 6] {
        let m = mechanism(n);
        let a = structure_matrices(n, 1);
        g.throughput(Throughput::Elements(1));
        g.bench_with_input(BenchmarkId::from_parameter(n), &n, |b, _| {
            b.iter(|| eval(&m, black_box(&a), 1, false))
        });
    }
    g.finish();
}

fn bench_batch(c: &mut Criterion) {
    let mut g = c.benchmark_group("capacity_batch");
    g.sample_size(10)
        .warm_up_time(Duration::from_millis(500))
        .measurement_time(Duration::from_secs(3));
    for (n, count) in [(2usize, 1_000_000usize), (3, 1_000_000), (6, 200_000)] {
        let m = mechanism(n);
        let a = structure_matrices(n, count);
        g.throughput(Throughput::Elements(count as u64));
        g.bench_with_input(BenchmarkId::new("linear", format!("n{n}")), &n, |b, _| {
            b.iter(|| eval(&m, black_box(&a), count, false))
        });
        if n == 3 {
            g.bench_with_input(BenchmarkId::new("log", format!("n{n}")), &n, |b, _| {
                b.iter(|| eval(&m, black_box(&a), count, true))
            });
        }
    }
    g.finish();
}

criterion_group!(benches, bench_single, bench_batch);
criterion_main!(benches);
