//! Objective targets (`"objective": "max_algebraic_connectivity"`) from the command line:
//! check, optimize with its exports, the pipeline, and the errors of every command that has
//! no meaning for them.

mod common;

use common::*;
use spectral_design::model::target::Job;

/// The shipped objective targets, in targets/connectivity/.
fn objective_targets() -> Vec<String> {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("targets/connectivity");
    let mut files: Vec<String> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().path().to_string_lossy().into_owned())
        .filter(|p| p.ends_with(".json"))
        .collect();
    files.sort();
    assert!(files.len() >= 3);
    files
}

#[test]
fn every_objective_target_is_checked_and_designed_within_its_constraints() {
    for path in objective_targets() {
        let Job::Objective(t) = Job::load(std::path::Path::new(&path)).unwrap() else {
            panic!("{path} is not an objective target");
        };
        let check = json_ok(&run(&["check", &path, "--json"]));
        assert_eq!(check["verdict"], "feasible", "{path}");
        assert_eq!(check["matrix"], "laplacian", "{path}");
        let text = run(&["check", &path]);
        assert!(String::from_utf8_lossy(&text.stdout).contains("verdict: feasible"));

        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("design");
        let r = json_ok(&run(&[
            "optimize",
            &path,
            "--starts",
            "2",
            "--json",
            "--out",
            out.to_str().unwrap(),
        ]));
        let spacing = t.constraints.spacing;
        assert_eq!(r["violation"].as_f64().unwrap(), 0.0, "{path}");
        assert!(r["min_distance"].as_f64().unwrap() >= spacing, "{path}");
        let lambda2 = r["algebraic_connectivity"].as_f64().unwrap();
        let eigenvalues: Vec<f64> = r["eigenvalues"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_f64().unwrap())
            .collect();
        assert_eq!(eigenvalues.len(), t.n);
        assert!(
            (eigenvalues[1] - lambda2).abs() <= 1e-12 * lambda2,
            "{path}"
        );
        // The lattice patch is one of the starts and a step is only taken uphill.
        if let Some(l) = r["lattice"]["algebraic_connectivity"].as_f64() {
            assert!(
                lambda2 >= l * (1.0 - 1e-12),
                "{path}: {lambda2} below the lattice {l}"
            );
        }
        // The export is a Laplacian formation target that re-checks as realizable, and
        // its spectrum is the report's.
        let export = out.join("formation.json");
        let recheck = json_ok(&run(&["check", export.to_str().unwrap(), "--json"]));
        assert_eq!(recheck["verdict"], "realizable", "{path}");
        assert_eq!(recheck["matrix"], "laplacian");
        let again = recheck["eigenvalues"].as_array().unwrap();
        for (a, b) in again.iter().zip(&eigenvalues) {
            assert!((a.as_f64().unwrap() - b).abs() <= 1e-9, "{path}");
        }
        for file in ["formation.csv", "formation.svg", "report.json"] {
            assert!(out.join(file).is_file(), "{path}: no {file}");
        }
    }
}

#[test]
fn the_pipeline_drives_the_robots_to_the_designed_formation_through_the_filter() {
    let path = target("connectivity/box10.json");
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("run");
    let r = json_ok(&run(&[
        &path,
        "--starts",
        "2",
        "--json",
        "--out",
        out.to_str().unwrap(),
    ]));
    let designed = r["design"]["algebraic_connectivity"].as_f64().unwrap();
    let last = r["final_connectivity"].as_f64().unwrap();
    assert!(
        (last - designed).abs() <= 1e-6 * designed,
        "{last} vs {designed}"
    );
    // The filter is on (the target has a spacing) and keeps its radius along the path and
    // every robot in the workspace.
    let radius = r["safety_radius"].as_f64().unwrap();
    assert!(r["direct"]["min_distance"].as_f64().unwrap() >= radius * (1.0 - 1e-9));
    assert_eq!(
        r["direct"]["max_workspace_violation"].as_f64().unwrap(),
        0.0
    );
    assert_eq!(r["direct"]["converged"], true);
    let designed_file = out.join("designed_formation.json");
    let recheck = json_ok(&run(&["check", designed_file.to_str().unwrap(), "--json"]));
    assert_eq!(recheck["verdict"], "realizable");
    for file in [
        "report.json",
        "direct_trajectory.csv",
        "designed_formation.svg",
        "final_formation.svg",
    ] {
        assert!(out.join(file).is_file(), "no {file}");
    }
}

/// The design is the best exactly feasible formation of either search. On 10 robots in a
/// 2 × 2 × 1 box under ℓ1 the L-BFGS comparison reached λ₂ = 2.599 while the iterated
/// SDP's best was 2.527, and the design (and so `formation.json` and the pipeline's goal)
/// had been the SDP's.
#[test]
fn the_design_keeps_the_better_of_the_two_searches() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("box-3d-l1.json");
    std::fs::write(
        &p,
        r#"{"objective": "max_algebraic_connectivity", "n": 10, "dim": 3, "c": 1.0,
            "metric": "l1", "spacing": 1.0, "workspace": {"min": [0, 0, 0], "max": [2, 2, 1]}}"#,
    )
    .unwrap();
    let v = json_ok(&run(&["optimize", p.to_str().unwrap(), "--json"]));
    let lambda = v["algebraic_connectivity"].as_f64().unwrap();
    let sdp = v["iterated_sdp_connectivity"].as_f64().unwrap();
    let lbfgs = &v["lbfgs"];
    assert!(lambda >= sdp, "{lambda} < the SDP's {sdp}");
    if lbfgs["feasible"] == true {
        let l = lbfgs["algebraic_connectivity"].as_f64().unwrap();
        assert!(lambda >= l - 1e-12, "{lambda} < L-BFGS's {l}");
    }
    assert!(
        lambda > 2.55,
        "λ₂ {lambda}: neither search reached 2.599 here"
    );
    let expected = if lambda > sdp {
        "lbfgs"
    } else {
        "iterated_sdp"
    };
    assert_eq!(v["found_by"], expected);
    // The formation reported is the one measured: λ₂ recomputed from its rows.
    let rows: Vec<Vec<f64>> = serde_json::from_value(v["formation"].clone()).unwrap();
    let f = spectral_design::Formation::from_rows(&rows).unwrap();
    let model = spectral_design::NetworkModel::new(3, 1.0, spectral_design::Metric::L1).unwrap();
    let again = spectral_design::design::connectivity::algebraic_connectivity(&model, &f);
    assert!((again - lambda).abs() < 1e-12, "{again} vs {lambda}");
    assert!(v["violation"].as_f64().unwrap() == 0.0);
}

#[test]
fn commands_without_meaning_for_an_objective_are_one_line_errors() {
    let path = target("connectivity/seven.json");
    for args in [
        vec!["flow", path.as_str()],
        vec!["sweep", path.as_str(), "--seeds", "1..2"],
        vec!["optimize", path.as_str(), "--keep", "2"],
        vec!["optimize", path.as_str(), "--cost", "moments"],
        vec![path.as_str(), "--moments", "3"],
    ] {
        let out = run(&args);
        assert_bad_input(&out, "seven.json", "");
    }
}

#[test]
fn malformed_objective_targets_are_one_line_errors() {
    let base = r#""objective": "max_algebraic_connectivity", "dim": 2, "c": 1, "metric": "l2""#;
    let cases = [
        (format!(r#"{{{base}, "spacing": 1}}"#), "`n`"),
        (format!(r#"{{{base}, "n": 7}}"#), "spacing"),
        (format!(r#"{{{base}, "n": 7, "spacing": 0}}"#), "spacing"),
        (
            format!(r#"{{{base}, "n": 7, "spacing": 1, "matrix": "adjacency"}}"#),
            "Laplacian",
        ),
        (
            format!(r#"{{{base}, "n": 2, "spacing": 1, "eigenvalues": [0, 1]}}"#),
            "no `formation`",
        ),
        (
            format!(r#"{{{base}, "n": 7, "spacing": 1, "tolerance": 0.1}}"#),
            "tolerance",
        ),
        (
            format!(r#"{{{base}, "n": 7, "spacing": 1, "moments_to_match": 2}}"#),
            "moments_to_match",
        ),
        (
            r#"{"objective": "max_fun", "n": 7, "dim": 2, "c": 1, "metric": "l2", "spacing": 1}"#
                .to_string(),
            "max_algebraic_connectivity",
        ),
    ];
    let dir = tempfile::tempdir().unwrap();
    for (k, (text, needle)) in cases.iter().enumerate() {
        let f = dir.path().join(format!("objective{k}.json"));
        std::fs::write(&f, text).unwrap();
        for command in ["check", "optimize"] {
            let out = run(&[command, f.to_str().unwrap()]);
            assert_bad_input(&out, &format!("objective{k}.json"), needle);
        }
    }
}

#[test]
fn robots_that_cannot_fit_are_reported_infeasible_not_rejected() {
    let dir = tempfile::tempdir().unwrap();
    let f = dir.path().join("crowded.json");
    std::fs::write(
        &f,
        r#"{"objective": "max_algebraic_connectivity", "n": 6, "dim": 1, "c": 1,
            "metric": "l2", "spacing": 1, "workspace": {"min": [0], "max": [3]}}"#,
    )
    .unwrap();
    let check = json_ok(&run(&["check", f.to_str().unwrap(), "--json"]));
    assert_eq!(check["verdict"], "infeasible");
    let r = json_ok(&run(&["optimize", f.to_str().unwrap(), "--json"]));
    assert_eq!(r["verdict"], "infeasible");
}
