//! The offline designer (`spectral-design optimize`).

mod common;

use common::*;
use rand::{Rng, SeedableRng};
use spectral_design::design::{DesignSettings, Designer};
use spectral_design::design::{TargetSpectrum, Verdict, check};
use spectral_design::model::spectrum::eigenvalues;
use spectral_design::{Formation, Metric, Target};

fn design(t: &Target, starts: usize, seed: u64) -> spectral_design::design::DesignReport {
    let ts = TargetSpectrum::resolve(t);
    let settings = DesignSettings::default()
        .with_starts(starts)
        .unwrap()
        .with_seed(seed);
    Designer::new(t, &ts, settings).unwrap().run(&check(t))
}

/// 24 realizable targets built from random formations: n = 5..30, d = 1..3, both
/// metrics, every fourth (so every dimension) with spacing and workspace taken from the
/// generating formation.
fn random_targets() -> Vec<Target> {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(2024);
    (0..24)
        .map(|k| {
            let n = 5 + (k * 25) / 23;
            let d = 1 + k % 3;
            let metric = if k % 2 == 0 { Metric::L2 } else { Metric::L1 };
            let c = 0.5 + rng.random::<f64>() * 1.5;
            let side = (n as f64).powf(1.0 / d as f64) * 0.8;
            let x: Vec<f64> = (0..n * d).map(|_| rng.random::<f64>() * side).collect();
            let f = Formation::new(d, x).unwrap();
            let model = spectral_design::NetworkModel::new(d, c, metric).unwrap();
            let l = eigenvalues(&model.adjacency(f.coords()));
            let mut extra = String::new();
            if k % 4 == 0 {
                extra = own_constraints(&f, metric, 0.01);
            }
            let json = format!(
                r#"{{"name": "random {k}", "dim": {d}, "c": {c}, "metric": "{}", "eigenvalues": {l:?}{extra}}}"#,
                metric.name()
            );
            Target::from_json(&json).unwrap()
        })
        .collect()
}

#[test]
fn random_realizable_targets_are_solved_by_16_starts() {
    let mut failures = Vec::new();
    // One seed in CI: the rounds on a line made it slower (11 s), and with them seeds 1–4
    // all solve every target (`RANDOM_SEEDS=4` runs them).
    let seeds: u64 = std::env::var("RANDOM_SEEDS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(1);
    for seed in 1..=seeds {
        for t in random_targets() {
            let r = design(&t, 16, seed);
            let solved = r.max_error <= 1e-8 && r.violation <= 1e-9;
            // The verdict follows the certificate exactly.
            assert_eq!(
                r.verdict == Verdict::Realizable,
                solved,
                "{}",
                t.display_name()
            );
            if !solved {
                failures.push((
                    t.model.dim,
                    format!(
                        "seed {seed}, {}: n = {}, d = {}, c = {:.2}, error {:.2e}",
                        t.display_name(),
                        t.n,
                        t.model.dim,
                        t.model.c,
                        r.max_error
                    ),
                ));
            }
        }
    }
    // Every 2-D and 3-D target was always solved. On the eight 1-D targets one round of
    // 16 starts missed 11 of 32 runs over seeds 1–4, all with n ≥ 14; with the rounds on
    // a line (LINE_ROUNDS) seeds 1–4 solve all 96 (docs/optimizer.md).
    assert!(failures.is_empty(), "{failures:#?}");
}

#[test]
fn a_spaced_design_is_polished_to_full_precision() {
    // 30 robots, a sparse Laplacian spectrum (c ≈ 4) and a spacing that does not bind at
    // the solution, from a random sweep. L-BFGS brings the starts to residuals of
    // 10⁻⁷–10⁻³, and the constrained Gauss–Newton polish must take them the rest of the
    // way. Its QP used to be solved unscaled, where Clarabel's absolute tolerances made
    // any small step "optimal": 0 of 16 starts succeeded (best 4.1e-7), against 1 of 16
    // for the same target without the spacing (where the polish is an SVD step).
    let t = Target::from_json(
        r#"{"name": "gen6 s61 t28", "dim": 2, "c": 3.993, "metric": "l2", "matrix": "laplacian",
            "eigenvalues": [1.3392173231241726e-17, 0.00509810457459207, 0.01069915200426363,
            0.01647303699185803, 0.03288921012703605, 0.044164056429173995, 0.045236942031657464,
            0.05851589927760213, 0.07326222874290834, 0.07555618166212182, 0.0793791221160319,
            0.1328296811306949, 0.13909967918833602, 0.1470395344044076, 0.15845822509106472,
            0.22193998100055343, 0.3246958155135652, 0.33703362485403826, 0.35737504420474697,
            0.3692996880850073, 0.45171015857993263, 0.5182450460124324, 0.696480104937973,
            0.7347144373604417, 0.7508802180822018, 0.8740629945176501, 0.9174893165289462,
            0.9240800567334194, 1.2571739463038165, 1.3284984673212648],
            "spacing": 0.10585}"#,
    )
    .unwrap();
    let report = design(&t, 16, 1);
    assert_eq!(
        report.verdict,
        Verdict::Realizable,
        "error {}, {} of 16 starts",
        report.max_error,
        report.successes
    );
    assert!(report.max_error < 1e-10, "error {}", report.max_error);
    assert!(report.min_distance >= 0.10585 * (1.0 - 1e-9));
    // Most starts end at a design, not one in sixteen.
    assert!(report.successes >= 8, "{} of 16 starts", report.successes);
}

#[test]
fn the_hexagon_spectrum_is_recovered() {
    let t = Target::load(target("hex.json").as_ref()).unwrap();
    let r = design(&t, 16, 7);
    assert!(r.max_error <= 1e-8, "{}", r.max_error);
    assert!(r.successes >= 1);
    let want = TargetSpectrum::of(&t).unwrap().eigenvalues.unwrap();
    for (a, b) in r.eigenvalues.iter().zip(&want) {
        assert!((a - b).abs() <= 1e-8);
    }
}

#[test]
fn most_single_hexagon_starts_succeed() {
    // Measured 193/200, 194/200 and 191/200 for seeds 1–3; the requirement is 90%.
    let t = Target::load(target("hex.json").as_ref()).unwrap();
    let r = design(&t, 100, 11);
    assert!(
        r.successes >= 90,
        "{} of 100 starts reached 1e-8",
        r.successes
    );
}

#[test]
fn rigid_motions_keep_the_found_spectrum() {
    for (file, metric) in [("hex.json", Metric::L2), ("cube-l1.json", Metric::L1)] {
        let t = Target::load(target(file).as_ref()).unwrap();
        let r = design(&t, 8, 3);
        let d = t.model.dim;
        let x: Vec<f64> = r.formation.concat();
        let base = eigenvalues(&t.model.adjacency(&x));
        let moved: Vec<f64> = match metric {
            // A rotation by 0.7 rad and a translation.
            Metric::L2 => x
                .chunks(d)
                .flat_map(|p| {
                    let (c, s) = (0.7f64.cos(), 0.7f64.sin());
                    vec![c * p[0] - s * p[1] + 3.0, s * p[0] + c * p[1] - 1.0]
                })
                .collect(),
            // A symmetry of the cube (swap axes, reflect one) and a translation.
            Metric::L1 => x
                .chunks(d)
                .flat_map(|p| vec![p[1] + 1.0, -p[0], p[2] - 2.0])
                .collect(),
        };
        let after = eigenvalues(&t.model.adjacency(&moved));
        for (a, b) in base.iter().zip(&after) {
            assert!((a - b).abs() < 1e-12, "{file}: {a} vs {b}");
        }
    }
}

#[test]
fn exported_formations_meet_spacing_and_workspace() {
    let dir = tempfile::tempdir().unwrap();
    for file in ["grid9-spaced.json", "line5-l1.json"] {
        let out = dir.path().join(file);
        let run_out = run(&[
            "optimize",
            &target(file),
            "--keep",
            "3",
            "--json",
            "--out",
            &out.to_string_lossy(),
        ]);
        assert!(
            run_out.status.success(),
            "{}",
            String::from_utf8_lossy(&run_out.stderr)
        );
        let v = json(&run_out);
        for key in [
            "verdict",
            "formation",
            "eigenvalues",
            "max_error",
            "error_measure",
            "min_distance",
            "starts",
            "successes",
            "time_s",
        ] {
            assert!(!v[key].is_null(), "{key}");
        }
        let t = Target::load(target(file).as_ref()).unwrap();
        let mut exported = vec![out.join("formation.json")];
        for k in 2..=3 {
            let p = out.join(format!("solution-{k}.json"));
            if p.exists() {
                exported.push(p);
            }
        }
        for p in exported {
            let back = Target::load(&p).unwrap();
            let spectral_design::model::target::Spec::Formation(f) = &back.spec else {
                panic!()
            };
            assert!(
                t.constraints.violation(f, t.model.metric) <= 1e-9,
                "{}",
                p.display()
            );
            assert!(f.min_distance(t.model.metric).0 >= t.constraints.spacing - 1e-9);
            let c = run(&["check", "--json", &p.to_string_lossy()]);
            assert_eq!(json(&c)["verdict"], "realizable", "{}", p.display());
        }
        for f in ["formation.csv", "formation.svg", "eigenvalues.svg"] {
            assert!(out.join(f).exists(), "{f}");
        }
    }
    // Run again into grid9's directory with --keep 1: the directory holds that run alone.
    // `solution-2.json` and `-3` of the run above had stayed beside the new formation.
    let out = dir.path().join("grid9-spaced.json");
    assert!(out.join("solution-2.json").exists());
    std::fs::write(out.join("notes.txt"), "the user's own").unwrap();
    let again = run(&[
        "optimize",
        &target("grid9-spaced.json"),
        "--out",
        &out.to_string_lossy(),
    ]);
    assert!(again.status.success());
    let mut left: Vec<String> = std::fs::read_dir(&out)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    left.sort();
    assert_eq!(
        left,
        [
            ".spectral-design-files",
            "eigenvalue_errors.svg",
            "eigenvalues.svg",
            "formation.csv",
            "formation.json",
            "formation.svg",
            "notes.txt",
        ],
    );
    // A run whose target is a file of the earlier run keeps it: the flow on
    // DIR/formation.json writes no formation.json, and had removed its own target.
    let own = out.join("formation.json");
    let flow = run(&[
        "flow",
        &own.to_string_lossy(),
        "--horizon",
        "5",
        "--out",
        &out.to_string_lossy(),
    ]);
    assert!(
        flow.status.success(),
        "{}",
        String::from_utf8_lossy(&flow.stderr)
    );
    assert!(own.exists(), "the flow removed its own target");
    assert!(
        !out.join("formation.csv").exists(),
        "an earlier run's file stayed"
    );
}

#[test]
fn unrealizable_targets_are_never_reported_realizable() {
    let dir = tempfile::tempdir().unwrap();
    for (name, json_text) in [
        (
            "negative.json",
            r#"{"dim": 2, "c": 1, "metric": "l2", "eigenvalues": [-1.3, 0.1, 0.5, 0.7]}"#,
        ),
        (
            "trace.json",
            r#"{"dim": 2, "c": 1, "metric": "l2", "eigenvalues": [-0.4, -0.3, 0.2, 1.3]}"#,
        ),
        (
            "walks.json",
            r#"{"dim": 2, "c": 1, "metric": "l2", "eigenvalues": [-0.6, 0.3, 0.3]}"#,
        ),
    ] {
        let p = dir.path().join(name);
        std::fs::write(&p, json_text).unwrap();
        let out = run(&["optimize", "--json", "--starts", "4", &p.to_string_lossy()]);
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        assert_eq!(json(&out)["verdict"], "unrealizable", "{name}");
    }
}

/// On a line the designer adds rounds of starts while none succeeds, but not when the
/// check has proved that none can: a spectrum of 8 robots on a line with its extreme
/// eigenvalues pushed 7 apart (λ_max beyond n − 1, which entries below 1 forbid) runs one
/// round. With the rounds such targets took 512 starts (2.7 s at n = 8, 7.2 s at n = 12)
/// to say what the check had said.
#[test]
fn a_proved_unrealizable_line_target_runs_one_round_of_starts() {
    let x: Vec<f64> = (0..8)
        .map(|i| 0.9 * i as f64 + 0.1 * (i * i % 3) as f64)
        .collect();
    let model = spectral_design::NetworkModel::new(1, 1.0, Metric::L2).unwrap();
    let mut l = eigenvalues(&model.adjacency(&x));
    l[7] += 7.0;
    l[0] -= 7.0;
    let json_text = format!(r#"{{"dim": 1, "c": 1, "metric": "l2", "eigenvalues": {l:?}}}"#);
    let t = Target::from_json(&json_text).unwrap();
    assert_eq!(check(&t).verdict, Verdict::Unrealizable);
    let r = design(&t, 16, 1);
    assert_eq!(r.verdict, Verdict::Unrealizable);
    assert_eq!(r.starts, 16);
}

/// The Laplacian of 40 robots on a line, with their own closest gap (times 0.9) as the
/// spacing and their span (plus 0.05) as the workspace: a start reaches the spectrum
/// about one time in a hundred, even with the exchanges of gaps, and the rounds on a line
/// run for a minute. The target's own formation meets its spacing and workspace, so the
/// check holds it as a certificate, and the design returns it, saying so. (Until the
/// exchanges of gaps, this test's target was 40 robots on a line with the adjacency
/// matrix, which no start reached; now one of two does.)
#[test]
fn a_formation_target_whose_starts_all_fail_gets_its_own_formation() {
    let t = Target::from_json(T040).unwrap();
    let ts = TargetSpectrum::resolve(&t);
    let settings = DesignSettings::default().with_starts(2).unwrap();
    let r = Designer::new(&t, &ts, settings).unwrap().run(&check(&t));
    assert!(r.certificate, "a start succeeded: {}", r.max_error);
    assert_eq!((r.starts, r.successes, r.runs.len()), (2, 0, 3));
    assert_eq!(r.verdict, Verdict::Realizable);
    assert!(
        r.max_error <= 1e-12 && r.violation == 0.0,
        "{}",
        r.max_error
    );
    let spectral_design::model::target::Spec::Formation(f) = &t.spec else {
        panic!("a formation target");
    };
    // Up to the rounding of the search's units and back.
    let off = r
        .formation
        .concat()
        .iter()
        .zip(f.coords())
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f64::max);
    assert!(off <= 1e-12, "{off}");
    // The same through the command line, in its table and its JSON.
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("t040.json");
    std::fs::write(&file, T040).unwrap();
    let file = file.to_str().unwrap();
    let out = run(&["optimize", file, "--starts", "2"]);
    let table = String::from_utf8_lossy(&out.stdout);
    assert_eq!(out.status.code(), Some(0), "{table}");
    assert!(
        table.contains("the target's own, the check's certificate"),
        "{table}"
    );
    let v = json_ok(&run(&["optimize", file, "--starts", "2", "--json"]));
    assert_eq!(v["certificate"], true);
    // A target whose starts succeed does not say it.
    let hex = json_ok(&run(&[
        "optimize",
        &target("hex.json"),
        "--starts",
        "2",
        "--json",
    ]));
    assert!(hex["successes"].as_u64().unwrap() >= 1);
    assert!(hex.get("certificate").is_none());
    const T040: &str = r#"{"name": "40 robots on a line, Laplacian", "dim": 1, "c": 1.0, "metric": "l2", "matrix": "laplacian", "formation": [[2.047286498801027], [3.801854785303741], [0.5766384508785349], [3.7945977885489754], [1.2473258080419418], [1.6933057958903026], [3.310810375281767], [1.636796545476645], [2.198374750692238], [0.11023645297227347], [3.0140524346992263], [2.152573252877113], [1.3189268659963687], [3.1537148137136173], [1.21277931716658], [1.813991557922606], [0.536166788988659], [1.612451945788517], [0.8138209627045985], [1.049253361767398], [3.0014586905202103], [1.1216350319441597], [1.9407638977265402], [3.9229487992049545], [3.846628774655147], [2.8991597630941346], [2.164907422189737], [1.1075648161814833], [0.6426080351005075], [3.8797016528645303], [2.064274342191515], [0.4634624498830813], [2.4939590221500016], [3.106732457369192], [2.452013204212162], [3.6691908191636107], [0.15837150665681143], [2.1143570530400866], [1.837343531541615], [0.2493983165995024]], "spacing": 0.006531297079289189, "workspace": {"min": [0.060236452972273466], "max": [3.9729487992049544]}}"#;
}

#[test]
fn a_fixed_seed_gives_identical_output() {
    let args = [
        "optimize",
        "--json",
        "--seed",
        "5",
        "--starts",
        "6",
        &target("ring8.json"),
    ];
    let (a, b) = (run(&args), run(&args));
    let (mut va, mut vb) = (json(&a), json(&b));
    for v in [&mut va, &mut vb] {
        v["time_s"] = serde_json::Value::Null;
        for r in v["runs"].as_array_mut().unwrap() {
            r["time_s"] = serde_json::Value::Null;
        }
    }
    assert_eq!(va, vb);
}

#[test]
fn a_design_does_not_depend_on_the_thread_count() {
    // The same seed gives the same formation on one, two and three threads:
    // - 200 robots, where the starts run in waves as wide as the pool and stop after the
    //   wave with a success (one thread ran start 0 alone, error 3.9e-12; two threads ran
    //   starts 0 and 1 and took start 1's 2.8e-14);
    // - `DESIGN_PARALLEL_FROM` robots, where a start's decompositions take every thread
    //   (on one thread they had taken faer's route, and on two and three faer's
    //   matrix–vector products had split their sums: three formations).
    let dir = tempfile::tempdir().unwrap();
    let n = spectral_design::design::optimizer::DESIGN_PARALLEL_FROM;
    let t = large_target(n, 2, Metric::L2, 1.0, 3);
    let eigenvalues = TargetSpectrum::resolve(&t).eigenvalues.unwrap();
    let large = dir.path().join("large.json");
    std::fs::write(
        &large,
        format!(r#"{{"dim": 2, "c": 1.0, "metric": "l2", "eigenvalues": {eigenvalues:?}}}"#),
    )
    .unwrap();
    for file in [
        target("scale/rgg200.json"),
        large.to_string_lossy().into_owned(),
    ] {
        let designs: Vec<serde_json::Value> = ["1", "2", "3"]
            .iter()
            .map(|threads| {
                let v = json_ok(&run(&["optimize", "--json", "--threads", threads, &file]));
                assert!(
                    v["max_error"].as_f64().unwrap() <= 1e-8,
                    "{file}: {}",
                    v["max_error"]
                );
                v
            })
            .collect();
        for (v, threads) in designs[1..].iter().zip(["2", "3"]) {
            assert_eq!(
                (&v["formation"], &v["max_error"]),
                (&designs[0]["formation"], &designs[0]["max_error"]),
                "{file}: {threads} threads against one"
            );
        }
    }
}

#[test]
fn optimize_bad_input_exits_2() {
    let dir = tempfile::tempdir().unwrap();
    let crowded = dir.path().join("crowded.json");
    std::fs::write(
        &crowded,
        r#"{"dim": 2, "c": 1, "metric": "l2", "eigenvalues": [-0.5, -0.4, -0.3, -0.2, -0.1, 0.0, 0.1, 0.2, -0.3, 1.5],
            "spacing": 1.0, "workspace": {"min": [0, 0], "max": [1, 1]}}"#,
    )
    .unwrap();
    // Robots that cannot all fit: a target that cannot be met, reported with exit 0.
    let out = run(&["optimize", &crowded.to_string_lossy(), "--json"]);
    let v = json_ok(&out);
    assert_eq!(v["verdict"], "unrealizable");
    assert!(
        v["unrealizable_because"]
            .to_string()
            .contains("infeasible constraints")
    );
    let out = run(&["optimize", &crowded.to_string_lossy()]);
    assert_eq!(out.status.code(), Some(0));
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        text.contains("verdict: unrealizable") && text.contains("nothing to search"),
        "{text}"
    );
    let hex = target("hex.json");
    assert_flag_error(
        &run(&["optimize", &hex, "--starts", "0"]),
        "--starts",
        "must be at least 1",
    );
    assert_flag_error(
        &run(&["optimize", &hex, "--keep", "0"]),
        "--keep",
        "must be at least 1",
    );
    // An --out that is a file, and one under /proc: clear error, nothing left behind.
    let file = dir.path().join("a-file");
    std::fs::write(&file, "x").unwrap();
    let out = run(&[
        "optimize",
        &hex,
        "--starts",
        "2",
        "--out",
        &file.join("sub").to_string_lossy(),
    ]);
    assert_bad_input(&out, "a-file", "cannot write output");
    let out = run(&[
        "optimize",
        &hex,
        "--starts",
        "2",
        "--out",
        "/proc/spectral-design-test",
    ]);
    assert_bad_input(&out, "/proc/spectral-design-test", "cannot write output");
    let leftovers: Vec<_> = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    assert_eq!(leftovers.len(), 2, "{leftovers:?}");
}

/// The spectrum depends on positions only through c·x: a target at a decay constant
/// outside [`Designer::SEARCH_C`] is designed in rescaled units, so it is solved as well
/// as at the nearest end of that range, and its formation is that one, scaled.
#[test]
fn designs_at_extreme_decay_constants_are_the_rescaled_designs() {
    let at = |c: &str, extra: &str| {
        Target::from_json(&format!(
            r#"{{"dim": 2, "c": {c}, "metric": "l2", "n": 7,
                "moments": [0, 0.53, 0.64, 1.22]{extra}}}"#
        ))
        .unwrap()
    };
    for (c, edge, spacing_and_box) in [
        ("1e6", 1.0, None),
        ("30", 1.0, None),
        ("1e-5", 0.01, None),
        // Spacing and workspace scale with the positions.
        ("300", 1.0, Some((0.1, 3.0))),
    ] {
        let far_c: f64 = c.parse().unwrap();
        let unit = far_c / edge;
        let extra = |scale: f64| match spacing_and_box {
            None => String::new(),
            Some((r, side)) => format!(
                r#", "spacing": {}, "workspace": {{"min": [0, 0], "max": [{s}, {s}]}}"#,
                r * scale,
                s = side * scale
            ),
        };
        let far = at(c, &extra(1.0 / unit));
        let near = at(&edge.to_string(), &extra(1.0));
        let (rf, rn) = (design(&far, 4, 3), design(&near, 4, 3));
        assert!(
            rn.max_error <= 1e-8,
            "c = {edge} {spacing_and_box:?}: {}",
            rn.max_error
        );
        assert!((rf.max_error - rn.max_error).abs() <= 1e-9, "c = {c}");
        assert_eq!(rf.verdict, rn.verdict);
        if spacing_and_box.is_some() {
            // The constraints cross a decimal text and back, which moves them by an ulp:
            // the paths part, so only the outcome is compared.
            assert!(rf.violation <= 1e-9 / unit && rf.max_error <= 1e-8);
            continue;
        }
        for (p, q) in rf
            .formation
            .iter()
            .flatten()
            .zip(rn.formation.iter().flatten())
        {
            assert!(
                (p * unit - q).abs() <= 1e-9 * (1.0 + q.abs()),
                "c = {c}: {p} vs {q}"
            );
        }
        assert!((rf.min_distance * unit - rn.min_distance).abs() <= 1e-9);
    }
}

/// A target of `n` robots uniform in a `(n/10)^{1/d}` cube (about the paper's density),
/// given by its eigenvalues.
fn large_target(n: usize, d: usize, metric: Metric, c: f64, seed: u64) -> Target {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let side = (n as f64 / 10.0).powf(1.0 / d as f64) / c;
    let x: Vec<f64> = (0..n * d).map(|_| rng.random::<f64>() * side).collect();
    let model = spectral_design::NetworkModel::new(d, c, metric).unwrap();
    let l = eigenvalues(&model.adjacency(&x));
    Target::from_json(&format!(
        r#"{{"dim": {d}, "c": {c}, "metric": "{}", "eigenvalues": {l:?}}}"#,
        metric.name()
    ))
    .unwrap()
}

#[test]
fn large_targets_are_designed_to_the_tolerance_by_levenberg_marquardt() {
    // Every dimension from 2 on, both metrics, decay constants inside and outside the
    // search range, from the size where Levenberg–Marquardt takes over.
    let n0 = spectral_design::design::optimizer::LEVENBERG_FROM;
    let mut k = 0;
    for d in 2..=3 {
        for metric in [Metric::L2, Metric::L1] {
            for (n, c) in [(n0, 1.0), (n0 + 29, 0.3), (120, 4.0)] {
                k += 1;
                let t = large_target(n, d, metric, c, 100 + k);
                let r = design(&t, 16, k);
                assert!(
                    r.max_error <= 1e-8,
                    "n = {n}, d = {d}, {metric:?}, c = {c}: error {:e}",
                    r.max_error
                );
                let want = TargetSpectrum::resolve(&t).eigenvalues.unwrap();
                let what = format!("n = {n}, d = {d}, {metric:?}, c = {c}");
                recheck(&t, &t.model, &want, &r, &what);
            }
        }
    }
}

#[test]
fn two_hundred_robots_are_designed_and_the_run_stops_after_a_success() {
    let t = large_target(200, 2, Metric::L2, 1.0, 7);
    let r = design(&t, 16, 1);
    assert!(r.max_error <= 1e-8, "error {:e}", r.max_error);
    assert_eq!(r.verdict, Verdict::Realizable);
    // The starts run in waves of as many as there are threads, and stop after the wave
    // with the first success.
    let wave = rayon::current_num_threads();
    assert!(
        r.starts == 16 || (r.starts < 16 && r.starts.is_multiple_of(wave)),
        "{} starts ran",
        r.starts
    );
    if wave < 8 {
        assert!(r.starts < 16, "no early stop: {} starts ran", r.starts);
    }
    assert!(r.successes >= 1);
}

#[test]
fn from_three_hundred_robots_the_starts_run_one_at_a_time() {
    // From `DESIGN_PARALLEL_FROM` robots an eigenvalue start's linear algebra takes every
    // thread and the starts run one at a time, so a first success ends the run after one
    // start, on any number of threads; a wave of two ran two (0.92 s against 0.58 s for
    // 300 robots on 2 cores).
    let n = spectral_design::design::optimizer::DESIGN_PARALLEL_FROM;
    let t = large_target(n, 2, Metric::L2, 1.0, 7);
    let r = design(&t, 16, 1);
    assert!(r.max_error <= 1e-8, "error {:e}", r.max_error);
    assert!(r.stopped_early);
    assert_eq!(r.starts, 1, "{} starts ran", r.starts);
    // One robot fewer: the waves of as many starts as threads.
    let t = large_target(n - 1, 2, Metric::L2, 1.0, 7);
    let r = design(&t, 16, 1);
    assert!(r.max_error <= 1e-8, "error {:e}", r.max_error);
    assert!(r.starts.is_multiple_of(rayon::current_num_threads()) || r.starts == 16);
}

/// `n` robots uniform in a `(n/10)^{1/d}` cube (about the paper's density), drawn with
/// ChaCha8 from `seed`, and the model (c = 1) of `metric` and `matrix`.
fn density_formation(
    n: usize,
    d: usize,
    metric: Metric,
    matrix: spectral_design::NetworkMatrix,
    seed: u64,
) -> (Formation, spectral_design::NetworkModel) {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let side = (n as f64 / 10.0).powf(1.0 / d as f64);
    let x: Vec<f64> = (0..n * d).map(|_| rng.random::<f64>() * side).collect();
    let model = spectral_design::NetworkModel::new(d, 1.0, metric)
        .unwrap()
        .with_matrix(matrix);
    (Formation::new(d, x).unwrap(), model)
}

/// From `CONSTRAINED_LEVENBERG_FROM` robots on, targets with a spacing and a workspace
/// are designed by Levenberg–Marquardt steps projected onto the constraints, with rows for
/// nearby pairs only. Before, they ran L-BFGS on the augmented Lagrangian with a row for
/// every pair: a 200-robot target with its formation's own tight constraints got no
/// result in 200 s, a 300-robot one none in 300 s. Both matrices, 2-D and 3-D, both
/// metrics; the spacing at 0.9 of the formation's closest pair (0.999 for one) and the
/// workspace 0.05 beyond its bounding box, so that the constraints are nearly active.
#[test]
fn large_targets_with_spacing_and_workspace_are_designed_within_them() {
    use spectral_design::NetworkMatrix;
    let n0 = spectral_design::design::optimizer::CONSTRAINED_LEVENBERG_FROM;
    let cases = [
        (n0, 2, Metric::L2, NetworkMatrix::Adjacency, 0.999),
        (150, 3, Metric::L1, NetworkMatrix::Adjacency, 0.9),
        (160, 2, Metric::L1, NetworkMatrix::Laplacian, 0.9),
        (200, 2, Metric::L2, NetworkMatrix::Adjacency, 0.9),
        // Below `n0`, L-BFGS on the augmented Lagrangian, whose starts also stop early
        // (all 16 ran before: 9.2 s here for one formation).
        (60, 2, Metric::L2, NetworkMatrix::Adjacency, 0.9),
    ];
    for (k, (n, d, metric, matrix, share)) in cases.into_iter().enumerate() {
        let (f, model) = density_formation(n, d, metric, matrix, 300 + k as u64);
        let l = eigenvalues(&model.spectral_matrix(f.coords()));
        let (lo, hi): (Vec<f64>, Vec<f64>) = (0..d)
            .map(|r| {
                let c = (0..n).map(|i| f.position(i)[r]);
                (
                    c.clone().fold(f64::INFINITY, f64::min) - 0.05,
                    c.fold(f64::NEG_INFINITY, f64::max) + 0.05,
                )
            })
            .unzip();
        let spacing = share * f.min_distance(metric).0;
        let json = serde_json::json!({"dim": d, "c": 1.0, "metric": metric.name(),
            "matrix": if matrix == NetworkMatrix::Laplacian { "laplacian" } else { "adjacency" },
            "eigenvalues": l, "spacing": spacing, "workspace": {"min": lo, "max": hi}});
        let t = Target::from_json(&json.to_string()).unwrap();
        let ts = TargetSpectrum::resolve(&t);
        let r = Designer::new(&t, &ts, DesignSettings::default().with_seed(1))
            .unwrap()
            .run(&check(&t));
        let what = format!("n = {n}, d = {d}, {metric:?}, {matrix:?}");
        assert!(r.max_error <= 1e-8, "{what}: error {:e}", r.max_error);
        assert!(r.violation <= 1e-9, "{what}: violation {:e}", r.violation);
        assert_eq!(r.verdict, Verdict::Realizable, "{what}");
        assert!(
            r.stopped_early && r.starts < 16,
            "{what}: {} starts",
            r.starts
        );
        recheck(&t, &model, &l, &r, &what);
    }
}

/// Spectra of formations within a communication range are designed by the default 16
/// starts. The starts' box had been matched to the untruncated weights, so within the
/// range the starts were sparser than the target, and none of 16 reached the spectrum of
/// 10 random robots at R = 0.8 (errors 0.06–0.26 over six such formations). Above
/// c = 1 the search runs in units where c = 1, and the range had stayed in the target's
/// units: at c = 4 a design was reported exact (error 2e-16) for a network of range R/4,
/// whose spectrum missed the target's by 3.5.
#[test]
fn spectra_within_a_communication_range_are_designed() {
    for (seed, n, d, metric, range, matrix, c) in [
        (1, 10, 2, Metric::L2, 0.8, "adjacency", 1.0),
        (2, 15, 3, Metric::L2, 1.0, "adjacency", 1.0),
        (3, 30, 2, Metric::L1, 1.0, "adjacency", 1.0),
        (4, 12, 2, Metric::L2, 0.8, "laplacian", 1.0),
        (1, 10, 2, Metric::L2, 0.8, "adjacency", 4.0),
        (4, 12, 2, Metric::L2, 0.8, "laplacian", 2.5),
        (2, 15, 3, Metric::L2, 1.0, "adjacency", 0.004),
    ] {
        // The same network at every c: lengths, the range among them, in units of 1/c.
        let range = range / c;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let side = (n as f64 / 10.0).powf(1.0 / d as f64).max(1.0) / c;
        let x: Vec<f64> = (0..n * d).map(|_| side * rng.random::<f64>()).collect();
        let formation = Target::from_json(
            &serde_json::json!({"dim": d, "c": c, "metric": metric.name(), "range": range,
                "matrix": matrix, "formation": x.chunks(d).collect::<Vec<_>>()})
            .to_string(),
        )
        .unwrap();
        let model = formation.model;
        let l = eigenvalues(&model.spectral_matrix(&x));
        let t = Target::from_json(
            &serde_json::json!({"dim": d, "c": c, "metric": metric.name(), "range": range,
                "matrix": matrix, "eigenvalues": l})
            .to_string(),
        )
        .unwrap();
        let ts = TargetSpectrum::resolve(&t);
        let r = Designer::new(&t, &ts, DesignSettings::default())
            .unwrap()
            .run(&check(&t));
        let what = format!("n = {n}, d = {d}, {metric:?}, R = {range}, {matrix}, c = {c}");
        assert!(r.successes >= 1, "{what}: error {:e}", r.max_error);
        assert_eq!(r.verdict, Verdict::Realizable, "{what}");
        recheck(&t, &model, &l, &r, &what);
    }
}

/// A design re-checked from its formation itself: every pair, every face, and the
/// spectrum `l` it was asked for.
fn recheck(
    t: &Target,
    model: &spectral_design::NetworkModel,
    l: &[f64],
    r: &spectral_design::design::DesignReport,
    what: &str,
) {
    let designed = Formation::from_rows(&r.formation).unwrap();
    let violation = t.constraints.violation(&designed, model.metric);
    assert!(violation <= 1e-9, "{what}: violation {violation:e}");
    let got = eigenvalues(&model.spectral_matrix(designed.coords()));
    let worst = got
        .iter()
        .zip(l)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f64::max);
    assert!(worst <= 1e-8, "{what}: re-checked error {worst:e}");
}

#[test]
fn the_shipped_scale_targets_are_designed_from_the_command_line() {
    // One thread: one start per wave, so the run stops after the first success.
    let out = run(&[
        "optimize",
        &target("scale/rgg200.json"),
        "--threads",
        "1",
        "--json",
    ]);
    let v = json_ok(&out);
    assert!(v["max_error"].as_f64().unwrap() <= 1e-8, "{v}");
    assert_eq!(v["verdict"], "realizable");
    assert!(v["starts"].as_u64().unwrap() < 16 && v["stopped_early"] == true);
    // 1000 robots with the default settings (about 20–40 s on 2 cores). From
    // `PARALLEL_FROM` robots the starts run one at a time, each on every thread, and the
    // first one succeeds here: one start ran (a wave of two ran two, and took 1.8 times
    // as long).
    let out = run(&["optimize", &target("scale/rgg1000.json"), "--json"]);
    let v = json_ok(&out);
    assert!(v["max_error"].as_f64().unwrap() <= 1e-8, "{v}");
    assert_eq!(v["formation"].as_array().unwrap().len(), 1000);
    assert_eq!(v["starts"], 1, "{}", v["starts"]);
    assert_eq!(v["stopped_early"], true);
    assert_flag_error(
        &run(&["optimize", &target("scale/rgg200.json"), "--threads", "0"]),
        "--threads",
        "at least 1",
    );
}

/// A moment target of 40 robots in the plane at c = 2 with its moments up to m_6, from
/// robots uniform in a square at the paper's density. A start much denser than the target
/// (the old fixed start box) had moments orders of magnitude too large, and L-BFGS's first
/// step threw the robots beyond reach of each other, where the cost is flat: all 16 starts
/// ended with the closest pair 10⁷ apart, here and on 20 of 20 such targets. Starts at the
/// target's density designed 11 of those 20 (3 starts of 16 here).
#[test]
fn a_dense_moment_target_is_designed_from_starts_at_its_density() {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
    let (n, c) = (40, 2.0);
    let side = (n as f64 / 10.0).sqrt();
    let x: Vec<f64> = (0..2 * n).map(|_| side * rng.random::<f64>()).collect();
    let model = spectral_design::NetworkModel::new(2, c, Metric::L2).unwrap();
    let l = eigenvalues(&model.adjacency(&x));
    let m = spectral_design::model::spectrum::moments(&l, 6);
    let json = serde_json::json!({"dim": 2, "c": c, "metric": "l2", "n": n, "moments": m});
    let t = Target::from_json(&json.to_string()).unwrap();
    let r = design(&t, 16, 1);
    assert!(
        r.max_error <= 1e-8 && r.successes >= 1,
        "error {:.2e}, {} of {} starts, closest pair {:.3e}",
        r.max_error,
        r.successes,
        r.starts,
        r.min_distance
    );
}

/// The hexagon's spectrum in a workspace fifty times its size: a start spread over the
/// whole workspace has no links to pull on (no start of 16 succeeded), a start at the
/// target's density placed inside the workspace has.
#[test]
fn a_small_target_in_a_large_workspace_starts_at_its_density() {
    let hex = Target::load(target("hex.json").as_ref()).unwrap();
    let l = TargetSpectrum::of(&hex).unwrap().eigenvalues.unwrap();
    let json = serde_json::json!({"dim": 2, "c": 1.0, "metric": "l2", "eigenvalues": l,
        "spacing": 0.5, "workspace": {"min": [-50.0, -50.0], "max": [50.0, 50.0]}});
    let t = Target::from_json(&json.to_string()).unwrap();
    let r = design(&t, 16, 1);
    assert!(
        r.max_error <= 1e-8 && r.violation <= 1e-9 && r.successes >= 8,
        "error {:.2e}, {} of {} starts",
        r.max_error,
        r.successes,
        r.starts
    );
}

/// `run_with_progress` reports every finished start, in order of finishing: the count
/// climbs by one up to the report's starts, the best error never rises and ends at the
/// report's, and the successes end at the report's.
#[test]
fn design_progress_counts_every_start() {
    let json = r#"{"dim": 1, "c": 1.0, "metric": "l2", "formation": [[0], [0.4], [1.5], [1.9], [3.2], [3.3], [4.6]]}"#;
    let formation_target = Target::from_json(json).unwrap();
    let l = TargetSpectrum::of(&formation_target)
        .unwrap()
        .eigenvalues
        .unwrap();
    let t = Target::from_json(
        &serde_json::json!({"dim": 1, "c": 1.0, "metric": "l2", "eigenvalues": l}).to_string(),
    )
    .unwrap();
    let ts = TargetSpectrum::resolve(&t);
    let settings = DesignSettings::default()
        .with_starts(4)
        .unwrap()
        .with_seed(3);
    let seen = std::sync::Mutex::new(Vec::new());
    let r = Designer::new(&t, &ts, settings)
        .unwrap()
        .run_with_progress(&check(&t), &|p| seen.lock().unwrap().push(p));
    let seen = seen.into_inner().unwrap();
    assert_eq!(seen.len(), r.starts);
    for (k, p) in seen.iter().enumerate() {
        assert_eq!(p.starts, k + 1);
        if k > 0 {
            assert!(p.best_error <= seen[k - 1].best_error);
            assert!(p.successes >= seen[k - 1].successes);
        }
    }
    let last = seen.last().unwrap();
    assert_eq!(last.successes, r.successes);
    assert_eq!(last.best_error, r.max_error);
}

/// Truncated-moment targets (`m_1..m_6`) are designed by Levenberg–Marquardt on the
/// moment residuals `(m_k − m*_k)/max(1, |m*_k|)`, with and without constraints, at sizes
/// from 20 to 150 robots. Before, they ran L-BFGS on the paper's moment cost and every
/// such target missed: a 150-robot target ended at an absolute moment error of 9.7
/// (`m_6 ≈ 5·10⁶`) after 44 s, a 20-robot one at 1.1e-3, a 40-robot one with its
/// formation's spacing and workspace at 2e-5 (16 starts each; docs/optimizer.md, "Moment
/// targets"). The moments are re-checked here from the formation by matrix powers,
/// `tr(M^k)/n`, not by the library's eigenvalue route.
#[test]
fn six_moment_targets_are_designed_with_and_without_constraints() {
    use spectral_design::NetworkMatrix;
    let cases = [
        (20, 2, Metric::L2, NetworkMatrix::Adjacency, false),
        (150, 2, Metric::L2, NetworkMatrix::Adjacency, false),
        (100, 3, Metric::L1, NetworkMatrix::Adjacency, false),
        (60, 2, Metric::L2, NetworkMatrix::Laplacian, false),
        (40, 2, Metric::L2, NetworkMatrix::Adjacency, true),
    ];
    for (k, (n, d, metric, matrix, constrained)) in cases.into_iter().enumerate() {
        let (f, model) = density_formation(n, d, metric, matrix, 500 + k as u64);
        let powers = |x: &[f64]| -> Vec<f64> {
            let m = model.spectral_matrix(x);
            let mut p = nalgebra::DMatrix::identity(n, n);
            (1..=6)
                .map(|_| {
                    p = &p * &m;
                    p.trace() / n as f64
                })
                .collect()
        };
        let want = powers(f.coords());
        let mut json = serde_json::json!({"dim": d, "c": 1.0, "metric": metric.name(),
            "matrix": if matrix == NetworkMatrix::Laplacian { "laplacian" } else { "adjacency" },
            "n": n, "moments": want});
        if constrained {
            let extra = own_constraints(&f, metric, 0.05);
            let fields: serde_json::Value =
                serde_json::from_str(&format!("{{{}}}", &extra[1..])).unwrap();
            json.as_object_mut()
                .unwrap()
                .extend(fields.as_object().unwrap().clone());
        }
        let t = Target::from_json(&json.to_string()).unwrap();
        let r = design(&t, 16, 1);
        let what = format!("n = {n}, d = {d}, {metric:?}, {matrix:?}, constrained {constrained}");
        assert!(r.max_error <= 1e-8, "{what}: error {:e}", r.max_error);
        assert_eq!(r.verdict, Verdict::Realizable, "{what}");
        let designed = Formation::from_rows(&r.formation).unwrap();
        assert!(
            t.constraints.violation(&designed, metric) <= 1e-9,
            "{what}: violation {:e}",
            t.constraints.violation(&designed, metric)
        );
        let first = usize::from(matrix == NetworkMatrix::Adjacency);
        for (j, (got, want)) in powers(designed.coords()).iter().zip(&want).enumerate() {
            if j >= first {
                let scaled = (got - want).abs() / want.abs().max(1.0);
                assert!(scaled <= 1e-8, "{what}: m_{} off by {scaled:e}", j + 1);
            }
        }
    }
}

/// On a line the eigenvalue residuals are a square system (`n` eigenvalues, `n − 1`
/// gaps) whose local minima are formations with their gaps in the wrong order, which no
/// local step leaves: the designer then exchanges neighbouring gaps
/// (docs/optimizer.md, "The order of the gaps", where 512 starts without the exchanges
/// designed none of several such targets). One round of 16 starts here, with and without
/// a spacing and a workspace (the formation's own closest pair times 0.9 and its bounding
/// box grown by 0.05), both metrics; without the exchanges the first case ends at 2.2e-3.
#[test]
fn line_targets_of_forty_and_sixty_robots_are_designed_in_one_round() {
    use spectral_design::NetworkMatrix;
    for (k, (n, metric, constrained)) in [
        (60, Metric::L2, false),
        (60, Metric::L1, false),
        (40, Metric::L2, true),
        (60, Metric::L1, true),
    ]
    .into_iter()
    .enumerate()
    {
        let (f, model) = density_formation(n, 1, metric, NetworkMatrix::Adjacency, 900 + k as u64);
        let l = eigenvalues(&model.spectral_matrix(f.coords()));
        let mut json = serde_json::json!({"dim": 1, "c": 1.0, "metric": metric.name(),
            "eigenvalues": l});
        if constrained {
            let x = f.coords();
            let lo = x.iter().copied().fold(f64::INFINITY, f64::min) - 0.05;
            let hi = x.iter().copied().fold(f64::NEG_INFINITY, f64::max) + 0.05;
            json["spacing"] = (0.9 * f.min_distance(metric).0).into();
            json["workspace"] = serde_json::json!({"min": [lo], "max": [hi]});
        }
        let t = Target::from_json(&json.to_string()).unwrap();
        let ts = TargetSpectrum::resolve(&t);
        let settings = DesignSettings::default()
            .with_line_rounds(1)
            .unwrap()
            .with_seed(1);
        let r = Designer::new(&t, &ts, settings).unwrap().run(&check(&t));
        let what = format!("n = {n}, {metric:?}, constrained: {constrained}");
        assert!(r.max_error <= 1e-8, "{what}: error {:e}", r.max_error);
        assert!(r.starts <= 16, "{what}: {} starts", r.starts);
        recheck(&t, &model, &l, &r, &what);
    }
}

/// A spectrum within the design's tolerance of a realizable one but outside the check's:
/// the hexagon's eigenvalues with a trace of 6·10⁻⁸. The check calls it unrealizable
/// (m_1 ≠ 0) and a formation meets it to 8.6·10⁻⁹; the table had said both "1 reached
/// error ≤ 1e-8" and "no formation has the requested spectrum".
#[test]
fn a_design_within_tolerance_of_an_unrealizable_target_says_which_tolerance() {
    let hexagon = hexagon();
    let model = spectral_design::NetworkModel::new(2, 1.0, Metric::L2).unwrap();
    let shifted: Vec<f64> = eigenvalues(&model.spectral_matrix(&hexagon))
        .iter()
        .map(|l| l + 6e-8 / 7.0)
        .collect();
    let dir = tempfile::tempdir().unwrap();
    let f = dir.path().join("shifted.json");
    std::fs::write(
        &f,
        serde_json::json!({"dim": 2, "c": 1.0, "metric": "l2", "eigenvalues": shifted}).to_string(),
    )
    .unwrap();
    let out = run(&["optimize", f.to_str().unwrap()]);
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(text.contains("verdict: unrealizable"), "{text}");
    assert!(
        text.contains("within the design's tolerance")
            && !text.contains("no formation has the requested spectrum"),
        "{text}"
    );
}
