//! viewer.html: `flow --out` and the pipeline's `--out` write one self-contained page;
//! its embedded data parse and agree with the trajectories written beside it.

mod common;

use common::*;

/// The embedded JSON of a viewer page.
fn embedded(html: &str) -> serde_json::Value {
    let open = r#"<script type="application/json" id="data">"#;
    let start = html.find(open).expect("the data element") + open.len();
    let end = start
        + html[start..]
            .find("</script>")
            .expect("the data element ends");
    serde_json::from_str(&html[start..end]).expect("the embedded data are JSON")
}

/// The last sample of a trajectory CSV (rows `t, robot, x, y[, z]`), stacked.
fn last_sample(csv: &str, n: usize) -> Vec<f64> {
    let lines: Vec<&str> = csv.trim_end().lines().collect();
    lines[lines.len() - n..]
        .iter()
        .flat_map(|l| {
            l.split(',')
                .skip(2)
                .map(|v| v.trim().parse::<f64>().unwrap())
        })
        .collect()
}

fn floats(v: &serde_json::Value) -> Vec<f64> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap())
        .collect()
}

/// Nothing in the page is fetched: no URLs, no external scripts, styles or images.
fn assert_self_contained(html: &str) {
    for needle in ["http://", "https://", "src=", "@import", "url(", "<link"] {
        assert!(!html.contains(needle), "viewer.html contains {needle:?}");
    }
}

/// The page's script, checked by Node's parser when Node is installed.
fn assert_script_parses(html: &str, dir: &std::path::Path) {
    let Ok(out) = std::process::Command::new("node").arg("--version").output() else {
        eprintln!("node is not installed: the script's syntax is not checked");
        return;
    };
    assert!(out.status.success());
    let marker = "<script>\n";
    let start = html.rfind(marker).unwrap() + marker.len();
    let end = start + html[start..].find("</script>").unwrap();
    let file = dir.join("viewer.js");
    std::fs::write(&file, &html[start..end]).unwrap();
    let check = std::process::Command::new("node")
        .arg("--check")
        .arg(&file)
        .output()
        .unwrap();
    assert!(
        check.status.success(),
        "{}",
        String::from_utf8_lossy(&check.stderr)
    );
}

/// Run the binary with `args` and `--out DIR`, expecting exit 0; the page it wrote.
fn viewer_of(args: &[&str], out: &std::path::Path) -> String {
    let o = run(&[args, &["--out", out.to_str().unwrap()]].concat());
    assert_eq!(
        o.status.code(),
        Some(0),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    std::fs::read_to_string(out.join("viewer.html")).unwrap()
}

#[test]
fn the_pipeline_writes_a_viewer_of_both_motions() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out");
    let o = run(&[
        &target("hex.json"),
        "--out",
        out.to_str().unwrap(),
        "--json",
    ]);
    let report = json_ok(&o);
    let html = std::fs::read_to_string(out.join("viewer.html")).unwrap();
    assert_self_contained(&html);
    assert_script_parses(&html, dir.path());
    let data = embedded(&html);
    assert_eq!(data["n"], 7);
    assert_eq!(data["dim"], 2);
    let times = floats(&data["times"]);
    assert!(times.len() >= 30 && times.len() <= 600, "{}", times.len());
    assert!(times.windows(2).all(|w| w[0] < w[1]));
    assert_eq!(times[0], 0.0);
    let motions = data["motions"].as_array().unwrap();
    let names: Vec<&str> = motions
        .iter()
        .map(|m| m["name"].as_str().unwrap())
        .collect();
    assert_eq!(names, ["gradient flow", "design then go"]);
    // The target is the designed formation's spectrum, as in the report.
    let want = floats(&data["target_eigenvalues"]);
    assert_eq!(want.len(), 7);
    for (m, csv) in motions
        .iter()
        .zip(["flow_trajectory.csv", "direct_trajectory.csv"])
    {
        let x = m["x"].as_array().unwrap();
        assert_eq!(x.len(), times.len());
        assert!(x.iter().all(|f| f.as_array().unwrap().len() == 14));
        // The last frame is where the motion ended, as in its CSV.
        let last = floats(x.last().unwrap());
        let row = last_sample(&std::fs::read_to_string(out.join(csv)).unwrap(), 7);
        assert_eq!(row.len(), 14);
        for (a, b) in last.iter().zip(&row) {
            assert!((a - b).abs() <= 1e-9 * (1.0 + b.abs()), "{a} vs {b}");
        }
        // The error series is the eigenvalue error of each frame's formation.
        let values = m["eigenvalues"].as_array().unwrap();
        let error = floats(&m["error"]);
        assert_eq!(values.len(), times.len());
        for (v, e) in values.iter().zip(&error) {
            let v = floats(v);
            let max = v
                .iter()
                .zip(&want)
                .map(|(a, b)| (a - b).abs())
                .fold(0.0, f64::max);
            assert!((max - e).abs() <= 1e-12, "{max} vs {e}");
        }
    }
    // The flow's final error in the page is the report's.
    let flow_error = *floats(&motions[0]["error"]).last().unwrap();
    let reported = report["flow"]["max_eigenvalue_error"].as_f64().unwrap();
    assert!(
        (flow_error - reported).abs() <= 1e-9,
        "{flow_error} vs {reported}"
    );
    // The motion happens early: most frames come before t = 30 of the 2000 horizon.
    let early = times.iter().filter(|&&t| t < 30.0).count();
    assert!(
        early * 2 > times.len(),
        "{early} of {} frames before t = 30",
        times.len()
    );
}

#[test]
fn flow_out_writes_a_viewer_of_the_flow() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("flow");
    let html = viewer_of(&["flow", &target("cube-l1.json"), "--horizon", "50"], &out);
    assert_self_contained(&html);
    let data = embedded(&html);
    assert_eq!(data["dim"], 3);
    assert_eq!(data["metric"], "l1");
    let motions = data["motions"].as_array().unwrap();
    assert_eq!(motions.len(), 1);
    assert_eq!(motions[0]["name"], "gradient flow");
    let frames = motions[0]["x"].as_array().unwrap();
    assert!(frames.iter().all(|f| f.as_array().unwrap().len() == 24));
    // Robots move: the first and last frames differ.
    assert_ne!(frames.first(), frames.last());
}

#[test]
fn a_title_cannot_break_out_of_the_page() {
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("t.json");
    std::fs::write(
        &file,
        r#"{"name": "</script><b>x</b>", "dim": 2, "c": 1, "metric": "l2",
            "formation": [[0, 0], [1, 0], [0, 1]]}"#,
    )
    .unwrap();
    let out = dir.path().join("out");
    let html = viewer_of(&[file.to_str().unwrap(), "--horizon", "5"], &out);
    assert_eq!(html.matches("</script>").count(), 2);
    assert_eq!(embedded(&html)["title"], "</script><b>x</b>");
}
