//! The decentralized controller at scale: one control step (positions, `s − 1` rounds of
//! walk rows, `K` consensus rounds, the local gradient) for n = 50, 200 and 1000 robots at
//! a fixed density, with the messages, bytes, neighbourhood and compute per robot
//! (`cargo bench -p benches --bench decentralized`; docs/decentralized.md has the numbers).
//!
//! Robots are uniform in a √(n/10) square (the paper's density, as `benches/scale.rs`),
//! c = 1, ℓ2, range R = 1, s = 4, K = 20. The target is another formation of the same
//! kind, so the cost is of the same size at every n. Compute per robot is the wall time
//! of the step divided by n, with the robots' work on the rayon pool
//! (`DECENTRALIZED_BENCH_THREADS`, default one thread per core), median of 5;
//! `DECENTRALIZED_BENCH_SIZES=50,200` chooses the sizes.

use std::time::Instant;

use rand::{Rng, SeedableRng};
use spectral_design::Target;
use spectral_design::control::decentralized::{DecentralizedController, DecentralizedSettings};
use spectral_design::control::flow::{Controller, FlowSettings};
use spectral_design::design::TargetSpectrum;

fn formation(n: usize, seed: u64) -> Vec<Vec<f64>> {
    let side = (n as f64 / 10.0).sqrt();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    (0..n)
        .map(|_| vec![rng.random_range(0.0..side), rng.random_range(0.0..side)])
        .collect()
}

fn main() {
    if let Ok(t) = std::env::var("DECENTRALIZED_BENCH_THREADS") {
        let t: usize = t.parse().expect("a thread count");
        rayon::ThreadPoolBuilder::new()
            .num_threads(t)
            .build_global()
            .expect("a pool");
    }
    let sizes: Vec<usize> = std::env::var("DECENTRALIZED_BENCH_SIZES")
        .map(|s| {
            s.split(',')
                .map(|v| v.trim().parse().expect("a size"))
                .collect()
        })
        .unwrap_or_else(|_| vec![50, 200, 1000]);
    println!(
        "| n | degree (max) | neighbourhood held (max, robots) | messages / robot / step | bytes / robot / step (mean, max) | compute / robot / step | consensus error |"
    );
    println!("|---|---|---|---|---|---|---|");
    for n in sizes {
        let target = Target::from_json(
            &serde_json::json!({"name": format!("{n} robots"), "dim": 2, "c": 1, "metric": "l2",
                                "range": 1.0, "formation": formation(n, 1)})
            .to_string(),
        )
        .expect("a target");
        let spectrum = TargetSpectrum::resolve(&target);
        let controller = Controller::new(
            &target,
            &spectrum,
            FlowSettings::default().with_moments(4).expect("s = 4"),
        )
        .expect("a controller");
        let robots = DecentralizedController::new(&controller, DecentralizedSettings::default())
            .expect("a decentralized controller");
        let x: Vec<f64> = formation(n, 2).concat();
        let mut times = Vec::new();
        let mut summary = None;
        for _ in 0..5 {
            let clock = Instant::now();
            let (_, s) = robots.control_step(&x);
            times.push(clock.elapsed().as_secs_f64());
            summary = Some(s);
        }
        times.sort_by(f64::total_cmp);
        let s = summary.expect("ran");
        println!(
            "| {n} | {} | {} | {:.1} | {:.0}, {} | {:.1} µs | {:.1e}{} |",
            s.max_degree,
            s.largest_neighbourhood,
            s.messages_per_robot,
            s.bytes_per_robot,
            s.max_bytes,
            1e6 * times[2] / n as f64,
            s.consensus_error,
            if s.connected { "" } else { " (disconnected)" }
        );
    }
}
