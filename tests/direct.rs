//! Design-then-go: the assignment is optimal for the sum of squared travel (brute force
//! over every relabelling for n ≤ 7) and keeps the order on a line, the alignment keeps the spectrum and the workspace, and the robots arrive.

mod common;

use common::*;
use rand::{Rng, SeedableRng};
use spectral_design::control::direct::{align, assign, drive};
use spectral_design::model::network::Metric;
use spectral_design::{NetworkModel, Target, Workspace};

fn points(rng: &mut impl Rng, n: usize, d: usize, scale: f64) -> Vec<f64> {
    (0..n * d).map(|_| scale * rng.random::<f64>()).collect()
}

fn travel(x: &[f64], y: &[f64], d: usize, perm: &[usize]) -> f64 {
    perm.iter()
        .enumerate()
        .map(|(i, &j)| Metric::L2.distance(&x[i * d..(i + 1) * d], &y[j * d..(j + 1) * d]))
        .sum()
}

/// The objective the assignment minimises: the sum of squared travel.
fn squared(x: &[f64], y: &[f64], d: usize, perm: &[usize]) -> f64 {
    perm.iter()
        .enumerate()
        .map(|(i, &j)| {
            Metric::L2
                .distance(&x[i * d..(i + 1) * d], &y[j * d..(j + 1) * d])
                .powi(2)
        })
        .sum()
}

/// Every permutation of 0..n (Heap's algorithm).
fn permutations(n: usize) -> Vec<Vec<usize>> {
    fn heap(k: usize, a: &mut Vec<usize>, out: &mut Vec<Vec<usize>>) {
        if k <= 1 {
            out.push(a.clone());
            return;
        }
        for i in 0..k - 1 {
            heap(k - 1, a, out);
            let j = if k.is_multiple_of(2) { i } else { 0 };
            a.swap(j, k - 1);
        }
        heap(k - 1, a, out);
    }
    let mut out = Vec::new();
    heap(n, &mut (0..n).collect(), &mut out);
    out
}

fn brute_force(x: &[f64], y: &[f64], d: usize) -> f64 {
    permutations(x.len() / d)
        .iter()
        .map(|p| squared(x, y, d, p))
        .fold(f64::INFINITY, f64::min)
}

#[test]
fn assignment_matches_brute_force_for_n_up_to_7() {
    assert_eq!(permutations(5).len(), 120);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
    for n in 2..=7 {
        for d in 1..=3 {
            for _ in 0..12 {
                let x = points(&mut rng, n, d, 1.0);
                let y = points(&mut rng, n, d, 1.0);
                let (a, total) = assign(&x, &y, d);
                let mut seen = a.clone();
                seen.sort();
                assert_eq!(seen, (0..n).collect::<Vec<_>>(), "a permutation");
                assert!((total - travel(&x, &y, d, &a)).abs() < 1e-12);
                let (sum, best) = (squared(&x, &y, d, &a), brute_force(&x, &y, d));
                assert!(
                    sum <= best + 1e-9 * (1.0 + best),
                    "n = {n}, d = {d}: Hungarian {sum} > brute force {best}"
                );
                if d == 1 {
                    // On a line the order is kept, so no robot has to pass another.
                    let order = |v: &[f64], idx: &[usize]| {
                        let mut o: Vec<usize> = (0..n).collect();
                        o.sort_by(|&p, &q| v[idx[p]].total_cmp(&v[idx[q]]));
                        o
                    };
                    let identity: Vec<usize> = (0..n).collect();
                    assert_eq!(order(&x, &identity), order(&y, &a), "{x:?} → {y:?}");
                }
            }
        }
    }
}

#[test]
fn aligned_assignment_is_optimal_for_its_placement_and_keeps_the_spectrum() {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
    for (d, metric) in [
        (1, Metric::L2),
        (2, Metric::L2),
        (3, Metric::L2),
        (2, Metric::L1),
        (3, Metric::L1),
    ] {
        let model = NetworkModel::new(d, 1.0, metric).unwrap();
        for n in [3, 5, 7] {
            let design = points(&mut rng, n, d, 1.0);
            let robots = points(&mut rng, n, d, 2.0);
            let a = align(&model, None, &robots, &design);
            let goals: Vec<f64> = a.goals.concat();
            // The goals are the designed formation moved by an isometry of the metric.
            let l0 = spectral_design::model::spectrum::eigenvalues(&model.adjacency(&design));
            let l1 = spectral_design::model::spectrum::eigenvalues(&model.adjacency(&goals));
            for (u, v) in l0.iter().zip(&l1) {
                assert!((u - v).abs() < 1e-12, "{metric:?} d = {d}: {u} vs {v}");
            }
            let identity: Vec<usize> = (0..n).collect();
            let best = brute_force(&robots, &goals, d);
            let total = travel(&robots, &goals, d, &identity);
            assert!((total - a.total_travel).abs() < 1e-9);
            let sum = squared(&robots, &goals, d, &identity);
            assert!(sum <= best + 1e-9 * (1.0 + best), "{sum} vs {best}");
            // No worse than placing the design where it is, without moving it.
            let unmoved = brute_force(&robots, &design, d);
            assert!(sum <= unmoved + 1e-9, "{sum} vs unmoved {unmoved}");
        }
    }
}

#[test]
fn a_moved_copy_of_the_design_is_reached_without_travel() {
    // Rotate the hexagon by 40°, reflect it and relabel: the alignment undoes all three.
    let hex = Target::load(target("hex.json").as_ref()).unwrap();
    let design = match &hex.spec {
        spectral_design::model::target::Spec::Formation(f) => f.coords().to_vec(),
        _ => unreachable!(),
    };
    let (s, c) = 40f64.to_radians().sin_cos();
    let mut robots = Vec::new();
    for i in [3, 0, 6, 1, 5, 2, 4] {
        let (x, y) = (design[2 * i], -design[2 * i + 1]);
        robots.extend([c * x - s * y + 3.0, s * x + c * y - 1.0]);
    }
    let a = align(&hex.model, None, &robots, &design);
    assert!(a.total_travel < 1e-9, "travel {}", a.total_travel);
}

#[test]
fn goals_stay_inside_the_workspace_and_the_robots_arrive() {
    let t = Target::load(target("grid9-spaced.json").as_ref()).unwrap();
    let w: &Workspace = t.constraints.workspace.as_ref().unwrap();
    let spectrum = spectral_design::design::TargetSpectrum::of(&t).unwrap();
    let designer = spectral_design::design::Designer::new(
        &t,
        &spectrum,
        spectral_design::design::DesignSettings::default(),
    )
    .unwrap();
    let report = designer.run(&spectral_design::design::check_spectrum(&t, &spectrum));
    let design = report.formation.concat();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(2);
    let robots: Vec<f64> = (0..18).map(|_| -0.1 + 1.2 * rng.random::<f64>()).collect();
    let run = drive(
        &t.model,
        Some(w),
        &robots,
        &design,
        &spectrum.moments[..4],
        None,
        100.0,
        spectral_design::control::Integrator::Bdf,
    );
    for g in &run.report.alignment.goals {
        assert!(w.contains(g), "goal {g:?} outside the workspace");
    }
    assert!(
        run.report.motion.converged,
        "{}",
        run.report.motion.stop_reason
    );
    assert!(run.report.motion.outcome.max_eigenvalue_error.unwrap() < 1e-6);
    // Straight lines: each robot travels exactly the distance to its goal.
    let straight = run.report.alignment.total_travel;
    assert!((run.report.motion.path.total_path_length - straight).abs() < 1e-6 * (1.0 + straight));
}

/// Design-then-go arrives on the target's length scale `1/c`. Its stopping distance and
/// its speed at rest had an absolute length 1 in them: the hexagon scaled to c = 10⁸
/// stopped at an eigenvalue error of 1.4·10⁻³, and at c = 10¹² of 1.77, "every robot
/// within 7.4e-13 of its goal" on a formation 10⁻¹² wide.
#[test]
fn design_then_go_arrives_at_any_length_scale() {
    use spectral_design::control::Integrator;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
    let hexagon = hexagon();
    let start = points(&mut rng, 7, 2, 1.0);
    for c in [1e-6, 1.0, 1e4, 1e8, 1e12] {
        let model = NetworkModel::new(2, c, Metric::L2).unwrap();
        let goal: Vec<f64> = hexagon.iter().map(|v| v / c).collect();
        let x0: Vec<f64> = start.iter().map(|v| v / c).collect();
        let run = drive(
            &model,
            None,
            &x0,
            &goal,
            &[0.0],
            None,
            2000.0,
            Integrator::Bdf,
        );
        let m = &run.report.motion;
        assert!(m.converged, "c = {c}: {}", m.stop_reason);
        let error = m.outcome.max_eigenvalue_error.unwrap();
        assert!(error < 1e-9, "c = {c}: eigenvalue error {error:e}");
    }
}
