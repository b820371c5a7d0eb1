//! The algebraic-connectivity designer on 7 and 19 robots at spacing 1 (c = 1, ℓ2, 2-D):
//! one random start (the SDP search alone) and the default design (the lattice start and
//! 4 random starts, with the L-BFGS comparison).
//!
//! `CONNECTIVITY_TABLES=1 cargo bench -p benches --bench connectivity` prints the tables of
//! docs/connectivity.md instead: the methods on 7 and 19 robots, and how the SDP's time
//! grows with n.

use std::time::Instant;

use criterion::{Criterion, criterion_group};
use spectral_design::design::connectivity::{
    ConnectivityReport, ConnectivitySettings, connectivity_step, lattice_patches,
    maximize_connectivity,
};
use spectral_design::{Constraints, Formation, Metric, NetworkModel};

fn model() -> NetworkModel {
    NetworkModel::new(2, 1.0, Metric::L2).unwrap()
}

fn free() -> Constraints {
    Constraints {
        spacing: 1.0,
        workspace: None,
    }
}

fn one_random_start() -> ConnectivitySettings {
    ConnectivitySettings::default()
        .with_lattice_start(false)
        .with_random_starts(1)
        .unwrap()
        .with_lbfgs_comparison(false)
}

fn bench(c: &mut Criterion) {
    let (m, constraints) = (model(), free());
    let mut group = c.benchmark_group("connectivity");
    group.sample_size(10);
    for n in [7, 19] {
        let one = one_random_start();
        group.bench_function(format!("{n} robots one random start"), |b| {
            b.iter(|| maximize_connectivity(&m, n, &constraints, &one).unwrap())
        });
        let default = ConnectivitySettings::default();
        group.bench_function(format!("{n} robots default"), |b| {
            b.iter(|| maximize_connectivity(&m, n, &constraints, &default).unwrap())
        });
    }
    group.finish();
}

criterion_group!(benches, bench);

fn main() {
    if std::env::var_os("CONNECTIVITY_TABLES").is_some() {
        tables();
        return;
    }
    benches();
    Criterion::default().configure_from_args().final_summary();
}

/// The hexagon of unit side and its centre (n = 7), or the 19-point triangular patch.
fn reference(n: usize) -> (&'static str, Vec<f64>) {
    let h = 3f64.sqrt() / 2.0;
    let side: i32 = if n == 7 { 1 } else { 2 };
    let mut x = Vec::new();
    for i in -side..=side {
        for j in -side..=side {
            if (i + j).abs() <= side {
                x.extend([i as f64 + 0.5 * j as f64, h * j as f64]);
            }
        }
    }
    assert_eq!(x.len(), 2 * n);
    let name = if n == 7 {
        "hexagon + centre"
    } else {
        "19-point triangular patch"
    };
    (name, x)
}

fn tables() {
    let (m, constraints) = (model(), free());
    for n in [7, 19] {
        let settings = ConnectivitySettings::default();
        let report = maximize_connectivity(&m, n, &constraints, &settings).unwrap();
        print_methods(n, &report);
    }
    println!("\nOne SDP (the step at the best lattice patch, radius 0.1), and one random start:\n");
    println!(
        "| n | PSD block | one SDP (s) | random start: iterations | SDPs | time (s) | s per SDP | λ₂ start → end |"
    );
    println!("|---|---|---|---|---|---|---|---|");
    for n in [7, 19, 37, 61] {
        let patch = &lattice_patches(&m, n, &constraints, 1).unwrap()[0];
        let clock = Instant::now();
        let step = connectivity_step(&m, &patch.formation, &constraints, 0.1).unwrap();
        let one_sdp = clock.elapsed().as_secs_f64();
        assert!(step.predicted_connectivity.is_finite());
        if n > 37 {
            println!(
                "| {n} | {0}×{0} | {one_sdp:.3} | – | – | – | – | – |",
                n - 1
            );
            continue;
        }
        let report = maximize_connectivity(&m, n, &constraints, &one_random_start()).unwrap();
        let run = &report.runs[0];
        println!(
            "| {n} | {0}×{0} | {one_sdp:.3} | {1} | {2} | {3:.2} | {4:.3} | {5:.4} → {6:.4} |",
            n - 1,
            run.iterations,
            run.sdps,
            run.time_s,
            run.time_s / run.sdps as f64,
            run.start_connectivity,
            run.end_connectivity,
        );
    }
    let n = 37;
    let report =
        maximize_connectivity(&m, n, &constraints, &ConnectivitySettings::default()).unwrap();
    print_methods(n, &report);
    sweep(Metric::L2, 4..=14);
    sweep(Metric::L1, [5, 9, 12]);
    kinks();
}

/// Under ℓ1, 8 random starts (no lattice start) with Kim and Mesbahi's linearization and
/// with the exact model of the kinks.
fn kinks() {
    println!("\nℓ1, c = 1, spacing 1, 8 random starts, no lattice start:\n");
    println!(
        "| d | n | linearization: best λ₂ | mean | iterations | kink model: best λ₂ | mean | iterations | best lattice |"
    );
    println!("|---|---|---|---|---|---|---|---|---|");
    for d in [2, 3] {
        for n in [6, 9, 12] {
            let m = NetworkModel::new(d, 1.0, Metric::L1).unwrap();
            let mut row = format!("| {d} | {n} |");
            let mut lattice = 0.0;
            for kink in [false, true] {
                let settings = ConnectivitySettings::default()
                    .with_random_starts(8)
                    .unwrap()
                    .with_lattice_start(false)
                    .with_lbfgs_comparison(false)
                    .with_l1_kink_model(kink);
                let r = maximize_connectivity(&m, n, &free(), &settings).unwrap();
                let mean =
                    r.runs.iter().map(|u| u.end_connectivity).sum::<f64>() / r.runs.len() as f64;
                let iterations: usize = r.runs.iter().map(|u| u.iterations).sum();
                row += &format!(
                    " {:.4} | {mean:.4} | {iterations} |",
                    r.algebraic_connectivity
                );
                lattice = r.lattice.as_ref().unwrap().algebraic_connectivity;
            }
            println!("{row} {lattice:.4} |");
        }
    }
}

/// The default design for several n: the best result against the best lattice patch and
/// L-BFGS, and the best result of the random starts alone.
fn sweep(metric: Metric, ns: impl IntoIterator<Item = usize>) {
    let m = NetworkModel::new(2, 1.0, metric).unwrap();
    println!(
        "\nDefault settings, {}, 2-D, c = 1, spacing 1:\n",
        metric.name()
    );
    println!(
        "| n | SDP λ₂ (best start) | best lattice | SDP − lattice | L-BFGS λ₂ | SDP, best random start | L-BFGS, best random start | wall-clock (s) |"
    );
    println!("|---|---|---|---|---|---|---|---|");
    for n in ns {
        let r = maximize_connectivity(&m, n, &free(), &ConnectivitySettings::default()).unwrap();
        let lattice = r.lattice.as_ref().unwrap();
        let lbfgs = r.lbfgs.as_ref().unwrap();
        let random = r.runs.iter().filter(|u| u.start > 0);
        let sdp_random = random
            .clone()
            .map(|u| u.end_connectivity)
            .fold(0.0, f64::max);
        let lbfgs_random = random
            .filter_map(|u| u.lbfgs.as_ref())
            .filter(|l| l.feasible)
            .map(|l| l.algebraic_connectivity)
            .fold(0.0, f64::max);
        println!(
            "| {n} | {:.6} ({}) | {:.6} ({}) | {:.2e} | {:.6} | {:.6} | {:.6} | {:.2} |",
            r.algebraic_connectivity,
            r.best_start,
            lattice.algebraic_connectivity,
            lattice.kind.name(),
            r.gain_over_lattice.unwrap(),
            lbfgs.algebraic_connectivity,
            sdp_random,
            lbfgs_random,
            r.time_s
        );
    }
}

fn print_methods(n: usize, report: &ConnectivityReport) {
    let sdp_time: f64 = report.runs.iter().map(|r| r.time_s).sum();
    let lattice = report.lattice.as_ref().unwrap();
    let lbfgs = report.lbfgs.as_ref().unwrap();
    let lbfgs_min = Formation::from_rows(&lbfgs.formation)
        .unwrap()
        .min_distance(Metric::L2)
        .0;
    let lattice_min = Formation::from_rows(&lattice.formation)
        .unwrap()
        .min_distance(Metric::L2)
        .0;
    println!(
        "\n{n} robots, spacing 1, c = 1, ℓ2, 2-D, default settings ({} starts; wall-clock {:.2} s):\n",
        report.runs.len(),
        report.time_s
    );
    println!("| method | λ₂ | min distance | time (s) |");
    println!("|---|---|---|---|");
    println!(
        "| SDP (Kim–Mesbahi), best of {} starts (from start {}) | {:.10} | {:.12} | {:.3} (sum over starts) |",
        report.runs.len(),
        report.best_start,
        report.algebraic_connectivity,
        report.min_distance,
        sdp_time
    );
    println!(
        "| L-BFGS on the soft-min, same starts (best: start {}, feasible: {}) | {:.10} | {:.12} | {:.3} (sum over starts) |",
        lbfgs.best_start, lbfgs.feasible, lbfgs.algebraic_connectivity, lbfgs_min, lbfgs.time_s
    );
    println!(
        "| best lattice patch ({}, of {} distinct) | {:.10} | {:.12} | {:.3} |",
        lattice.kind.name(),
        lattice.candidates,
        lattice.algebraic_connectivity,
        lattice_min,
        lattice.time_s
    );
    if n == 7 || n == 19 {
        let (name, x) = reference(n);
        let clock = Instant::now();
        let f = Formation::new(2, x).unwrap();
        let lambda = spectral_design::design::connectivity::algebraic_connectivity(&model(), &f);
        let t = clock.elapsed().as_secs_f64();
        println!(
            "| {name} | {lambda:.10} | {:.12} | {t:.6} |",
            f.min_distance(Metric::L2).0
        );
    }
    println!("\nPer start (SDP | L-BFGS):\n");
    println!(
        "| start | origin | λ₂ start | SDP λ₂ end | iterations | SDPs | failed | repairs | stop | SDP time (s) | L-BFGS λ₂ | L-BFGS time (s) |"
    );
    println!("|---|---|---|---|---|---|---|---|---|---|---|---|");
    for r in &report.runs {
        let lb = r.lbfgs.as_ref().unwrap();
        println!(
            "| {} | {:?} | {:.6} | {:.10} | {} | {} | {} | {} | {:?} | {:.3} | {:.10} | {:.3} |",
            r.start,
            r.origin,
            r.start_connectivity,
            r.end_connectivity,
            r.iterations,
            r.sdps,
            r.solver_failures,
            r.repairs,
            r.stop,
            r.time_s,
            lb.algebraic_connectivity,
            lb.time_s
        );
    }
}
