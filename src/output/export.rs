//! Output files. Every file is written to a temporary sibling and renamed into place, so
//! a reader never sees half a file and an interrupted run leaves the old file intact.

use crate::output::viewer::{ViewerMotion, ViewerTarget};
use std::io::Write;
use std::path::{Path, PathBuf};

use thiserror::Error;

/// An output file or directory that could not be written.
#[derive(Debug, Error)]
#[error("{}", path.display())]
pub struct ExportError {
    /// The file or directory.
    pub path: PathBuf,
    /// Why.
    #[source]
    pub source: std::io::Error,
}

/// Serialize an optional error as its message (or `null`), as the JSON reports show it.
pub(crate) fn display_or_null<S: serde::Serializer, E: std::fmt::Display>(
    e: &Option<E>,
    s: S,
) -> Result<S::Ok, S::Error> {
    match e {
        Some(e) => s.collect_str(e),
        None => s.serialize_none(),
    }
}

/// Write `contents` to `path` atomically: a temporary file in the same directory, flushed
/// to disk, then renamed over `path`.
///
/// ```
/// let dir = tempfile::tempdir().unwrap();
/// let p = dir.path().join("out.txt");
/// spectral_design::output::export::write_atomic(&p, b"hello").unwrap();
/// assert_eq!(std::fs::read(&p).unwrap(), b"hello");
/// ```
pub fn write_atomic(path: &Path, contents: &[u8]) -> Result<(), ExportError> {
    let err = |source| ExportError {
        path: path.to_path_buf(),
        source,
    };
    let dir = path
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    let name = path
        .file_name()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default();
    let tmp = dir.join(format!(".{name}.{}.tmp", std::process::id()));
    let result = (|| {
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(contents)?;
        f.sync_all()?;
        std::fs::rename(&tmp, path)
    })();
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result.map_err(err)
}

/// Create an output directory (and its parents), with an error naming it.
///
/// ```
/// let dir = tempfile::tempdir().unwrap();
/// spectral_design::output::export::ensure_dir(&dir.path().join("a/b")).unwrap();
/// ```
pub fn ensure_dir(dir: &Path) -> Result<(), ExportError> {
    std::fs::create_dir_all(dir).map_err(|source| ExportError {
        path: dir.to_path_buf(),
        source,
    })
}

/// Pretty JSON in which every array of plain numbers stays on one line, so a formation
/// reads as one robot per line.
///
/// ```
/// let v = serde_json::json!({"formation": [[0.0, 1.0], [2.0, 3.0]]});
/// let s = spectral_design::output::export::to_json_pretty(&v);
/// assert!(s.contains("[0.0, 1.0]"));
/// assert_eq!(serde_json::from_str::<serde_json::Value>(&s).unwrap(), v);
/// ```
pub fn to_json_pretty(value: &serde_json::Value) -> String {
    let mut out = String::new();
    write_value(value, 0, &mut out);
    out.push('\n');
    out
}

fn write_value(value: &serde_json::Value, indent: usize, out: &mut String) {
    use serde_json::Value;
    let pad = |k: usize| "  ".repeat(k);
    match value {
        Value::Array(items) if items.iter().all(|v| !v.is_array() && !v.is_object()) => {
            let parts: Vec<String> = items.iter().map(Value::to_string).collect();
            out.push('[');
            out.push_str(&parts.join(", "));
            out.push(']');
        }
        Value::Array(items) => {
            out.push_str("[\n");
            for (i, v) in items.iter().enumerate() {
                out.push_str(&pad(indent + 1));
                write_value(v, indent + 1, out);
                out.push_str(if i + 1 < items.len() { ",\n" } else { "\n" });
            }
            out.push_str(&pad(indent));
            out.push(']');
        }
        Value::Object(map) if !map.is_empty() => {
            out.push_str("{\n");
            for (i, (k, v)) in map.iter().enumerate() {
                out.push_str(&pad(indent + 1));
                out.push_str(&Value::String(k.clone()).to_string());
                out.push_str(": ");
                write_value(v, indent + 1, out);
                out.push_str(if i + 1 < map.len() { ",\n" } else { "\n" });
            }
            out.push_str(&pad(indent));
            out.push('}');
        }
        other => out.push_str(&other.to_string()),
    }
}

/// Check that `dir` can take output files before any work is done: create it and write
/// and remove a probe file. Fails with an error naming the directory.
pub fn prepare_dir(dir: &Path) -> Result<(), ExportError> {
    ensure_dir(dir)?;
    let probe = dir.join(format!(".spectral-design-probe.{}", std::process::id()));
    write_atomic(&probe, b"").map_err(|e| ExportError {
        path: dir.to_path_buf(),
        source: e.source,
    })?;
    let _ = std::fs::remove_file(&probe);
    Ok(())
}

/// A trajectory as CSV: one row per recorded time and robot, `t,robot,x[,y[,z]]`.
///
/// ```
/// let csv = spectral_design::output::export::trajectory_csv(&[0.0, 1.0], &[vec![0.0, 1.0], vec![0.5, 1.5]], 1);
/// assert_eq!(csv.lines().next(), Some("t,robot,x"));
/// assert_eq!(csv.lines().count(), 5);
/// ```
pub fn trajectory_csv(times: &[f64], states: &[Vec<f64>], dim: usize) -> String {
    let axes = ["x", "y", "z"];
    let mut s = format!("t,robot,{}\n", axes[..dim].join(","));
    for (t, x) in times.iter().zip(states) {
        for (i, p) in x.chunks(dim).enumerate() {
            let coords: Vec<String> = p.iter().map(|v| format!("{v}")).collect();
            s.push_str(&format!("{t},{i},{}\n", coords.join(",")));
        }
    }
    s
}

/// Positions as CSV, `robot,x[,y[,z]]`.
///
/// ```
/// let csv = spectral_design::output::export::positions_csv(&[0.0, 1.0, 2.0, 3.0], 2);
/// assert_eq!(csv, "robot,x,y\n0,0,1\n1,2,3\n");
/// ```
pub fn positions_csv(x: &[f64], dim: usize) -> String {
    let axes = ["x", "y", "z"];
    let mut s = format!("robot,{}\n", axes[..dim].join(","));
    for (i, p) in x.chunks(dim).enumerate() {
        let coords: Vec<String> = p.iter().map(|v| format!("{v}")).collect();
        s.push_str(&format!("{i},{}\n", coords.join(",")));
    }
    s
}

/// The file in an output directory that lists, one name per line, what the last
/// [`write_all`] wrote there.
pub const MANIFEST: &str = ".spectral-design-files";

/// Write several files into `dir`, each atomically. Files are first written under
/// temporary names and renamed only when every one has been written, so a failure leaves
/// no partial set behind.
///
/// Files an earlier call wrote into `dir` (its [`MANIFEST`]) that this one does not
/// rewrite are removed, so a directory holds one run: a pipeline run of another target,
/// or `optimize --keep 1` after `--keep 3`, had left the earlier run's trajectories or
/// `solution-2.json` beside the new report. Nothing the manifest does not list is
/// touched.
///
/// ```
/// use spectral_design::output::export::write_all;
/// let dir = tempfile::tempdir().unwrap();
/// write_all(dir.path(), &[("a.txt".into(), b"1".to_vec()), ("b.txt".into(), b"2".to_vec())]).unwrap();
/// std::fs::write(dir.path().join("mine.txt"), "kept").unwrap();
/// write_all(dir.path(), &[("a.txt".into(), b"3".to_vec())]).unwrap();
/// assert!(!dir.path().join("b.txt").exists());
/// assert!(dir.path().join("mine.txt").exists());
/// assert_eq!(std::fs::read_to_string(dir.path().join("a.txt")).unwrap(), "3");
/// ```
pub fn write_all(dir: &Path, files: &[(String, Vec<u8>)]) -> Result<Vec<PathBuf>, ExportError> {
    write_all_keeping(dir, files, &[])
}

/// [`write_all`], never removing one of `inputs`: the files the run read. A run on
/// `DIR/formation.json` with `--out DIR` had deleted its own target, listed by the run
/// that wrote it.
///
/// ```
/// use spectral_design::output::export::write_all_keeping;
/// let dir = tempfile::tempdir().unwrap();
/// let f = |name: &str| (name.to_string(), b"1".to_vec());
/// write_all_keeping(dir.path(), &[f("a.txt"), f("start.json")], &[]).unwrap();
/// let start = dir.path().join("start.json");
/// write_all_keeping(dir.path(), &[f("a.txt")], &[start.as_path()]).unwrap();
/// assert!(start.exists());
/// ```
pub fn write_all_keeping(
    dir: &Path,
    files: &[(String, Vec<u8>)],
    inputs: &[&Path],
) -> Result<Vec<PathBuf>, ExportError> {
    let earlier = std::fs::read_to_string(dir.join(MANIFEST)).unwrap_or_default();
    let written = write_staged(dir, files)?;
    let inputs: Vec<PathBuf> = inputs
        .iter()
        .filter_map(|p| std::fs::canonicalize(p).ok())
        .collect();
    for name in earlier.lines() {
        // Only plain names in `dir` are ours to remove: a manifest edited by hand must not
        // reach outside it.
        let plain = Path::new(name).file_name().is_some_and(|f| f == name)
            && !name.starts_with('.')
            && !files.iter().any(|(n, _)| n == name);
        let stale = dir.join(name);
        let read_by_this_run = std::fs::canonicalize(&stale).is_ok_and(|c| inputs.contains(&c));
        if plain && stale.is_file() && !read_by_this_run {
            let _ = std::fs::remove_file(stale);
        }
    }
    // The run's files are written; a manifest that cannot be (a directory of that name)
    // only means the next run removes nothing.
    let manifest: String = files.iter().map(|(n, _)| format!("{n}\n")).collect();
    let _ = write_staged(dir, &[(MANIFEST.to_string(), manifest.into_bytes())]);
    Ok(written)
}

/// [`write_all`] without the manifest: stage every file, then rename them all.
fn write_staged(dir: &Path, files: &[(String, Vec<u8>)]) -> Result<Vec<PathBuf>, ExportError> {
    let staged: Vec<(PathBuf, PathBuf)> = files
        .iter()
        .map(|(name, _)| {
            (
                dir.join(format!(".{name}.{}.part", std::process::id())),
                dir.join(name),
            )
        })
        .collect();
    let cleanup = |upto: usize| {
        for (tmp, _) in &staged[..upto] {
            let _ = std::fs::remove_file(tmp);
        }
    };
    for (k, ((_, contents), (tmp, _))) in files.iter().zip(&staged).enumerate() {
        let written = (|| {
            let mut f = std::fs::File::create(tmp)?;
            f.write_all(contents)?;
            f.sync_all()
        })();
        if let Err(source) = written {
            cleanup(k + 1);
            return Err(ExportError {
                path: tmp.clone(),
                source,
            });
        }
    }
    for (k, (tmp, dst)) in staged.iter().enumerate() {
        if let Err(source) = std::fs::rename(tmp, dst) {
            for (t, _) in &staged[k..] {
                let _ = std::fs::remove_file(t);
            }
            return Err(ExportError {
                path: dst.clone(),
                source,
            });
        }
    }
    Ok(staged.into_iter().map(|(_, d)| d).collect())
}

/// A formation of `target` drawn with its weighted edges and the target's workspace.
fn formation_picture(target: &crate::Target, title: &str, x: &[f64]) -> String {
    picture(&target.model, &target.constraints, title, x)
}

/// A formation under `model` drawn with its weighted edges and the workspace, if any.
fn picture(
    model: &crate::NetworkModel,
    constraints: &crate::Constraints,
    title: &str,
    x: &[f64],
) -> String {
    let ws = constraints
        .workspace
        .as_ref()
        .map(|w| (w.min.as_slice(), w.max.as_slice()));
    crate::output::plot::formation_svg(title, model.dim, x, &model.adjacency(x), ws)
}

/// The files `optimize --out` writes for an objective target: the formation as a
/// Laplacian formation target (re-checkable), its CSV and picture, and the report.
pub fn objective_design_files(
    target: &crate::model::target::ObjectiveTarget,
    report: &crate::design::connectivity::ConnectivityReport,
) -> Vec<(String, Vec<u8>)> {
    let d = target.model.dim;
    let x: Vec<f64> = report.formation.concat();
    let f = crate::Formation::new(d, x.clone()).expect("the designer keeps the shape");
    let name = format!("{} — designed formation", target.display_name());
    let title = format!(
        "Designed formation, λ₂ = {:.6} (edge width ∝ weight)",
        report.algebraic_connectivity
    );
    vec![
        (
            "formation.json".into(),
            to_json_pretty(&target.formation_json(&f, &name)).into_bytes(),
        ),
        ("formation.csv".into(), positions_csv(&x, d).into_bytes()),
        (
            "formation.svg".into(),
            picture(&target.model, &target.constraints, &title, &x).into_bytes(),
        ),
        (
            "report.json".into(),
            to_json_pretty(&serde_json::to_value(report).expect("reports serialize")).into_bytes(),
        ),
    ]
}

/// The files the pipeline's `--out` writes for an objective target: the report, the
/// designed formation as a target file, the design-then-go trajectory and the designed
/// and final formations drawn.
pub fn objective_pipeline_files(
    target: &crate::model::target::ObjectiveTarget,
    run: &crate::pipeline::ObjectiveRun,
) -> Vec<(String, Vec<u8>)> {
    let d = target.model.dim;
    let name = format!("{} — designed formation", target.display_name());
    let last = run.direct.states.last().cloned().unwrap_or_default();
    let designed =
        crate::model::spectrum::eigenvalues(&target.model.spectral_matrix(run.designed.coords()));
    let designed_moments = crate::model::spectrum::moments(&designed, 4);
    let viewer = crate::output::viewer::viewer_html(
        &ViewerTarget {
            title: &target.display_name(),
            model: &target.model,
            eigenvalues: Some(&designed),
            moments: &designed_moments,
            spacing: target.constraints.spacing,
            workspace: target.constraints.workspace.as_ref(),
        },
        &[ViewerMotion {
            name: "design then go",
            times: &run.direct.times,
            states: &run.direct.states,
        }],
    );
    vec![
        ("viewer.html".into(), viewer.into_bytes()),
        (
            "report.json".into(),
            to_json_pretty(&serde_json::to_value(&run.report).expect("reports serialize"))
                .into_bytes(),
        ),
        (
            "designed_formation.json".into(),
            to_json_pretty(&target.formation_json(&run.designed, &name)).into_bytes(),
        ),
        (
            "direct_trajectory.csv".into(),
            trajectory_csv(&run.direct.times, &run.direct.states, d).into_bytes(),
        ),
        (
            "designed_formation.svg".into(),
            picture(
                &target.model,
                &target.constraints,
                &format!(
                    "Designed formation, λ₂ = {:.6}",
                    run.report.design.algebraic_connectivity
                ),
                run.designed.coords(),
            )
            .into_bytes(),
        ),
        (
            "final_formation.svg".into(),
            picture(
                &target.model,
                &target.constraints,
                &format!(
                    "Where design-then-go stopped, λ₂ = {:.6}",
                    run.report.final_connectivity
                ),
                &last,
            )
            .into_bytes(),
        ),
    ]
}

/// The files `flow --out` writes: the trajectory CSV, the final formation as a target
/// file, the moments m_2..m_4 against time (the paper's Fig. 3 and 5) and the final
/// formation with weighted edges (its Fig. 4).
pub fn flow_files(
    target: &crate::Target,
    flow: &crate::control::flow::Flow,
    prefix: &str,
) -> Vec<(String, Vec<u8>)> {
    use crate::output::plot::{Chart, Series};
    let model = &target.model;
    let d = model.dim;
    let r = &flow.report;
    let final_x: Vec<f64> = r.final_formation.concat();
    let formation = crate::Formation::new(d, final_x.clone()).expect("flow keeps the shape");
    let json = to_json_pretty(&target.formation_json(
        &formation,
        &format!(
            "{} — final formation of the gradient flow",
            target.display_name()
        ),
    ));

    // Thin the path to at most ~1500 points for the moment chart. Each point's moments
    // come from the matrix's powers (one product for m_1..m_4, where an eigendecomposition
    // cost ten times as much at 200 robots), the points on rayon's threads.
    use rayon::prelude::*;
    let mut series: Vec<Series> = Vec::new();
    let picked = thinned(flow.times.len(), 1500);
    let moments: Vec<Vec<f64>> = picked
        .par_iter()
        .map(|&k| {
            crate::model::spectrum::moments_of_matrix(&model.spectral_matrix(&flow.states[k]), 4)
        })
        .collect();
    let mut per_k: Vec<Vec<(f64, f64)>> = vec![Vec::new(); 3];
    for (&k, m) in picked.iter().zip(&moments) {
        for (j, pts) in per_k.iter_mut().enumerate() {
            pts.push((flow.times[k], m[j + 1]));
        }
    }
    let t_end = *flow.times.last().unwrap();
    let t_first = flow.times.iter().copied().find(|t| *t > 0.0).unwrap_or(1.0);
    for (j, pts) in per_k.into_iter().enumerate() {
        let k = j + 2;
        series.push(Series {
            name: format!("m_{k}"),
            points: pts,
            marker: None,
            dashed: false,
            colour: j,
        });
        if let Some(target_m) = r.target_moments.get(k - 1) {
            series.push(Series {
                name: format!("m*_{k}"),
                points: vec![(t_first, *target_m), (t_end, *target_m)],
                marker: None,
                dashed: true,
                colour: j,
            });
        }
    }
    let chart = series
        .into_iter()
        .fold(
            Chart::new(
                &format!(
                    "Spectral moments along the flow — {}",
                    target.display_name()
                ),
                "t (log scale)",
                "moment",
            ),
            Chart::series,
        )
        .log_x()
        .to_svg();
    let picture = formation_picture(target, "Final formation (edge width ∝ weight)", &final_x);
    vec![
        (
            format!("{prefix}trajectory.csv"),
            trajectory_csv(&flow.times, &flow.states, d).into_bytes(),
        ),
        (format!("{prefix}final_formation.json"), json.into_bytes()),
        (format!("{prefix}moments.svg"), chart.into_bytes()),
        (format!("{prefix}formation.svg"), picture.into_bytes()),
        (
            format!("{prefix}viewer.html"),
            crate::output::viewer::viewer_html(
                &ViewerTarget {
                    title: &target.display_name(),
                    model,
                    eigenvalues: r.target_eigenvalues.as_deref(),
                    moments: &r.target_moments,
                    spacing: target.constraints.spacing,
                    workspace: target.constraints.workspace.as_ref(),
                },
                &[ViewerMotion {
                    name: "gradient flow",
                    times: &flow.times,
                    states: &flow.states,
                }],
            )
            .into_bytes(),
        ),
    ]
}

/// The files `optimize --out` writes: the best formation as a target file, its positions
/// as CSV, a picture with weighted edges, target against achieved eigenvalues, and each
/// further distinct solution as `solution-K.json` / `.csv`.
pub fn design_files(
    target: &crate::Target,
    report: &crate::design::optimizer::DesignReport,
) -> Vec<(String, Vec<u8>)> {
    use crate::output::plot::{Chart, Marker, Series};
    let d = target.model.dim;
    let mut files = Vec::new();
    for (k, rows) in report.solutions.iter().enumerate() {
        let x: Vec<f64> = rows.concat();
        let f = crate::Formation::new(d, x.clone()).expect("solutions keep the shape");
        let stem = if k == 0 {
            "formation".to_string()
        } else {
            format!("solution-{}", k + 1)
        };
        let name = format!("{} — designed formation {}", target.display_name(), k + 1);
        files.push((
            format!("{stem}.json"),
            to_json_pretty(&target.formation_json(&f, &name)).into_bytes(),
        ));
        files.push((format!("{stem}.csv"), positions_csv(&x, d).into_bytes()));
        if k == 0 {
            let svg = formation_picture(target, "Designed formation (edge width ∝ weight)", &x);
            files.push(("formation.svg".into(), svg.into_bytes()));
        }
    }
    let achieved: Vec<(f64, f64)> = report
        .eigenvalues
        .iter()
        .enumerate()
        .map(|(i, v)| ((i + 1) as f64, *v))
        .collect();
    let mut chart = Chart::new(
        "Target and achieved eigenvalues",
        "index (ascending)",
        "eigenvalue",
    );
    if let Some(t) = &report.target_eigenvalues {
        chart = chart.series(Series {
            name: "target".into(),
            points: t
                .iter()
                .enumerate()
                .map(|(i, v)| ((i + 1) as f64, *v))
                .collect(),
            marker: Some(Marker::Ring),
            dashed: false,
            colour: 2,
        });
    }
    chart = chart.series(Series {
        name: "achieved".into(),
        points: achieved,
        marker: Some(Marker::Disc),
        dashed: false,
        colour: 0,
    });
    files.push(("eigenvalues.svg".into(), chart.to_svg().into_bytes()));
    if let Some(t) = &report.target_eigenvalues {
        files.push((
            "eigenvalue_errors.svg".into(),
            eigenvalue_errors_svg(t, &[("achieved", &report.eigenvalues, 0)]).into_bytes(),
        ));
    }
    files
}

/// The differences `λ_i − λ*_i` by index, one marker series per formation: the chart of
/// the eigenvalues themselves squashes them under the largest eigenvalue, and they are
/// what a design is judged by.
fn eigenvalue_errors_svg(target: &[f64], achieved: &[(&str, &[f64], usize)]) -> String {
    use crate::output::plot::{Chart, Marker, Series};
    let k = achieved.len().max(1) as f64;
    let mut chart = Chart::new(
        "Eigenvalue errors λ_i − λ*_i",
        "index (ascending)",
        "λ_i − λ*_i",
    )
    .series(Series {
        name: String::new(),
        points: vec![(0.5, 0.0), (target.len() as f64 + 0.5, 0.0)],
        marker: None,
        dashed: true,
        colour: 8,
    });
    for (j, (name, values, colour)) in achieved.iter().enumerate() {
        // Side by side within each index, so coinciding markers stay visible.
        let shift = 0.3 * (j as f64 - (k - 1.0) / 2.0) / k;
        chart = chart.series(Series {
            name: name.to_string(),
            points: values
                .iter()
                .zip(target)
                .enumerate()
                .map(|(i, (a, b))| ((i + 1) as f64 + shift, a - b))
                .collect(),
            marker: Some(Marker::Disc),
            dashed: false,
            colour: *colour,
        });
    }
    chart.to_svg()
}

/// Histograms of the final max eigenvalue errors of a sweep, both methods, over decades
/// of the error (a run with error 0 counts in the lowest bin). Runs that failed are left
/// out.
pub fn sweep_errors_svg(rows: &[crate::pipeline::SweepRow], tolerance: f64) -> String {
    use crate::output::plot::{Chart, Series};
    let ok: Vec<&crate::pipeline::SweepRow> = rows.iter().filter(|r| r.error.is_none()).collect();
    let logs = |f: &dyn Fn(&crate::pipeline::SweepRow) -> f64| -> Vec<f64> {
        ok.iter()
            .map(|r| f(r))
            .filter(|e| e.is_finite())
            .map(|e| e.max(1e-16).log10())
            .collect()
    };
    let flow = logs(&|r| r.flow_error);
    let direct = logs(&|r| r.direct_error);
    let all: Vec<f64> = flow.iter().chain(&direct).copied().collect();
    let lo = all.iter().copied().fold(f64::INFINITY, f64::min).floor();
    let hi = all
        .iter()
        .copied()
        .fold(f64::NEG_INFINITY, f64::max)
        .floor()
        + 1.0;
    let (lo, hi) = if lo.is_finite() && hi > lo {
        (lo, hi)
    } else {
        (-16.0, 0.0)
    };
    // Half-decade bins; each histogram drawn as a step outline.
    let width = 0.5;
    let bins = ((hi - lo) / width).round().max(1.0) as usize;
    let steps = |values: &[f64]| -> Vec<(f64, f64)> {
        let mut count = vec![0usize; bins];
        for v in values {
            let b = (((v - lo) / width).floor().max(0.0) as usize).min(bins - 1);
            count[b] += 1;
        }
        let mut pts = vec![(10f64.powf(lo), 0.0)];
        for (b, c) in count.iter().enumerate() {
            let (x0, x1) = (lo + b as f64 * width, lo + (b + 1) as f64 * width);
            pts.push((10f64.powf(x0), *c as f64));
            pts.push((10f64.powf(x1), *c as f64));
        }
        pts.push((10f64.powf(hi), 0.0));
        pts
    };
    let top = ok.len().max(1) as f64;
    Chart::new(
        &format!("Final max eigenvalue errors of {} runs", ok.len()),
        "max |λ_i − λ*_i| at the end (log scale)",
        "runs",
    )
    .log_x()
    .series(Series {
        name: "gradient flow".into(),
        points: steps(&flow),
        marker: None,
        dashed: false,
        colour: 0,
    })
    .series(Series {
        name: "design then go".into(),
        points: steps(&direct),
        marker: None,
        dashed: true,
        colour: 1,
    })
    .series(Series {
        name: format!("tolerance {tolerance}"),
        points: if tolerance > 0.0 {
            vec![(tolerance, 0.0), (tolerance, top)]
        } else {
            Vec::new()
        },
        marker: None,
        dashed: true,
        colour: 8,
    })
    .to_svg()
}

/// At most `limit` evenly spaced indices of `0..len`, always with the last.
fn thinned(len: usize, limit: usize) -> Vec<usize> {
    let stride = len.div_ceil(limit).max(1);
    let mut picked: Vec<usize> = (0..len).step_by(stride).collect();
    if picked.last() != Some(&(len - 1)) {
        picked.push(len - 1);
    }
    picked
}

/// A recorded motion of the pipeline, for the plots.
struct Drawn<'a> {
    label: &'a str,
    times: &'a [f64],
    states: &'a [Vec<f64>],
    dashed: bool,
    colour: usize,
}

/// The motions a pipeline run recorded: the flow and design-then-go, when they ran.
fn drawn(run: &crate::pipeline::PipelineRun) -> Vec<Drawn<'_>> {
    let mut out = Vec::new();
    if let Some(f) = &run.flow {
        out.push(Drawn {
            label: "gradient flow",
            times: &f.times,
            states: &f.states,
            dashed: false,
            colour: 0,
        });
    }
    if let Some(d) = &run.direct {
        out.push(Drawn {
            label: "design then go",
            times: &d.times,
            states: &d.states,
            dashed: true,
            colour: 1,
        });
    }
    out
}

/// Both sets of trajectories over the workspace, with equal scales on both axes (position
/// against time in one dimension; three projections in three), with the start and final
/// positions marked. Robots have one colour each; the markers are dark grey, told apart
/// by shape, so that no robot's colour is a marker's.
fn trajectories_svg(run: &crate::pipeline::PipelineRun, d: usize) -> String {
    let planes: &[(usize, usize)] = match d {
        3 => &[(0, 1), (0, 2), (1, 2)],
        _ => &[(0, 1)],
    };
    let panels: Vec<String> = planes
        .iter()
        .map(|&plane| trajectories_panel(run, d, plane))
        .collect();
    crate::output::plot::side_by_side(&panels)
}

/// One projection of [`trajectories_svg`], on coordinates `plane`.
fn trajectories_panel(
    run: &crate::pipeline::PipelineRun,
    d: usize,
    plane: (usize, usize),
) -> String {
    use crate::output::plot::{Chart, Marker, ROBOT_COLOURS, Series};
    const AXES: [&str; 3] = ["x", "y", "z"];
    let (x_label, y_label) = if d == 1 {
        ("t", "x")
    } else {
        (AXES[plane.0], AXES[plane.1])
    };
    let title = match d {
        3 => format!(
            "Trajectories on {}–{}: flow solid, design-then-go dashed",
            AXES[plane.0], AXES[plane.1]
        ),
        _ => "Trajectories: gradient flow solid, design then go dashed".to_string(),
    };
    let mut chart = Chart::new(&title, x_label, y_label);
    if d > 1 {
        chart = chart.equal_aspect();
    }
    let point = |t: f64, x: &[f64], i: usize| {
        if d == 1 {
            (t, x[i])
        } else {
            (x[i * d + plane.0], x[i * d + plane.1])
        }
    };
    let start: Vec<f64> = run.report.start.concat();
    let n = start.len() / d;
    for m in drawn(run) {
        let label = if m.dashed { "direct" } else { "flow" };
        let picked = thinned(m.times.len(), 600);
        for i in 0..n {
            chart = chart.series(Series {
                name: if i == 0 {
                    label.to_string()
                } else {
                    String::new()
                },
                points: picked
                    .iter()
                    .map(|&k| point(m.times[k], &m.states[k], i))
                    .collect(),
                marker: None,
                dashed: m.dashed,
                colour: i % ROBOT_COLOURS,
            });
        }
        let last = m.states.last().expect("a motion has a state");
        let t_last = *m.times.last().expect("a motion has a time");
        chart = chart.series(Series {
            name: format!("{label} final"),
            points: (0..n).map(|i| point(t_last, last, i)).collect(),
            marker: Some(if m.dashed { Marker::Ring } else { Marker::Disc }),
            dashed: false,
            colour: ROBOT_COLOURS,
        });
    }
    chart = chart.series(Series {
        name: "start".into(),
        points: (0..n).map(|i| point(0.0, &start, i)).collect(),
        marker: Some(Marker::Square),
        dashed: false,
        colour: ROBOT_COLOURS,
    });
    chart.to_svg()
}

/// The max eigenvalue error against time for both motions (log–log), against the
/// spectrum `target` both aim at.
fn spectral_error_svg(
    run: &crate::pipeline::PipelineRun,
    model: &crate::NetworkModel,
    target: &[f64],
) -> String {
    use crate::output::plot::{Chart, Series};
    let error = |x: &[f64]| {
        crate::model::spectrum::worst(
            crate::model::spectrum::eigenvalues(&model.spectral_matrix(x))
                .iter()
                .zip(target)
                .map(|(a, b)| (a - b).abs()),
        )
    };
    let mut chart = Chart::new(
        "Max eigenvalue error against time",
        "t (log scale)",
        "max |λ_i − λ*_i| (log scale)",
    )
    .log_x()
    .log_y();
    for m in drawn(run) {
        use rayon::prelude::*;
        chart = chart.series(Series {
            name: m.label.into(),
            // Each point is an eigendecomposition: on rayon's threads.
            points: thinned(m.times.len(), 1500)
                .into_par_iter()
                .map(|k| (m.times[k], error(&m.states[k])))
                .collect(),
            marker: None,
            dashed: false,
            colour: m.colour,
        });
    }
    chart.to_svg()
}

/// Target against achieved eigenvalues of both motions.
fn pipeline_eigenvalues_svg(run: &crate::pipeline::PipelineRun, designed: &[f64]) -> String {
    use crate::output::plot::{Chart, Marker, Series};
    // Each series is shifted a little sideways so coinciding markers stay visible.
    let indexed = |v: &[f64], shift: f64| -> Vec<(f64, f64)> {
        v.iter()
            .enumerate()
            .map(|(i, x)| ((i + 1) as f64 + shift, *x))
            .collect()
    };
    let r = &run.report;
    let mut chart = Chart::new(
        "Target and achieved eigenvalues",
        "index (ascending)",
        "eigenvalue",
    );
    if let Some(requested) = &r.check.eigenvalues {
        chart = chart.series(Series {
            name: "requested".into(),
            points: indexed(requested, -0.15),
            marker: Some(Marker::Cross),
            dashed: true,
            colour: 3,
        });
    }
    chart = chart.series(Series {
        name: "designed (target)".into(),
        points: indexed(designed, -0.05),
        marker: Some(Marker::Ring),
        dashed: false,
        colour: 2,
    });
    let finals = [
        (
            "gradient flow",
            r.flow.as_ref().map(|f| &f.motion.outcome.final_eigenvalues),
            0,
            0.05,
        ),
        (
            "design then go",
            r.direct
                .as_ref()
                .map(|d| &d.motion.outcome.final_eigenvalues),
            1,
            0.15,
        ),
    ];
    for (name, v, colour, shift) in finals {
        if let Some(v) = v {
            chart = chart.series(Series {
                name: name.into(),
                points: indexed(v, shift),
                marker: Some(Marker::Disc),
                dashed: false,
                colour,
            });
        }
    }
    chart.to_svg()
}

/// The pipeline report as Markdown: every stage, the comparison, and the plots written
/// beside it.
pub fn comparison_markdown(run: &crate::pipeline::PipelineRun) -> String {
    use std::fmt::Write as _;
    let r = &run.report;
    let mut s = String::new();
    let _ = writeln!(s, "# {} — gradient flow against design then go\n", r.target);
    let _ = writeln!(
        s,
        "Seed {}; check verdict **{}**.\n",
        r.seed,
        r.check.verdict.name()
    );
    let _ = writeln!(s, "| stage | status | note |\n|---|---|---|");
    for st in &r.stages {
        let _ = writeln!(
            s,
            "| {} | {} | {} |",
            st.stage,
            st.status.name(),
            st.reason.as_deref().unwrap_or("")
        );
    }
    let _ = writeln!(s);
    if let Some(d) = &r.design {
        let _ = writeln!(
            s,
            "Design error {:.3e} ({} of {} starts succeeded{}).\n",
            d.max_error,
            d.successes,
            d.starts,
            if d.certificate {
                "; the design is the target's own formation, the check's certificate"
            } else {
                ""
            }
        );
    }
    let Some(c) = &r.comparison else {
        return s;
    };
    let _ = writeln!(s, "Errors are measured against {}.\n", c.target_spectrum);
    if let Some(radius) = c.safety_radius {
        let _ = writeln!(
            s,
            "Safety filter on, radius {}.\n",
            crate::pipeline::format_setting(radius)
        );
    }
    let _ = writeln!(s, "| | gradient flow | design then go |\n|---|---|---|");
    for (what, f, d) in c.rows() {
        let _ = writeln!(s, "| {what} | {f} | {d} |");
    }
    let _ = writeln!(s);
    for note in &c.notes {
        let _ = writeln!(s, "- {note}");
    }
    let _ = writeln!(
        s,
        "\n![trajectories](trajectories.svg)\n\n![spectral error](spectral_error.svg)\n\n\
         ![eigenvalues](eigenvalues.svg)"
    );
    s
}

/// The files the pipeline's `--out` writes: the report (JSON and Markdown) always; the
/// three plots, the trajectories of the motions that ran and the designed formation as a
/// target file when there is a design.
pub fn pipeline_files(run: &crate::pipeline::PipelineRun) -> Vec<(String, Vec<u8>)> {
    let json = serde_json::to_value(&run.report).expect("reports serialize");
    let mut files = vec![
        ("report.json".into(), to_json_pretty(&json).into_bytes()),
        (
            "comparison.md".into(),
            comparison_markdown(run).into_bytes(),
        ),
    ];
    let Some(designed) = &run.designed else {
        return files;
    };
    let d = designed.model.dim;
    let formation = match &designed.spec {
        crate::model::target::Spec::Formation(f) => f.clone(),
        _ => unreachable!("the designed target is a formation"),
    };
    let designed_eigenvalues =
        crate::model::spectrum::eigenvalues(&designed.model.spectral_matrix(formation.coords()));
    files.push((
        "trajectories.svg".into(),
        trajectories_svg(run, d).into_bytes(),
    ));
    files.push((
        "spectral_error.svg".into(),
        spectral_error_svg(run, &designed.model, &designed_eigenvalues).into_bytes(),
    ));
    files.push((
        "eigenvalues.svg".into(),
        pipeline_eigenvalues_svg(run, &designed_eigenvalues).into_bytes(),
    ));
    let r = &run.report;
    let finals: Vec<(&str, &[f64], usize)> = [
        (
            "gradient flow",
            r.flow
                .as_ref()
                .map(|f| &f.motion.outcome.final_eigenvalues[..]),
            0,
        ),
        (
            "design then go",
            r.direct
                .as_ref()
                .map(|d| &d.motion.outcome.final_eigenvalues[..]),
            1,
        ),
    ]
    .into_iter()
    .filter_map(|(name, v, colour)| v.map(|v| (name, v, colour)))
    .collect();
    files.push((
        "eigenvalue_errors.svg".into(),
        eigenvalue_errors_svg(&designed_eigenvalues, &finals).into_bytes(),
    ));
    let mut motions: Vec<ViewerMotion<'_>> = Vec::new();
    if let Some(f) = &run.flow {
        motions.push(ViewerMotion {
            name: "gradient flow",
            times: &f.times,
            states: &f.states,
        });
    }
    if let Some(m) = &run.direct {
        motions.push(ViewerMotion {
            name: "design then go",
            times: &m.times,
            states: &m.states,
        });
    }
    let designed_moments = crate::model::spectrum::moments(&designed_eigenvalues, 4);
    files.push((
        "viewer.html".into(),
        crate::output::viewer::viewer_html(
            &ViewerTarget {
                title: &run.report.target,
                model: &designed.model,
                eigenvalues: Some(&designed_eigenvalues),
                moments: &designed_moments,
                spacing: designed.constraints.spacing,
                workspace: designed.constraints.workspace.as_ref(),
            },
            &motions,
        )
        .into_bytes(),
    ));
    if let Some(f) = &run.flow {
        files.push((
            "flow_trajectory.csv".into(),
            trajectory_csv(&f.times, &f.states, d).into_bytes(),
        ));
    }
    if let Some(m) = &run.direct {
        files.push((
            "direct_trajectory.csv".into(),
            trajectory_csv(&m.times, &m.states, d).into_bytes(),
        ));
    }
    files.push((
        "designed_formation.json".into(),
        to_json_pretty(&designed.formation_json(
            &formation,
            designed.name.as_deref().unwrap_or("designed formation"),
        ))
        .into_bytes(),
    ));
    files
}
