//! The full pipeline: the bare command on every target, its JSON and files, fixed-seed
//! reproducibility, the sweep, and bad input.

mod common;

use common::*;
use spectral_design::Target;
use spectral_design::pipeline::{self, PipelineSettings};

/// Remove every wall-clock field, which differs between runs by nature.
fn without_times(v: &mut serde_json::Value) {
    match v {
        serde_json::Value::Object(map) => {
            map.retain(|k, _| !k.ends_with("time_s"));
            map.values_mut().for_each(without_times);
        }
        serde_json::Value::Array(items) => items.iter_mut().for_each(without_times),
        _ => {}
    }
}

#[test]
fn bare_command_runs_every_target_with_json_keys_and_files() {
    let files = target_files();
    // Two at a time: each run's flow is single-threaded.
    std::thread::scope(|scope| {
        for chunk in files.chunks(files.len().div_ceil(2)) {
            scope.spawn(move || chunk.iter().for_each(|f| bare_command_on(f)));
        }
    });
}

fn bare_command_on(file: &std::path::Path) {
    {
        let dir = tempfile::tempdir().unwrap();
        let out_dir = dir.path().join("out");
        let name = file.to_string_lossy().into_owned();
        let out = run(&[&name, "--json", "--out", out_dir.to_str().unwrap()]);
        assert_eq!(
            out.status.code(),
            Some(0),
            "{name}: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        let v = json(&out);
        for key in ["check", "design", "flow", "direct", "comparison"] {
            assert!(
                v.get(key).is_some_and(|s| !s.is_null()),
                "{name}: no `{key}` in the JSON"
            );
        }
        let stages = v["stages"].as_array().unwrap();
        assert_eq!(stages.len(), 5, "{name}");
        assert!(
            stages.iter().all(|s| s["status"] == "ran"),
            "{name}: {stages:?}"
        );
        // The stages keep the shapes of their subcommands' JSON.
        for key in ["verdict", "checks", "moments"] {
            assert!(v["check"].get(key).is_some(), "{name}: check.{key}");
        }
        for key in ["formation", "eigenvalues", "max_error", "runs"] {
            assert!(v["design"].get(key).is_some(), "{name}: design.{key}");
        }
        for key in [
            "final_formation",
            "final_eigenvalues",
            "min_distance",
            "path_length",
        ] {
            assert!(v["flow"].get(key).is_some(), "{name}: flow.{key}");
            assert!(v["direct"].get(key).is_some(), "{name}: direct.{key}");
        }
        for method in ["flow", "direct"] {
            let m = &v["comparison"][method];
            for key in [
                "max_eigenvalue_error",
                "max_moment_error",
                "min_distance",
                "total_path_length",
                "max_path_length",
                "settling_time",
                "compute_time_s",
                "gradient_evaluations",
            ] {
                assert!(m.get(key).is_some(), "{name}: comparison.{method}.{key}");
            }
        }
        // Design-then-go reaches the designed formation.
        let direct_error = v["comparison"]["direct"]["max_eigenvalue_error"]
            .as_f64()
            .unwrap();
        assert!(direct_error < 1e-6, "{name}: direct error {direct_error}");
        for f in [
            "report.json",
            "comparison.md",
            "trajectories.svg",
            "spectral_error.svg",
            "eigenvalues.svg",
            "flow_trajectory.csv",
            "direct_trajectory.csv",
            "designed_formation.json",
        ] {
            let p = out_dir.join(f);
            assert!(p.is_file(), "{name}: {f} not written");
        }
        // The exported formation is itself a valid, realizable target.
        let designed = out_dir.join("designed_formation.json");
        let check = run(&["check", designed.to_str().unwrap(), "--json"]);
        assert_eq!(json(&check)["verdict"], "realizable", "{name}");
        let md = std::fs::read_to_string(out_dir.join("comparison.md")).unwrap();
        assert!(md.contains("| max eigenvalue error |") && md.contains("trajectories.svg"));
    }
}

#[test]
fn bare_command_prints_the_comparison_table() {
    let out = run(&[&target("hex.json")]);
    assert!(out.status.success());
    let text = String::from_utf8_lossy(&out.stdout);
    for line in [
        "check:  realizable",
        "gradient flow",
        "design then go",
        "max eigenvalue error",
        "min distance along path",
        "total path length",
        "time to converge (controller)",
        "gradient evaluations",
    ] {
        assert!(text.contains(line), "missing `{line}` in:\n{text}");
    }
    assert!(
        out.stderr.is_empty(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
}

#[test]
fn the_default_safety_radius_is_printed_as_written() {
    // line5-l1's default radius is 0.9 × its spacing 0.4, which is 0.36000000000000004 in
    // doubles; the table, its notes and comparison.md printed that.
    let dir = tempfile::tempdir().unwrap();
    let out_dir = dir.path().to_string_lossy().into_owned();
    let out = run(&[&target("line5-l1.json"), "--out", &out_dir]);
    assert!(out.status.success());
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(text.contains("safety: filter on, radius 0.36\n"), "{text}");
    let markdown = std::fs::read_to_string(dir.path().join("comparison.md")).unwrap();
    assert!(
        markdown.contains("Safety filter on, radius 0.36."),
        "{markdown}"
    );
    for printed in [&*text, &markdown] {
        assert!(!printed.contains("0.3600000"), "{printed}");
    }
}

#[test]
fn a_fixed_seed_gives_identical_output() {
    let a = run(&[&target("ring8.json"), "--seed", "3", "--json"]);
    let b = run(&[&target("ring8.json"), "--seed", "3", "--json"]);
    let (mut a, mut b) = (json(&a), json(&b));
    without_times(&mut a);
    without_times(&mut b);
    assert_eq!(a, b);
    let c = run(&[&target("ring8.json"), "--seed", "4", "--json"]);
    let mut c = json(&c);
    without_times(&mut c);
    assert_ne!(a["start"], c["start"], "another seed, another start");
}

#[test]
fn unrealizable_request_targets_the_designed_spectrum_and_says_so() {
    let out = run(&[&target("rgg10.json"), "--json", "--horizon", "20"]);
    let v = json(&out);
    let c = &v["comparison"];
    assert_eq!(c["requested_met"], false);
    let notes = c["notes"].to_string();
    assert!(notes.contains("not met exactly"), "{notes}");
    // Both controllers aim at the designed formation's eigenvalues.
    assert_eq!(v["flow"]["target_eigenvalues"], v["design"]["eigenvalues"]);
    assert_eq!(
        v["direct"]["target_eigenvalues"],
        v["design"]["eigenvalues"]
    );
}

#[test]
fn from_start_file_is_used_and_a_start_violating_the_radius_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let start = dir.path().join("start.json");
    std::fs::write(
        &start,
        "[[0,0],[0.5,0],[1,0],[0,0.5],[0.5,0.5],[1,0.5],[0.25,1]]",
    )
    .unwrap();
    let s = start.to_str().unwrap();
    let out = run(&[
        &target("hex.json"),
        "--from",
        s,
        "--json",
        "--horizon",
        "50",
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert_eq!(json(&out)["start"][6], serde_json::json!([0.25, 1.0]));
    // Robots 0.5 apart against a radius of 0.6: refused, naming the start file.
    let out = run(&[&target("hex.json"), "--from", s, "--safety-radius", "0.6"]);
    assert_bad_input(&out, "start.json", "closer than the safety radius 0.6");
}

/// Without `--out` the CSV alone is on stdout, so `sweep … > runs.csv` is a CSV file: the
/// summary table had followed it there, and CSV readers choked on its rows.
#[test]
fn a_sweep_without_out_prints_only_csv_on_stdout() {
    let out = run(&["sweep", &target("hex.json"), "--seeds", "1..2"]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let csv = String::from_utf8_lossy(&out.stdout);
    // No blank line after the last row (a CSV reader reads it as an empty record).
    assert!(csv.ends_with('\n') && !csv.ends_with("\n\n"), "{csv:?}");
    let rows: Vec<&str> = csv.lines().collect();
    assert_eq!(rows.len(), 3, "{csv}");
    assert!(rows[0].starts_with("seed,"), "{csv}");
    let fields = rows[0].split(',').count();
    assert!(rows.iter().all(|r| r.split(',').count() == fields), "{csv}");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("success rate"), "{err}");
}

#[test]
fn sweep_rows_match_the_bare_command_and_summarise() {
    let dir = tempfile::tempdir().unwrap();
    let out_dir = dir.path().join("sweep");
    let out = run(&[
        "sweep",
        &target("ring8.json"),
        "--seeds",
        "2..4",
        "--out",
        out_dir.to_str().unwrap(),
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(text.contains("success rate"), "{text}");
    let csv = std::fs::read_to_string(out_dir.join("sweep.csv")).unwrap();
    let lines: Vec<&str> = csv.lines().collect();
    assert_eq!(lines.len(), 4, "{csv}");
    assert!(lines[0].starts_with("seed,error,flow_error,direct_error"));
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out_dir.join("summary.json")).unwrap())
            .unwrap();
    assert_eq!(summary["runs"], 3);
    // The row for seed 3 carries what `spectral-design ring8.json --seed 3` reports.
    let bare = json(&run(&[&target("ring8.json"), "--seed", "3", "--json"]));
    let row: Vec<&str> = lines[2].split(',').collect();
    let header: Vec<&str> = lines[0].split(',').collect();
    let cell = |name: &str| row[header.iter().position(|h| *h == name).unwrap()];
    assert_eq!(cell("seed"), "3");
    assert_eq!(cell("error"), "");
    let c = &bare["comparison"];
    for (column, method, key) in [
        ("flow_error", "flow", "max_eigenvalue_error"),
        ("direct_error", "direct", "max_eigenvalue_error"),
        ("flow_min_distance", "flow", "min_distance"),
        ("direct_min_distance", "direct", "min_distance"),
        ("flow_total_path", "flow", "total_path_length"),
        ("direct_total_path", "direct", "total_path_length"),
        ("flow_settling_time", "flow", "settling_time"),
        ("direct_settling_time", "direct", "settling_time"),
        ("flow_evaluations", "flow", "gradient_evaluations"),
        ("design_evaluations", "direct", "gradient_evaluations"),
    ] {
        let v: f64 = cell(column).parse().unwrap();
        assert_eq!(v, c[method][key].as_f64().unwrap(), "{column}");
    }
    assert_eq!(cell("flow_converged"), c["flow"]["converged"].to_string());
}

#[test]
fn an_infeasible_design_is_reported_not_a_panic() {
    // Ten robots 0.5 apart do not fit in the unit square, though no condition of the check
    // proves it; the designer's best effort violates the constraints and design-then-go
    // must still run.
    let dir = tempfile::tempdir().unwrap();
    let t = dir.path().join("pack10.json");
    std::fs::write(
        &t,
        r#"{"dim": 2, "c": 1, "metric": "l2", "moments": [0, 1.5, 1.0], "n": 10,
            "spacing": 0.5, "workspace": {"min": [0, 0], "max": [1, 1]}}"#,
    )
    .unwrap();
    let out = run(&[
        t.to_str().unwrap(),
        "--no-safety",
        "--horizon",
        "20",
        "--json",
    ]);
    let v = json_ok(&out);
    assert_eq!(v["check"]["verdict"], "unknown");
    assert_eq!(v["comparison"]["requested_met"], false);
    assert_eq!(v["direct"]["alignment"]["fits_workspace"], false);
    assert!(
        v["comparison"]["notes"]
            .to_string()
            .contains("does not fit the workspace")
    );
}

#[test]
fn an_unrealizable_target_stops_after_the_check_and_says_why() {
    // Twenty robots 0.5 apart cannot fit in the unit square, and the check proves it:
    // the pipeline reports every stage, stops after the check, exits 0 and says why.
    let dir = tempfile::tempdir().unwrap();
    let t = dir.path().join("pack20.json");
    std::fs::write(
        &t,
        r#"{"dim": 2, "c": 1, "metric": "l2", "moments": [0, 1.5, 1.0], "n": 20,
            "spacing": 0.5, "workspace": {"min": [0, 0], "max": [1, 1]}}"#,
    )
    .unwrap();
    let t = t.to_str().unwrap();
    let out = run(&[t, "--no-safety", "--horizon", "20", "--json"]);
    let v = json_ok(&out);
    assert_eq!(v["check"]["verdict"], "unrealizable");
    for key in ["design", "flow", "direct", "comparison"] {
        assert!(v[key].is_null(), "{key} should not have run: {}", v[key]);
    }
    let stages = v["stages"].as_array().unwrap();
    assert_eq!(stages.len(), 5);
    assert_eq!(stages[0]["status"], "ran");
    for s in &stages[1..] {
        assert_eq!(s["status"], "skipped");
        let why = s["reason"].as_str().unwrap();
        assert!(
            why.contains("unrealizable") && why.contains("spacing fits in workspace"),
            "{why}"
        );
    }
    // The table says the same, and the report files are still written.
    let dir_out = dir.path().join("out");
    let out = run(&[t, "--no-safety", "--out", dir_out.to_str().unwrap()]);
    assert_eq!(out.status.code(), Some(0));
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(text.contains("check:  unrealizable"), "{text}");
    assert!(text.contains("design: SKIPPED: the check proves"), "{text}");
    assert!(dir_out.join("report.json").is_file() && dir_out.join("comparison.md").is_file());
}

#[test]
fn the_hexagon_with_an_impossible_spacing_stops_after_the_check() {
    // Issue 9: the hexagon's eigenvalues with spacing 1.5 are unrealizable; the bare
    // command used to run the flow anyway and die with a non-finite error, exit 1.
    let dir = tempfile::tempdir().unwrap();
    let t = dir.path().join("hex-spaced.json");
    std::fs::write(
        &t,
        r#"{"dim": 2, "c": 1, "metric": "l2", "spacing": 1.5, "eigenvalues":
            [-0.5172524, -0.4771212, -0.4094749, -0.4094749, 0.0556347, 0.0556347, 1.7020238]}"#,
    )
    .unwrap();
    let out = run(&[t.to_str().unwrap(), "--json"]);
    let v = json_ok(&out);
    assert_eq!(v["check"]["verdict"], "unrealizable");
    assert!(v["flow"].is_null() && v["direct"].is_null());
}

#[test]
fn pipeline_library_reports_the_flow_moments_and_designed_target() {
    let t = Target::load(target("hex-moments4.json").as_ref()).unwrap();
    let settings = PipelineSettings::for_target(&t).with_horizon(50.0).unwrap();
    let run = pipeline::run(&t, None, &settings).unwrap();
    assert_eq!(run.report.flow.as_ref().unwrap().moments_matched, 4);
    let c = run.report.comparison.as_ref().unwrap();
    assert_eq!(c.flow_moments, 4);
    assert!(c.safety_radius.is_none());
    let (flow, direct) = (run.flow.unwrap(), run.direct.unwrap());
    assert_eq!(flow.states.len(), flow.times.len());
    assert_eq!(direct.states.len(), direct.times.len());
}

#[test]
fn bad_input_exits_2_with_one_line() {
    let hex = target("hex.json");
    let dir = tempfile::tempdir().unwrap();
    let wrong = dir.path().join("wrong.json");
    std::fs::write(&wrong, "[[0,0],[1,0]]").unwrap();
    let wrong = wrong.to_str().unwrap();
    let far = dir.path().join("far.json");
    std::fs::write(&far, "[[0,0],[1e160,0],[0,1],[1,1],[2,2],[3,3],[4,4]]").unwrap();
    let far = far.to_str().unwrap();
    let cases: Vec<(Vec<&str>, &str, &str)> = vec![
        (vec!["missing.json"], "missing.json", "cannot read file"),
        (vec![&hex, "--moments", "99"], "hex.json", "outside 1..=7"),
        (
            vec![&hex, "--max-speed", "2"],
            "hex.json",
            "need the safety filter",
        ),
        (vec![&hex, "--from", wrong], "wrong.json", "2 robots"),
        (
            vec![&hex, "--from", "nowhere.json"],
            "nowhere.json",
            "cannot read file",
        ),
        (
            vec!["sweep", &hex, "--seeds", "a..b"],
            "hex.json",
            "not a seed",
        ),
        (vec!["sweep", &hex, "--seeds", "5..2"], "hex.json", "empty"),
        (
            vec!["sweep", "missing.json", "--seeds", "1..2"],
            "missing.json",
            "cannot read",
        ),
        (
            vec!["sweep", &hex, "--seeds", "0..18446744073709551615"],
            "hex.json",
            "at most 1000000",
        ),
        (vec![&hex, "--from", far], "far.json", "within ±1e6"),
    ];
    for (args, file, needle) in cases {
        let out = run(&args);
        assert_bad_input(&out, file, needle);
    }
    // Flag values that can never be right are refused by the command line, naming the flag.
    for (args, flag, needle) in [
        (vec![&hex, "--moments", "0"], "--moments", "at least 1"),
        (
            vec![&hex, "--horizon", "-1"],
            "--horizon",
            "finite number > 0",
        ),
        (vec![&hex, "--starts", "0"], "--starts", "at least 1"),
        (vec![&hex, "--safety-radius", "0"], "--safety-radius", "> 0"),
        (
            vec![&hex, "--safety-radius", "0.1", "--max-speed", "-2"],
            "--max-speed",
            "> 0",
        ),
        (
            vec!["sweep", &hex, "--seeds", "1..2", "--safety-gain", "inf"],
            "--safety-gain",
            "finite",
        ),
    ] {
        assert_flag_error(&run(&args), flag, needle);
    }
    // An output directory that cannot be written: refused before any work, nothing left.
    let blocker = dir.path().join("file");
    std::fs::write(&blocker, "x").unwrap();
    let out = run(&[&hex, "--out", blocker.join("sub").to_str().unwrap()]);
    assert_eq!(
        out.status.code(),
        Some(2),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(String::from_utf8_lossy(&out.stderr).contains("cannot write output"));
}

/// A workspace too tight for random sequential addition still gets a start when a
/// lattice fits: the hexagon with spacing 1 in its own bounding box (7 robots 0.9 apart
/// in 2 × 1.73) was refused ("cannot draw 7 robots 0.9 apart at random"), and `sweep`,
/// which takes no `--from`, could not run it at all. In 1-D and 3-D the same.
#[test]
fn a_tight_workspace_gets_a_lattice_start() {
    use spectral_design::Workspace;
    use spectral_design::control::safety::min_euclidean_distance;
    use spectral_design::pipeline::random_safe_start;
    let h = 3f64.sqrt() / 2.0;
    for (n, r, min, max) in [
        (7, 0.9, vec![-1.0, -h], vec![1.0, h]),
        (5, 0.24, vec![0.0], vec![1.0]),
        (14, 0.5, vec![0.0; 3], vec![1.0; 3]),
    ] {
        let d = min.len();
        let w = Workspace::new(min.clone(), max.clone()).unwrap();
        let model =
            spectral_design::NetworkModel::new(d, 1.0, spectral_design::Metric::L2).unwrap();
        for seed in 1..=3 {
            let f = random_safe_start(&model, n, seed, Some(r), Some(&w))
                .unwrap_or_else(|e| panic!("{n} robots in {d}-D: {e}"));
            assert!(min_euclidean_distance(f.coords(), d).0 >= r);
            for (k, v) in f.coords().iter().enumerate() {
                assert!(*v >= min[k % d] && *v <= max[k % d], "{v} outside");
            }
        }
    }
    // More than the densest lattice holds is still refused.
    let w = Workspace::new(vec![0.0, 0.0], vec![1.0, 1.0]).unwrap();
    let plane = spectral_design::NetworkModel::new(2, 1.0, spectral_design::Metric::L2).unwrap();
    assert!(random_safe_start(&plane, 30, 1, Some(0.3), Some(&w)).is_err());
}
