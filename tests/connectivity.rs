//! The algebraic-connectivity designer: its step against finite differences, its results
//! against the constraints and against lattice formations computed here independently,
//! and its errors.

use nalgebra::DMatrix;
use rand::{Rng, SeedableRng};
use spectral_design::design::connectivity::{
    ConnectivityError, ConnectivityReport, ConnectivitySettings, LatticeKind, MAX_ROBOTS,
    StartOrigin, StopReason, algebraic_connectivity, connectivity_step, lattice_patches,
    maximize_connectivity,
};
use spectral_design::{Constraints, Formation, Metric, NetworkMatrix, NetworkModel, Workspace};

/// The weighted Laplacian of stacked points, built here from the definition.
fn laplacian(x: &[f64], d: usize, c: f64, metric: Metric) -> DMatrix<f64> {
    let n = x.len() / d;
    let mut l = DMatrix::zeros(n, n);
    for i in 0..n {
        for j in 0..n {
            if i != j {
                let w =
                    (-c * metric.distance(&x[i * d..(i + 1) * d], &x[j * d..(j + 1) * d])).exp();
                l[(i, j)] = -w;
                l[(i, i)] += w;
            }
        }
    }
    l
}

/// The ascending eigenvalues of a symmetric matrix (nalgebra directly).
fn eigenvalues(m: &DMatrix<f64>) -> Vec<f64> {
    let mut v: Vec<f64> = m
        .clone()
        .symmetric_eigen()
        .eigenvalues
        .iter()
        .copied()
        .collect();
    v.sort_by(f64::total_cmp);
    v
}

fn lambda2(x: &[f64], d: usize, c: f64, metric: Metric) -> f64 {
    eigenvalues(&laplacian(x, d, c, metric))[1]
}

/// The hexagon of unit side and its centre.
fn hexagon_and_centre() -> Vec<f64> {
    let mut x = vec![0.0, 0.0];
    for k in 0..6 {
        let a = std::f64::consts::PI / 3.0 * k as f64;
        x.extend([a.cos(), a.sin()]);
    }
    x
}

/// The 19-point triangular patch: the points `i·(1, 0) + j·(½, √3/2)` with
/// `|i|, |j|, |i + j| ≤ 2`, a hexagon of side 2 with its inner points.
fn nineteen_patch() -> Vec<f64> {
    let h = 3f64.sqrt() / 2.0;
    let mut x = Vec::new();
    for i in -2i32..=2 {
        for j in -2i32..=2 {
            if (i + j).abs() <= 2 {
                x.extend([i as f64 + 0.5 * j as f64, h * j as f64]);
            }
        }
    }
    assert_eq!(x.len(), 38);
    x
}

/// Whether the report's formation meets the constraints, checked here from its rows.
fn assert_feasible(report: &ConnectivityReport, metric: Metric, constraints: &Constraints) {
    let rows = &report.formation;
    for i in 0..rows.len() {
        for j in (i + 1)..rows.len() {
            let dist = metric.distance(&rows[i], &rows[j]);
            assert!(
                dist >= constraints.spacing,
                "robots {i} and {j} at {dist} < {}",
                constraints.spacing
            );
        }
        if let Some(w) = &constraints.workspace {
            for (r, v) in rows[i].iter().enumerate() {
                assert!(
                    (w.min[r]..=w.max[r]).contains(v),
                    "robot {i} coordinate {r} = {v} outside [{}, {}]",
                    w.min[r],
                    w.max[r]
                );
            }
        }
    }
    assert_eq!(report.violation, 0.0);
}

fn model(d: usize, c: f64, metric: Metric) -> NetworkModel {
    NetworkModel::new(d, c, metric).unwrap()
}

fn free(spacing: f64) -> Constraints {
    Constraints {
        spacing,
        workspace: None,
    }
}

/// The SDP's predicted `λ_2` is the smallest nonzero eigenvalue of the linearization
/// `L(x) + Σ_k δ_k ∂L/∂x_k`, here with `∂L/∂x_k` from central differences of the
/// Laplacian; the SDP's value agrees with it; and the exact `λ_2(x + δ)` departs from the
/// prediction at second order in the step.
#[test]
fn the_step_predicts_what_the_linearization_gives() {
    let (c, metric) = (0.9, Metric::L2);
    let m = model(2, c, metric);
    // A generic formation (a simple λ_2) with every pair well beyond the spacing, so
    // that only the trust region limits the step.
    let x = vec![0.0, 0.0, 1.7, 0.2, 0.6, 1.5, -1.1, 0.9, 0.3, -1.4];
    let f = Formation::new(2, x.clone()).unwrap();
    let constraints = free(0.5);
    let h = 1e-6;
    let derivatives: Vec<DMatrix<f64>> = (0..x.len())
        .map(|k| {
            let (mut xp, mut xm) = (x.clone(), x.clone());
            xp[k] += h;
            xm[k] -= h;
            (laplacian(&xp, 2, c, metric) - laplacian(&xm, 2, c, metric)) / (2.0 * h)
        })
        .collect();
    let l0 = laplacian(&x, 2, c, metric);
    let base = lambda2(&x, 2, c, metric);
    let mut misfit = Vec::new();
    for radius in [1e-2, 1e-3] {
        let step = connectivity_step(&m, &f, &constraints, radius).unwrap();
        assert!((step.connectivity - base).abs() < 1e-13);
        assert!(step.step.iter().all(|v| v.abs() <= radius * (1.0 + 1e-8)));
        let mut linear = l0.clone();
        for (dk, lk) in step.step.iter().zip(&derivatives) {
            linear += lk * *dk;
        }
        // The linear model keeps the zero row sums, so its λ_1 is 0 and λ_2 is second.
        let fd_prediction = eigenvalues(&linear)[1];
        assert!(
            (fd_prediction - step.predicted_connectivity).abs() < 1e-9,
            "finite differences {fd_prediction} vs the step's {}",
            step.predicted_connectivity
        );
        let gain = step.predicted_connectivity - base;
        assert!(gain > 0.0);
        assert!((step.sdp_value - step.predicted_connectivity).abs() < 1e-7 * base);
        let moved: Vec<f64> = x.iter().zip(&step.step).map(|(a, b)| a + b).collect();
        let actual = lambda2(&moved, 2, c, metric) - base;
        misfit.push(((actual - gain) / gain).abs());
        println!("radius {radius:e}: predicted gain {gain:e}, actual {actual:e}");
    }
    // Relative misfit is first order in the radius: ten times smaller radius, about ten
    // times smaller relative misfit (here, at least five).
    assert!(misfit[0] < 0.1, "{misfit:?}");
    assert!(misfit[1] < misfit[0] / 5.0, "{misfit:?}");
}

/// Random cases of every dimension and metric, with and without a workspace: the
/// formation returned meets the constraints exactly, its reported `λ_2` and spectrum are
/// its own, and a formation the L-BFGS comparison calls feasible is.
#[test]
fn results_never_violate_the_constraints() {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(2024);
    let settings = ConnectivitySettings::default()
        .with_random_starts(2)
        .unwrap()
        .with_max_iterations(60)
        .unwrap();
    let mut cases = 0;
    for d in 1..=3 {
        for metric in [Metric::L1, Metric::L2] {
            for boxed in [false, true] {
                let n = rng.random_range(4..=12);
                let c = 0.5 + 1.5 * rng.random::<f64>();
                let spacing = 0.3 + rng.random::<f64>();
                let workspace = boxed.then(|| {
                    // Room for a lattice patch and some slack: ⌈n^{1/d}⌉ spacings a side.
                    let side = spacing * (n as f64).powf(1.0 / d as f64).ceil();
                    let lo: Vec<f64> = (0..d).map(|_| rng.random::<f64>() - 0.5).collect();
                    Workspace::new(lo.clone(), lo.iter().map(|v| v + side).collect()).unwrap()
                });
                let constraints = Constraints { spacing, workspace };
                let m = model(d, c, metric);
                // The ℓ1 kink model in the boxed cases (no effect under ℓ2).
                let settings = settings.clone().with_l1_kink_model(boxed);
                let report = maximize_connectivity(&m, n, &constraints, &settings)
                    .unwrap_or_else(|e| panic!("d {d} {metric:?} n {n} boxed {boxed}: {e}"));
                assert_eq!(report.formation.len(), n);
                assert_feasible(&report, metric, &constraints);
                let x = report.formation.concat();
                let l = laplacian(&x, d, c, metric);
                let eigs = eigenvalues(&l);
                assert!((eigs[1] - report.algebraic_connectivity).abs() < 1e-12 * eigs[n - 1]);
                for (a, b) in eigs.iter().zip(&report.eigenvalues) {
                    assert!((a - b).abs() < 1e-12 * eigs[n - 1]);
                }
                assert!(report.algebraic_connectivity >= report.start_connectivity);
                let best_lattice = report
                    .lattice
                    .as_ref()
                    .map_or(0.0, |l| l.algebraic_connectivity);
                assert!(report.algebraic_connectivity >= best_lattice);
                let lbfgs = report
                    .lbfgs
                    .as_ref()
                    .expect("the comparison runs by default");
                if lbfgs.feasible {
                    let f = Formation::from_rows(&lbfgs.formation).unwrap();
                    assert_eq!(constraints.violation(&f, metric), 0.0);
                }
                cases += 1;
            }
        }
    }
    assert_eq!(cases, 12);
}

/// Seven robots at spacing 1 (c = 1, ℓ2, 2-D): at least the hexagon and its centre, with
/// no workspace and in a box the hexagon fits.
#[test]
fn seven_robots_reach_the_hexagon_and_its_centre() {
    let hexagon = lambda2(&hexagon_and_centre(), 2, 1.0, Metric::L2);
    let m = model(2, 1.0, Metric::L2);
    let settings = ConnectivitySettings::default();
    for workspace in [
        None,
        Some(Workspace::new(vec![0.0, 0.0], vec![2.5, 2.5]).unwrap()),
    ] {
        let constraints = Constraints {
            spacing: 1.0,
            workspace,
        };
        let report = maximize_connectivity(&m, 7, &constraints, &settings).unwrap();
        assert_feasible(&report, Metric::L2, &constraints);
        // The hexagon is a local maximum (random starts climb to it), so the designer
        // matches it: the two values are one number computed twice, equal to rounding.
        assert!(
            report.algebraic_connectivity >= hexagon * (1.0 - 1e-12),
            "{} < hexagon {hexagon}",
            report.algebraic_connectivity
        );
        assert!(report.algebraic_connectivity <= 7.0);
    }
}

/// Nineteen robots at spacing 1: at least the 19-point triangular patch.
#[test]
fn nineteen_robots_reach_the_triangular_patch() {
    let patch = lambda2(&nineteen_patch(), 2, 1.0, Metric::L2);
    let m = model(2, 1.0, Metric::L2);
    let settings = ConnectivitySettings::default()
        .with_random_starts(1)
        .unwrap()
        .with_lbfgs_comparison(false);
    let report = maximize_connectivity(&m, 19, &free(1.0), &settings).unwrap();
    assert_feasible(&report, Metric::L2, &free(1.0));
    assert!(
        report.algebraic_connectivity >= patch * (1.0 - 1e-12),
        "{} < patch {patch}",
        report.algebraic_connectivity
    );
}

/// From random starts alone the search climbs far above where it starts; in 1-D it
/// reaches the equally spaced line, which is the global maximum there: with the robots
/// in order, pair (i, j) is at least |i − j| spacings apart, with equality on the line,
/// and λ_2 does not decrease when a weight grows (L grows in the PSD order).
#[test]
fn random_starts_climb_to_the_line_in_one_dimension() {
    let n = 6;
    let line: Vec<f64> = (0..n).map(|i| i as f64).collect();
    let best = lambda2(&line, 1, 1.0, Metric::L2);
    let m = model(1, 1.0, Metric::L2);
    let settings = ConnectivitySettings::default()
        .with_lattice_start(false)
        .with_random_starts(3)
        .unwrap()
        .with_lbfgs_comparison(false);
    let report = maximize_connectivity(&m, n, &free(1.0), &settings).unwrap();
    assert!(report.runs.iter().all(|r| r.origin == StartOrigin::Random));
    assert!(report.gain_over_start > 0.5 * report.start_connectivity);
    // The search keeps every pair 1e-9 spacings beyond the spacing, which costs λ_2 a
    // relative 1e-9 or so; its stopping rule leaves the predicted gain below 1e-9 λ_2.
    assert!(
        report.algebraic_connectivity >= best * (1.0 - 1e-8),
        "{} vs the line's {best}",
        report.algebraic_connectivity
    );
    assert!(report.algebraic_connectivity <= best * (1.0 + 1e-12));
}

/// Every lattice patch has n points at the spacing or more, inside the workspace; the
/// 1-D patch is the equally spaced line; and the best patches of 7 and 19 robots are the
/// hexagon with its centre and the 19-point patch.
#[test]
fn lattice_patches_meet_the_spacing() {
    for (d, metric, n, spacing, workspace) in [
        (1, Metric::L2, 5, 0.7, None),
        (2, Metric::L2, 7, 1.0, None),
        (2, Metric::L1, 10, 1.3, None),
        (
            2,
            Metric::L2,
            9,
            1.0,
            Some((vec![0.0, 0.0], vec![2.0, 2.0])),
        ),
        (
            2,
            Metric::L1,
            8,
            0.5,
            Some((vec![-1.0, 0.0], vec![0.5, 1.2])),
        ),
        (3, Metric::L2, 12, 1.0, None),
        (3, Metric::L1, 9, 2.0, Some((vec![0.0; 3], vec![4.0; 3]))),
    ] {
        let constraints = Constraints {
            spacing,
            workspace: workspace.map(|(lo, hi)| Workspace::new(lo, hi).unwrap()),
        };
        let m = model(d, 1.0, metric);
        let patches = lattice_patches(&m, n, &constraints, 3).unwrap();
        assert!(!patches.is_empty(), "d {d} {metric:?} n {n}");
        for p in &patches {
            assert_eq!(p.formation.n(), n);
            assert!(LatticeKind::for_dim(d).contains(&p.kind));
            assert!(p.formation.min_distance(metric).0 >= spacing);
            assert_eq!(constraints.violation(&p.formation, metric), 0.0);
            let own = lambda2(p.formation.coords(), d, 1.0, metric);
            assert!((own - p.algebraic_connectivity).abs() < 1e-12 * n as f64);
            assert!(
                (algebraic_connectivity(&m, &p.formation) - p.algebraic_connectivity).abs()
                    < 1e-12 * n as f64
            );
        }
        for pair in patches.windows(2) {
            assert!(pair[0].algebraic_connectivity >= pair[1].algebraic_connectivity);
        }
        if d == 1 {
            let line: Vec<f64> = (0..n).map(|i| spacing * i as f64).collect();
            let want = lambda2(&line, 1, 1.0, metric);
            assert!((patches[0].algebraic_connectivity - want).abs() < 1e-12);
        }
    }
    let m = model(2, 1.0, Metric::L2);
    let hexagon = lambda2(&hexagon_and_centre(), 2, 1.0, Metric::L2);
    let seven = lattice_patches(&m, 7, &free(1.0), 1).unwrap();
    assert_eq!(seven[0].kind, LatticeKind::Triangular);
    assert!((seven[0].algebraic_connectivity - hexagon).abs() < 1e-12);
    let patch = lambda2(&nineteen_patch(), 2, 1.0, Metric::L2);
    let nineteen = lattice_patches(&m, 19, &free(1.0), 1).unwrap();
    assert!((nineteen[0].algebraic_connectivity - patch).abs() < 1e-12);
    // A box too small for any patch of 9 robots at spacing 1 but large enough for the
    // packing bound: no patch, and no error.
    let tight = Constraints {
        spacing: 1.0,
        workspace: Some(Workspace::new(vec![0.0, 0.0], vec![1.9, 1.9]).unwrap()),
    };
    assert!(lattice_patches(&m, 9, &tight, 1).unwrap().is_empty());
}

/// The report's pieces agree with each other and serialize.
#[test]
fn the_report_is_consistent() {
    let m = model(2, 1.0, Metric::L2);
    let constraints = Constraints {
        spacing: 1.0,
        workspace: Some(Workspace::new(vec![0.0, 0.0], vec![1.5, 3.0]).unwrap()),
    };
    let settings = ConnectivitySettings::default()
        .with_random_starts(2)
        .unwrap()
        .with_seed(5);
    let report = maximize_connectivity(&m, 6, &constraints, &settings).unwrap();
    assert_feasible(&report, Metric::L2, &constraints);
    let lattice = report.lattice.as_ref().unwrap();
    assert_eq!(
        report.gain_over_lattice,
        Some(report.algebraic_connectivity - lattice.algebraic_connectivity)
    );
    assert_eq!(
        report.gain_over_start,
        report.algebraic_connectivity - report.start_connectivity
    );
    assert_eq!(report.runs.len(), 3);
    assert_eq!(report.runs[0].origin, StartOrigin::Lattice);
    assert_eq!(
        report.start_connectivity,
        report.runs[report.best_start].start_connectivity
    );
    for run in &report.runs {
        assert!(run.end_connectivity >= run.start_connectivity);
        let jammed = usize::from(run.stop == StopReason::Jammed);
        assert_eq!(run.sdps + run.solver_failures + jammed, run.iterations);
        assert!(run.lbfgs.is_some());
    }
    let active = &report.active_constraints;
    let rows = &report.formation;
    for i in 0..rows.len() {
        for j in (i + 1)..rows.len() {
            let at_spacing = Metric::L2.distance(&rows[i], &rows[j]) <= 1.0 + active.tolerance;
            assert_eq!(active.pairs.contains(&[i, j]), at_spacing);
        }
    }
    // The box is narrower than two spacings, so robots sit on its faces.
    assert!(!active.faces.is_empty());
    let json = serde_json::to_value(&report).unwrap();
    for key in [
        "algebraic_connectivity",
        "formation",
        "eigenvalues",
        "active_constraints",
        "start_connectivity",
        "gain_over_start",
        "lattice",
        "gain_over_lattice",
        "lbfgs",
        "runs",
        "min_distance",
        "violation",
        "time_s",
    ] {
        assert!(json.get(key).is_some(), "{key}");
    }
    // The model's matrix is not consulted: the Laplacian is always used.
    let laplacian_model = m.with_matrix(NetworkMatrix::Laplacian);
    let again = maximize_connectivity(&laplacian_model, 6, &constraints, &settings).unwrap();
    assert_eq!(again.formation, report.formation);
}

#[test]
fn bad_inputs_and_settings_are_errors() {
    let m = model(2, 1.0, Metric::L2);
    let settings = ConnectivitySettings::default();
    for spacing in [0.0, -1.0, f64::NAN, f64::INFINITY] {
        let err = maximize_connectivity(&m, 5, &free(spacing), &settings).unwrap_err();
        assert!(matches!(err, ConnectivityError::NoSpacing(_)), "{err}");
        assert!(err.to_string().contains("spacing must be"));
    }
    assert!(matches!(
        maximize_connectivity(&m, 1, &free(1.0), &settings),
        Err(ConnectivityError::TooFewRobots(1))
    ));
    assert!(matches!(
        maximize_connectivity(&m, MAX_ROBOTS + 1, &free(1.0), &settings),
        Err(ConnectivityError::TooManyRobots { .. })
    ));
    let packed = Constraints {
        spacing: 1.0,
        workspace: Some(Workspace::new(vec![0.0, 0.0], vec![1.0, 1.0]).unwrap()),
    };
    let err = maximize_connectivity(&m, 10, &packed, &settings).unwrap_err();
    assert!(
        matches!(err, ConnectivityError::Infeasible { n: 10, .. }),
        "{err}"
    );
    // 12 robots pass the packing bound in a 2.2 × 2.2 box, but need a side of about 2.6:
    // no lattice patch fits and no random start can be placed.
    let crowded = Constraints {
        spacing: 1.0,
        workspace: Some(Workspace::new(vec![0.0, 0.0], vec![2.2, 2.2]).unwrap()),
    };
    let err = maximize_connectivity(&m, 12, &crowded, &settings).unwrap_err();
    assert!(
        matches!(err, ConnectivityError::NoFeasibleStart { n: 12, .. }),
        "{err}"
    );
    let wrong_dim = Constraints {
        spacing: 1.0,
        workspace: Some(Workspace::new(vec![0.0; 3], vec![5.0; 3]).unwrap()),
    };
    assert!(matches!(
        maximize_connectivity(&m, 4, &wrong_dim, &settings),
        Err(ConnectivityError::Dimension {
            got: 3,
            expected: 2,
            ..
        })
    ));
    assert!(matches!(
        maximize_connectivity(&model(2, 1e3, Metric::L2), 4, &free(1.0), &settings),
        Err(ConnectivityError::Scale(_))
    ));
    assert!(matches!(
        maximize_connectivity(&model(2, 1e-7, Metric::L2), 4, &free(1.0), &settings),
        Err(ConnectivityError::Scale(_))
    ));
    let no_starts = settings
        .clone()
        .with_lattice_start(false)
        .with_random_starts(0)
        .unwrap();
    assert!(matches!(
        maximize_connectivity(&m, 4, &free(1.0), &no_starts),
        Err(ConnectivityError::Setting(_))
    ));
    assert!(settings.clone().with_max_iterations(0).is_err());
    assert!(settings.clone().with_random_starts(10_001).is_err());
    for tolerance in [0.0, -1e-9, f64::NAN, 0.5] {
        assert!(settings.clone().with_gain_tolerance(tolerance).is_err());
    }
    let f = Formation::new(2, vec![0.0, 0.0, 2.0, 0.0]).unwrap();
    assert!(matches!(
        connectivity_step(&m, &f, &free(1.0), 0.0),
        Err(ConnectivityError::Setting(_))
    ));
    assert!(matches!(
        connectivity_step(&model(3, 1.0, Metric::L2), &f, &free(1.0), 0.1),
        Err(ConnectivityError::Dimension {
            got: 2,
            expected: 3,
            ..
        })
    ));
}
