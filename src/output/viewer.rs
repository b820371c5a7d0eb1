//! `viewer.html`: one self-contained page that plays the motions.
//!
//! The page loads nothing from the network: the data are embedded as JSON in a
//! `<script type="application/json" id="data">` element, and the drawing is plain canvas
//! code in the page. It plays the motions (the gradient flow and design-then-go, overlaid or
//! side by side) with play/pause, a time slider and a speed setting; draws every link
//! with a width proportional to its weight `a_ij` (the paper's Fig. 4); shows the spectral
//! error over time with a cursor at the current time, and the target eigenvalues against
//! the current ones.
//!
//! **The time axis.** The motion happens early (the hexagon's flow does nearly all of it
//! before t = 30 of a 2000 horizon, and its transient before t = 1), so the slider does
//! not run uniformly in t: 80% of it runs uniformly in the distance the robots have
//! covered and 20% uniformly in time (`TIME_SHARE`). Frames are then dense wherever the
//! robots move, at whatever time scale, and the long quiet end still plays. A log axis
//! would not do: a flow's first transient can last 10⁻¹² time units, and a log axis from
//! there spends most of its length before anything moves. The error chart uses the same
//! axis, with tick labels in t.

use serde::Serialize;

use crate::model::network::{Metric, NetworkMatrix, NetworkModel};
use crate::model::spectrum::{eigenvalues, moments};
use crate::model::target::Workspace;

/// One motion to play: its name and its samples.
#[derive(Debug, Clone, Copy)]
pub struct ViewerMotion<'a> {
    /// The legend's name ("gradient flow", "design then go").
    pub name: &'a str,
    /// Sample times, increasing.
    pub times: &'a [f64],
    /// Stacked positions at the sample times.
    pub states: &'a [Vec<f64>],
}

/// What the motions aim at.
#[derive(Debug, Clone, Copy)]
pub struct ViewerTarget<'a> {
    /// The page's title.
    pub title: &'a str,
    /// The network model (dimension, `c`, metric, matrix).
    pub model: &'a NetworkModel,
    /// The target eigenvalues, ascending, when known: the error is `max |λ_i − λ*_i|`.
    pub eigenvalues: Option<&'a [f64]>,
    /// The target moments `m_1..m_s`: the error when there are no target eigenvalues.
    pub moments: &'a [f64],
    /// The spacing (0 for none), drawn as the robots' radius r/2.
    pub spacing: f64,
    /// The workspace, drawn as a box.
    pub workspace: Option<&'a Workspace>,
}

/// Above this many robots the page shows positions only: an eigendecomposition per frame
/// would cost seconds.
const SPECTRA_UP_TO: usize = 300;

#[derive(Serialize)]
struct Data<'a> {
    title: &'a str,
    n: usize,
    dim: usize,
    c: f64,
    metric: Metric,
    matrix: NetworkMatrix,
    spacing: f64,
    workspace: Option<&'a Workspace>,
    target_eigenvalues: Option<&'a [f64]>,
    error_label: String,
    times: Vec<f64>,
    motions: Vec<MotionData<'a>>,
}

#[derive(Serialize)]
struct MotionData<'a> {
    name: &'a str,
    /// When the motion ended; after it, the page holds its last state.
    end: f64,
    /// Stacked positions at each frame.
    x: Vec<Vec<f64>>,
    /// Eigenvalues at each frame (none above [`SPECTRA_UP_TO`] robots).
    eigenvalues: Option<Vec<Vec<f64>>>,
    /// The spectral error at each frame.
    error: Option<Vec<f64>>,
}

/// The share of the slider that runs uniformly in time; the rest runs uniformly in the
/// distance the robots have covered.
const TIME_SHARE: f64 = 0.2;

/// The frame times, `frames` of them at most: uniform in the slider coordinate
/// `u(t) = (1 − w)·P(t) + w·t/T`, where `P(t)` is the share of all the motions' path
/// length covered by time `t` and `w` = [`TIME_SHARE`]. Frames are dense where the robots
/// move and sparse where they sit, whatever the time scale of the motion; the time term
/// keeps some frames for the slow end.
fn frame_times(motions: &[ViewerMotion<'_>], frames: usize) -> Vec<f64> {
    let mut all: Vec<f64> = motions
        .iter()
        .flat_map(|m| m.times.iter().copied())
        .filter(|t| t.is_finite())
        .collect();
    all.sort_by(f64::total_cmp);
    all.dedup();
    let (Some(&t0), Some(&t1)) = (all.first(), all.last()) else {
        return all;
    };
    if all.len() < 2 || t1 <= t0 || frames < 2 {
        return all;
    }
    // The covered path length at every candidate time, summed over the motions (the
    // states are linear between samples, so it is linear between candidates too).
    let mut covered = vec![0.0; all.len()];
    for m in motions {
        let mut prev = state_at(m, t0);
        let mut sum = 0.0;
        for (k, &t) in all.iter().enumerate() {
            let x = state_at(m, t);
            sum += prev
                .iter()
                .zip(&x)
                .map(|(a, b)| (a - b) * (a - b))
                .sum::<f64>()
                .sqrt();
            covered[k] += sum;
            prev = x;
        }
    }
    let total = *covered.last().expect("non-empty");
    let u: Vec<f64> = all
        .iter()
        .zip(&covered)
        .map(|(&t, &p)| {
            let time = (t - t0) / (t1 - t0);
            if total > 0.0 && total.is_finite() {
                (1.0 - TIME_SHARE) * p / total + TIME_SHARE * time
            } else {
                time
            }
        })
        .collect();
    let mut picked: Vec<f64> = Vec::with_capacity(frames);
    let mut a = 0;
    for k in 0..frames {
        let target = k as f64 / (frames - 1) as f64;
        while a + 1 < all.len() - 1 && u[a + 1] < target {
            a += 1;
        }
        let b = (a + 1).min(all.len() - 1);
        let t = if k == 0 {
            t0
        } else if k == frames - 1 {
            t1
        } else if u[b] > u[a] {
            let w = ((target - u[a]) / (u[b] - u[a])).clamp(0.0, 1.0);
            all[a] + w * (all[b] - all[a])
        } else {
            all[b]
        };
        if picked.last().is_none_or(|&p| t > p) {
            picked.push(t);
        }
    }
    picked
}

/// The stacked state of `m` at `t`, linear between samples, held after the end.
fn state_at(m: &ViewerMotion<'_>, t: f64) -> Vec<f64> {
    let k = m.times.partition_point(|&s| s <= t);
    if k == 0 {
        return m.states[0].clone();
    }
    if k >= m.times.len() {
        return m.states[m.times.len() - 1].clone();
    }
    let (t0, t1) = (m.times[k - 1], m.times[k]);
    let w = if t1 > t0 { (t - t0) / (t1 - t0) } else { 1.0 };
    m.states[k - 1]
        .iter()
        .zip(&m.states[k])
        .map(|(a, b)| a + w * (b - a))
        .collect()
}

/// The page for `motions` towards `target`.
///
/// ```
/// use spectral_design::output::viewer::{ViewerMotion, ViewerTarget, viewer_html};
/// use spectral_design::{Metric, NetworkModel};
/// let model = NetworkModel::new(2, 1.0, Metric::L2).unwrap();
/// let states = vec![vec![0.0, 0.0, 1.0, 0.0], vec![0.0, 0.0, 2.0, 0.0]];
/// let html = viewer_html(
///     &ViewerTarget { title: "two robots", model: &model, eigenvalues: None,
///                     moments: &[0.0, 0.02], spacing: 0.0, workspace: None },
///     &[ViewerMotion { name: "apart", times: &[0.0, 1.0], states: &states }],
/// );
/// assert!(html.contains(r#"<script type="application/json" id="data">"#));
/// assert!(!html.contains("http://") && !html.contains("https://"));
/// ```
pub fn viewer_html(target: &ViewerTarget<'_>, motions: &[ViewerMotion<'_>]) -> String {
    let nd = motions
        .first()
        .and_then(|m| m.states.first())
        .map_or(0, Vec::len);
    let dim = target.model.dim;
    let n = nd / dim.max(1);
    // About 400 000 coordinates in all (a few MB of JSON), and at most 600 frames.
    let budget = 400_000 / (motions.len().max(1) * nd.max(1));
    let times = frame_times(motions, budget.clamp(30, 600));
    let spectra = n <= SPECTRA_UP_TO;
    let error_label = match target.eigenvalues {
        Some(_) => "max |λ_i − λ*_i|".to_string(),
        None => format!("max |m_k − m*_k|, k ≤ {}", target.moments.len()),
    };
    let data = Data {
        title: target.title,
        n,
        dim,
        c: target.model.c,
        metric: target.model.metric,
        matrix: target.model.matrix,
        spacing: target.spacing,
        workspace: target.workspace,
        target_eigenvalues: target.eigenvalues,
        error_label,
        motions: motions
            .iter()
            .filter(|m| !m.times.is_empty() && m.times.len() == m.states.len())
            .map(|m| {
                let x: Vec<Vec<f64>> = times.iter().map(|&t| state_at(m, t)).collect();
                let values: Option<Vec<Vec<f64>>> = spectra.then(|| {
                    use rayon::prelude::*;
                    // One eigendecomposition per frame, on rayon's threads.
                    x.par_iter()
                        .map(|xs| eigenvalues(&target.model.spectral_matrix(xs)))
                        .collect()
                });
                let error = values.as_ref().map(|vs| {
                    vs.iter()
                        .map(|v| match target.eigenvalues {
                            Some(want) => v
                                .iter()
                                .zip(want)
                                .map(|(a, b)| (a - b).abs())
                                .fold(0.0, f64::max),
                            None => moments(v, target.moments.len())
                                .iter()
                                .zip(target.moments)
                                .map(|(a, b)| (a - b).abs())
                                .fold(0.0, f64::max),
                        })
                        .collect()
                });
                MotionData {
                    name: m.name,
                    end: *m.times.last().expect("non-empty"),
                    x,
                    eigenvalues: values,
                    error,
                }
            })
            .collect(),
        times,
    };
    // `</` cannot appear inside the script element; `<\/` is the same JSON string.
    let json = serde_json::to_string(&data)
        .expect("viewer data serialize")
        .replace("</", "<\\/");
    PAGE.replace("{{TITLE}}", &escape(target.title))
        .replace("{{DATA}}", &json)
}

/// Text for HTML.
fn escape(s: &str) -> String {
    s.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
        .replace('"', "&quot;")
}

/// The page. Plain canvas code: no library, no fonts to fetch.
const PAGE: &str = r##"<!DOCTYPE html>
<html lang="en">
<head>
<meta charset="utf-8">
<title>{{TITLE}} — spectral-design viewer</title>
<style>
  body { font: 14px/1.4 system-ui, sans-serif; margin: 12px; color: #222; background: #fff; }
  h1 { font-size: 17px; margin: 0 0 8px 0; }
  #controls { display: flex; gap: 12px; align-items: center; flex-wrap: wrap; margin-bottom: 8px; }
  #controls input[type=range] { width: 420px; }
  #main { display: flex; gap: 12px; flex-wrap: wrap; }
  #space { display: flex; gap: 8px; }
  canvas { border: 1px solid #ccc; background: #fff; }
  #side { display: flex; flex-direction: column; gap: 8px; }
  .legend span { display: inline-block; width: 12px; height: 12px; border-radius: 6px; margin: 0 4px 0 10px; vertical-align: middle; }
  #note { color: #555; font-size: 12px; max-width: 1100px; }
  button { min-width: 64px; }
</style>
</head>
<body>
<h1 id="title"></h1>
<div id="controls">
  <button id="play">play</button>
  <input id="slider" type="range" min="0" max="1" step="1" value="0">
  <span id="clock"></span>
  <label>speed <select id="speed">
    <option value="0.25">0.25×</option><option value="0.5">0.5×</option>
    <option value="1" selected>1×</option><option value="2">2×</option><option value="4">4×</option>
  </select></label>
  <label>view <select id="layout">
    <option value="overlay">overlaid</option><option value="side">side by side</option>
  </select></label>
  <label id="projlabel">projection <select id="projection">
    <option value="0,1">x–y</option><option value="0,2">x–z</option><option value="1,2">y–z</option>
  </select></label>
  <span class="legend" id="legend"></span>
</div>
<div id="main">
  <div id="space"></div>
  <div id="side">
    <canvas id="error" width="520" height="250"></canvas>
    <canvas id="spectrum" width="520" height="250"></canvas>
  </div>
</div>
<p id="note"></p>
<script type="application/json" id="data">{{DATA}}</script>
<script>
"use strict";
const D = JSON.parse(document.getElementById("data").textContent);
const COLORS = ["#1f5fbf", "#e07b00", "#2e9e44", "#b03060"];
const TARGET_COLOR = "#111";
const F = D.times.length;
const dpr = window.devicePixelRatio || 1;
let frame = 0, playing = false, last = null, pos = 0;

document.getElementById("title").textContent = D.title;
document.title = D.title + " — spectral-design viewer";
const slider = document.getElementById("slider");
slider.max = String(F - 1);
if (D.dim < 3) document.getElementById("projlabel").style.display = "none";
document.getElementById("legend").innerHTML = D.motions.map((m, i) =>
  `<span style="background:${COLORS[i % COLORS.length]}"></span>${m.name}`).join("") +
  (D.target_eigenvalues ? `<span style="background:${TARGET_COLOR};border-radius:0;height:3px"></span>target` : "");
document.getElementById("note").textContent =
  `${D.n} robots, d = ${D.dim}, a_ij = exp(−${D.c}·‖x_i − x_j‖${D.metric === "l1" ? "₁" : "₂"})` +
  (D.matrix === "laplacian" ? ", Laplacian spectrum" : "") +
  `. Links are drawn with width ∝ a_ij. The time axis is reparametrised: 80% of the ` +
  `slider runs uniformly in the distance the robots cover, 20% uniformly in time, so the ` +
  `fast early motion gets most of it; ticks give t.` + (D.motions.some(m => !m.eigenvalues) ? " Spectra are not shown above 300 robots." : "");

function setup(canvas, w, h) {
  canvas.style.width = w + "px"; canvas.style.height = h + "px";
  canvas.width = Math.round(w * dpr); canvas.height = Math.round(h * dpr);
  const g = canvas.getContext("2d"); g.setTransform(dpr, 0, 0, dpr, 0, 0); return g;
}
const errCanvas = document.getElementById("error"), specCanvas = document.getElementById("spectrum");
const gErr = setup(errCanvas, 520, 250), gSpec = setup(specCanvas, 520, 250);

function axes() { return D.dim === 1 ? [0, -1] : D.dim === 2 ? [0, 1] :
  document.getElementById("projection").value.split(",").map(Number); }

// The spatial extent: every frame of every motion, the workspace, and the robots' radius,
// with equal scales on both axes.
function extent(ax) {
  let lo = [Infinity, Infinity], hi = [-Infinity, -Infinity];
  for (const m of D.motions) for (const x of m.x) for (let i = 0; i < D.n; i++) {
    for (let k = 0; k < 2; k++) {
      const v = ax[k] < 0 ? 0 : x[i * D.dim + ax[k]];
      lo[k] = Math.min(lo[k], v); hi[k] = Math.max(hi[k], v);
    }
  }
  if (D.workspace) for (let k = 0; k < 2; k++) if (ax[k] >= 0) {
    lo[k] = Math.min(lo[k], D.workspace.min[ax[k]]); hi[k] = Math.max(hi[k], D.workspace.max[ax[k]]);
  }
  const span = Math.max(hi[0] - lo[0], hi[1] - lo[1], 1e-9);
  const pad = 0.08 * span + D.spacing / 2;
  return { lo: [lo[0] - pad, lo[1] - pad], hi: [hi[0] + pad, hi[1] + pad] };
}

function niceStep(span, count) {
  const raw = span / count, p = Math.pow(10, Math.floor(Math.log10(raw)));
  for (const s of [1, 2, 5, 10]) if (s * p >= raw) return s * p;
  return 10 * p;
}

function weight(x, i, j) {
  let s = 0;
  for (let k = 0; k < D.dim; k++) {
    const d = x[i * D.dim + k] - x[j * D.dim + k];
    s += D.metric === "l1" ? Math.abs(d) : d * d;
  }
  return Math.exp(-D.c * (D.metric === "l1" ? s : Math.sqrt(s)));
}

function drawSpace(g, w, h, motions) {
  const ax = axes(), e = extent(ax);
  const scale = Math.min((w - 50) / (e.hi[0] - e.lo[0]), (h - 40) / (e.hi[1] - e.lo[1]));
  const ox = 40 + ((w - 50) - scale * (e.hi[0] - e.lo[0])) / 2, oy = 10;
  const X = v => ox + scale * (v - e.lo[0]);
  const Y = v => oy + (h - 40) - scale * (v - e.lo[1]) - ((h - 40) - scale * (e.hi[1] - e.lo[1])) / 2;
  const coord = (x, i, k) => ax[k] < 0 ? 0 : x[i * D.dim + ax[k]];
  g.clearRect(0, 0, w, h);
  // Axes with ticks, and a scale bar.
  g.strokeStyle = "#999"; g.fillStyle = "#555"; g.lineWidth = 1; g.font = "11px sans-serif";
  const step = niceStep(e.hi[0] - e.lo[0], 5);
  g.beginPath(); g.moveTo(ox, h - 28); g.lineTo(w - 10, h - 28); g.stroke();
  for (let v = Math.ceil(e.lo[0] / step) * step; v <= e.hi[0]; v += step) {
    g.beginPath(); g.moveTo(X(v), h - 28); g.lineTo(X(v), h - 24); g.stroke();
    g.fillText(+v.toFixed(6) + "", X(v) - 8, h - 12);
  }
  if (ax[1] >= 0) {
    g.beginPath(); g.moveTo(ox - 6, 10); g.lineTo(ox - 6, h - 28); g.stroke();
    for (let v = Math.ceil(e.lo[1] / step) * step; v <= e.hi[1]; v += step) {
      if (Y(v) < 10 || Y(v) > h - 28) continue;
      g.beginPath(); g.moveTo(ox - 10, Y(v)); g.lineTo(ox - 6, Y(v)); g.stroke();
      g.fillText(+v.toFixed(6) + "", 2, Y(v) + 4);
    }
  }
  g.strokeStyle = "#222"; g.lineWidth = 2;
  g.beginPath(); g.moveTo(w - 20 - scale * step, 22); g.lineTo(w - 20, 22); g.stroke();
  g.fillStyle = "#222"; g.fillText(step + "", w - 20 - scale * step / 2 - 6, 16);
  if (D.workspace && ax[0] >= 0) {
    g.strokeStyle = "#888"; g.setLineDash([5, 4]); g.lineWidth = 1;
    const y0 = ax[1] >= 0 ? D.workspace.min[ax[1]] : 0, y1 = ax[1] >= 0 ? D.workspace.max[ax[1]] : 0;
    g.strokeRect(X(D.workspace.min[ax[0]]), Y(y1), scale * (D.workspace.max[ax[0]] - D.workspace.min[ax[0]]), scale * (y1 - y0));
    g.setLineDash([]);
  }
  for (const [mi, m] of motions) {
    const color = COLORS[mi % COLORS.length], x = m.x[frame];
    // The path so far, thin.
    g.globalAlpha = 0.35; g.strokeStyle = color; g.lineWidth = 1;
    for (let i = 0; i < D.n; i++) {
      g.beginPath();
      for (let f = 0; f <= frame; f++) {
        const p = m.x[f], px = X(coord(p, i, 0)), py = Y(coord(p, i, 1));
        if (f === 0) g.moveTo(px, py); else g.lineTo(px, py);
      }
      g.stroke();
    }
    // Links, width ∝ a_ij (the faintest left out above 150 robots).
    g.globalAlpha = 0.55;
    const cut = D.n > 150 ? 0.05 : 0;
    for (let i = 0; i < D.n; i++) for (let j = i + 1; j < D.n; j++) {
      const a = weight(x, i, j);
      if (a <= cut) continue;
      g.lineWidth = 4 * a;
      g.beginPath(); g.moveTo(X(coord(x, i, 0)), Y(coord(x, i, 1)));
      g.lineTo(X(coord(x, j, 0)), Y(coord(x, j, 1))); g.stroke();
    }
    g.globalAlpha = 1;
    const radius = Math.max(4, Math.min(9, scale * D.spacing / 2));
    for (let i = 0; i < D.n; i++) {
      g.beginPath(); g.arc(X(coord(x, i, 0)), Y(coord(x, i, 1)), radius, 0, 2 * Math.PI);
      g.fillStyle = color; g.fill(); g.strokeStyle = "#fff"; g.lineWidth = 1; g.stroke();
    }
  }
}

// The error chart's x axis: the frame index, labelled with t.
function drawError() {
  const g = gErr, w = 520, h = 250, L = 60, R = 10, T = 24, B = 36;
  g.clearRect(0, 0, w, h);
  g.fillStyle = "#222"; g.font = "12px sans-serif";
  g.fillText("spectral error " + D.error_label, L, 14);
  const series = D.motions.map(m => m.error).filter(Boolean);
  if (!series.length) { g.fillText("(not computed above 300 robots)", L, 120); return; }
  let lo = Infinity, hi = -Infinity;
  for (const s of series) for (const v of s) if (v > 0 && isFinite(v)) { lo = Math.min(lo, v); hi = Math.max(hi, v); }
  if (!isFinite(lo)) { lo = 1e-16; hi = 1; }
  lo = Math.pow(10, Math.floor(Math.log10(lo))); hi = Math.pow(10, Math.ceil(Math.log10(hi)));
  if (hi <= lo) hi = lo * 10;
  const X = f => L + (w - L - R) * f / Math.max(F - 1, 1);
  const Y = v => T + (h - T - B) * (1 - (Math.log10(Math.max(v, lo)) - Math.log10(lo)) / (Math.log10(hi) - Math.log10(lo)));
  g.strokeStyle = "#999"; g.lineWidth = 1; g.strokeRect(L, T, w - L - R, h - T - B);
  g.fillStyle = "#555"; g.font = "11px sans-serif";
  const decades = Math.log10(hi) - Math.log10(lo), every = Math.max(1, Math.ceil(decades / 6));
  for (let p = Math.log10(lo); p <= Math.log10(hi); p += every) g.fillText("1e" + p, 8, Y(Math.pow(10, p)) + 4);
  for (let q = 0; q <= 5; q++) {
    const f = Math.round(q * (F - 1) / 5), t = D.times[f];
    const label = t === 0 ? "0" : t < 0.01 ? t.toExponential(0) : +t.toPrecision(2) + "";
    g.fillText(label, Math.min(X(f) - 10, w - R - g.measureText(label).width), h - B + 14);
  }
  g.fillText("t (reparametrised by the distance covered)", L + 110, h - 6);
  D.motions.forEach((m, i) => {
    if (!m.error) return;
    g.strokeStyle = COLORS[i % COLORS.length]; g.lineWidth = 1.6; g.beginPath();
    m.error.forEach((v, f) => { if (f === 0) g.moveTo(X(f), Y(v)); else g.lineTo(X(f), Y(v)); });
    g.stroke();
  });
  g.strokeStyle = "#c00"; g.lineWidth = 1; g.beginPath(); g.moveTo(X(frame), T); g.lineTo(X(frame), h - B); g.stroke();
}

// Target eigenvalues (dashes) against each motion's current ones (dots), by index.
function drawSpectrum() {
  const g = gSpec, w = 520, h = 250, L = 50, R = 10, T = 24, B = 30;
  g.clearRect(0, 0, w, h);
  g.fillStyle = "#222"; g.font = "12px sans-serif";
  g.fillText("eigenvalues λ_i: target and now", L, 14);
  const now = D.motions.map(m => m.eigenvalues ? m.eigenvalues[frame] : null);
  if (!now.some(Boolean)) { g.fillText("(not computed above 300 robots)", L, 120); return; }
  let lo = Infinity, hi = -Infinity;
  const all = [D.target_eigenvalues || []].concat(D.motions.map(m => m.eigenvalues ? m.eigenvalues.flat() : []));
  for (const s of all) for (const v of s) { lo = Math.min(lo, v); hi = Math.max(hi, v); }
  const pad = 0.05 * (hi - lo || 1); lo -= pad; hi += pad;
  const X = i => L + (w - L - R) * (i + 0.5) / D.n;
  const Y = v => T + (h - T - B) * (hi - v) / (hi - lo);
  g.strokeStyle = "#999"; g.lineWidth = 1; g.strokeRect(L, T, w - L - R, h - T - B);
  g.fillStyle = "#555"; g.font = "11px sans-serif";
  const step = niceStep(hi - lo, 5);
  for (let v = Math.ceil(lo / step) * step; v <= hi; v += step) g.fillText(+v.toFixed(6) + "", 4, Y(v) + 4);
  g.fillText("index i (ascending)", L + 170, h - 8);
  if (D.target_eigenvalues) {
    g.strokeStyle = TARGET_COLOR; g.lineWidth = 2;
    D.target_eigenvalues.forEach((v, i) => {
      const half = Math.max(2, 0.35 * (w - L - R) / D.n);
      g.beginPath(); g.moveTo(X(i) - half, Y(v)); g.lineTo(X(i) + half, Y(v)); g.stroke();
    });
  }
  now.forEach((vals, mi) => {
    if (!vals) return;
    g.fillStyle = COLORS[mi % COLORS.length];
    const off = (mi - (now.length - 1) / 2) * Math.min(6, 0.2 * (w - L - R) / D.n);
    vals.forEach((v, i) => { g.beginPath(); g.arc(X(i) + off, Y(v), D.n > 60 ? 1.5 : 3.5, 0, 2 * Math.PI); g.fill(); });
  });
}

let spaceCanvases = [];
function layoutSpace() {
  const box = document.getElementById("space");
  box.innerHTML = "";
  const side = document.getElementById("layout").value === "side" && D.motions.length > 1;
  const size = side ? 380 : 520;
  spaceCanvases = (side ? D.motions.map((m, i) => [[i, m]]) : [D.motions.map((m, i) => [i, m])]).map(group => {
    const c = document.createElement("canvas"); box.appendChild(c);
    return { g: setup(c, size, size), group, size };
  });
}

function draw() {
  for (const s of spaceCanvases) drawSpace(s.g, s.size, s.size, s.group);
  drawError(); drawSpectrum();
  slider.value = String(frame);
  const t = D.times[frame];
  document.getElementById("clock").textContent = "t = " + (t === 0 ? "0" : t < 0.001 ? t.toExponential(2) : t.toFixed(3)) +
    "  (frame " + (frame + 1) + " of " + F + ")";
}

// Playback: about 15 s for the whole slider at 1×.
function tick(now) {
  if (!playing) { last = null; return; }
  if (last !== null) {
    pos += (now - last) / 1000 * (F / 15) * Number(document.getElementById("speed").value);
    if (pos >= F - 1) { pos = F - 1; playing = false; document.getElementById("play").textContent = "play"; }
    frame = Math.floor(pos); draw();
  }
  last = now; requestAnimationFrame(tick);
}
document.getElementById("play").onclick = () => {
  playing = !playing;
  if (playing && frame >= F - 1) { frame = 0; pos = 0; }
  document.getElementById("play").textContent = playing ? "pause" : "play";
  if (playing) requestAnimationFrame(tick);
};
slider.oninput = () => { frame = Number(slider.value); pos = frame; draw(); };
document.getElementById("layout").onchange = () => { layoutSpace(); draw(); };
document.getElementById("projection").onchange = draw;

// `#frame=K` or `#at=0.5` opens at a frame (for screenshots), `#play` starts playing.
const hash = new URLSearchParams(location.hash.slice(1));
if (hash.has("frame")) frame = Math.min(F - 1, Math.max(0, Number(hash.get("frame")) | 0));
if (hash.has("at")) frame = Math.round(Math.min(1, Math.max(0, Number(hash.get("at")))) * (F - 1));
if (hash.get("layout") === "side") document.getElementById("layout").value = "side";
pos = frame;
layoutSpace(); draw();
if (hash.has("play")) document.getElementById("play").click();
</script>
</body>
</html>
"##;
