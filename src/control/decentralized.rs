//! The decentralized controller: the paper's gradient law computed robot by robot from
//! what each robot learns from its neighbours (docs/decentralized.md).
//!
//! Robots talk when they are within the communication range `R` of the model
//! ([`NetworkModel::range`]; everyone with everyone when there is none). Each control
//! step of period `T`:
//!
//! 1. **Positions.** Every robot sends its position to its neighbours, and computes the
//!    weights `a_ij` of its own links.
//! 2. **Walks.** `s − 1` rounds of message passing: in round `p` robot `i` sends its row
//!    `(A^{p−1})_{i·}` (supported on its `(p − 1)`-hop neighbourhood) and forms
//!    `(A^p)_{i·} = Σ_j a_ij (A^{p−1})_{j·}`. Its closed walks are then
//!    `[A^k]_ii = Σ_j a_ij [A^{k−1}]_ij`, `k ≤ s`.
//! 3. **Moments by consensus.** The moments are averages, `m_k = (1/n) Σ_i [A^k]_ii`.
//!    Each robot keeps estimates `z_i ∈ R^s`, warm-started from the previous step and
//!    moved by the change of its own walks (dynamic average consensus, so `Σ_i z_i`
//!    stays `Σ_i [A^k]_ii`), then `K` rounds of Metropolis consensus
//!    `z_i ← z_i + Σ_j W_ij (z_j − z_i)`, `W_ij = 1/(1 + max(deg_i, deg_j))`.
//! 4. **The local gradient step.** From its estimates robot `i` takes `∂F/∂m_k` and its
//!    share of the gradient, `∂F/∂x_i = Σ_k ∂F/∂m_k · (2k/n) Σ_j [A^{k−1}]_ij ∂a_ij/∂x_i`,
//!    and holds `u_i = −∂F/∂x_i`, limited to the speed `v`, for the period.
//! 5. **Inside the barrier's set.** With the barrier, `K` more consensus rounds on the
//!    robots' shares `∂m_k/∂x_i·Δx_i` predict the moments after the step, and each robot
//!    shortens its move so that they stay inside `F` (half the way to the wall at most):
//!    a sampled-data step has no other way to respect a barrier whose wall is `10⁻¹²`
//!    thick. Each robot also adapts a gain on its move from the cost its estimates give
//!    (halved after a step that raised it, grown back after one that lowered it), which
//!    keeps the explicit steps from oscillating in the flow's stiff directions.
//!
//! With `R = ∞` the network is complete, Metropolis weights are `1/n`, one consensus
//! round is exact, and every velocity is the centralized gradient's.
//!
//! **Starts outside `F`.** The robots first contract towards their centroid, as the
//! centralized controller does (the centroid and the moments are averages consensus
//! gives; that phase is simulated with their exact values, its messages not counted).
//!
//! **Safe behaviour.** A robot whose estimates lie outside the barrier's set `F` (the
//! barrier is infinite there) follows the cost without the barrier. When the network is
//! disconnected the robots cannot agree on global moments: every robot holds its position
//! for that step, and the report says when it happened. The simulator finds the
//! components itself, as an observer; a swarm would run a distributed membership count,
//! whose messages are not counted here.

use std::time::Instant;

use rayon::prelude::*;
use serde::Serialize;
use thiserror::Error;

use crate::control::flow::{Controller, FlowReport, StartReport};
use crate::control::motion::{Ending, Integrator, MotionReport, Recorder};
use crate::model::error::SettingError;
use crate::model::network::{Formation, NetworkMatrix, NetworkModel};

/// Above this many robots, the robots' computations run in parallel (rayon); below, the
/// per-step overhead of a parallel loop exceeds the work.
const PARALLEL_FROM: usize = 64;

/// Bytes of one position message per coordinate, and of its header (the robot's id and
/// its degree).
const POSITION_BYTES: usize = 8;
const HEADER_BYTES: usize = 8;
/// Bytes of one entry `(id, value)` of a walk row.
const ENTRY_BYTES: usize = 12;

/// The decentralized controller's settings.
///
/// ```
/// use spectral_design::control::decentralized::DecentralizedSettings;
/// let s = DecentralizedSettings::default().with_consensus_rounds(5).unwrap();
/// assert_eq!(s.consensus_rounds(), 5);
/// assert!(DecentralizedSettings::default().with_consensus_rounds(0).is_err());
/// assert!(DecentralizedSettings::default().with_control_period(-1.0).is_err());
/// ```
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DecentralizedSettings {
    consensus_rounds: usize,
    control_period: f64,
    max_speed: f64,
}

impl Default for DecentralizedSettings {
    /// 20 consensus rounds per step, a control period of 0.01, speed limit 1.
    fn default() -> Self {
        DecentralizedSettings {
            consensus_rounds: 20,
            control_period: 0.01,
            max_speed: 1.0,
        }
    }
}

impl DecentralizedSettings {
    /// Consensus rounds per control step (at least 1).
    pub fn with_consensus_rounds(mut self, k: usize) -> Result<Self, SettingError> {
        self.consensus_rounds = SettingError::at_least("the consensus rounds", k, 1)?;
        Ok(self)
    }

    /// The control period `T` (finite, `> 0`).
    pub fn with_control_period(mut self, t: f64) -> Result<Self, SettingError> {
        self.control_period = SettingError::positive("the control period", t)?;
        Ok(self)
    }

    /// The per-robot speed limit `v` (finite, `> 0`).
    pub fn with_max_speed(mut self, v: f64) -> Result<Self, SettingError> {
        self.max_speed = SettingError::positive("the speed limit", v)?;
        Ok(self)
    }

    /// Consensus rounds per control step.
    pub fn consensus_rounds(&self) -> usize {
        self.consensus_rounds
    }

    /// The control period.
    pub fn control_period(&self) -> f64 {
        self.control_period
    }

    /// The speed limit.
    pub fn max_speed(&self) -> f64 {
        self.max_speed
    }
}

/// A decentralized run that cannot be set up.
#[derive(Debug, Error)]
#[non_exhaustive]
pub enum DecentralizedError {
    /// The cost is not a function of the moments (the eigenvalue cost): robots cannot
    /// compute eigenvalues from local data.
    #[error(
        "the decentralized controller matches moments (--cost moments or weighted): \
         eigenvalues are not computable from what a robot learns from its neighbours"
    )]
    NotMoments,
    /// A Laplacian target.
    #[error("the decentralized controller is for adjacency spectra; this target is a Laplacian's")]
    Laplacian,
    /// The start is outside the barrier's set and no contraction brings it in.
    #[error(
        "the start is outside the barrier's set F and contracting the robots towards their \
         centroid does not bring it in: the barrier cannot act"
    )]
    StartOutsideF,
    /// The start does not fit.
    #[error(transparent)]
    Flow(#[from] crate::control::flow::FlowError),
    /// The flow ended with non-finite numbers.
    #[error("the decentralized flow produced non-finite positions at t = {t}")]
    NonFinite {
        /// When.
        t: f64,
    },
}

/// What the robots' communication cost and how well they agreed.
#[derive(Debug, Clone, Serialize)]
pub struct DecentralizedStats {
    /// The communication range (`None`: everyone talks to everyone).
    pub range: Option<f64>,
    /// Consensus rounds per control step.
    pub consensus_rounds: usize,
    /// The control period.
    pub control_period: f64,
    /// The speed limit.
    pub max_speed: f64,
    /// Control steps taken.
    pub control_steps: usize,
    /// Rounds of message passing per step: one for positions, `s − 1` for walks, `K` for
    /// consensus.
    pub rounds_per_step: usize,
    /// Messages sent per robot per control step, averaged over robots and steps.
    pub messages_per_robot_per_step: f64,
    /// The most messages any robot sent in one step.
    pub max_messages_per_robot_per_step: usize,
    /// Bytes sent per robot per control step, averaged.
    pub bytes_per_robot_per_step: f64,
    /// The most bytes any robot sent in one step.
    pub max_bytes_per_robot_per_step: usize,
    /// The largest `(s − 1)`-hop neighbourhood (robots, itself included) any robot held.
    pub largest_neighbourhood: usize,
    /// The largest number of neighbours any robot had.
    pub max_degree: usize,
    /// The consensus error over time: `(t, max_i max_k |z_ik − m_k| / max(1, |m_k|))`
    /// after the step's consensus rounds, at the trajectory's sample times.
    pub consensus_error: Vec<(f64, f64)>,
    /// The largest consensus error of any step.
    pub max_consensus_error: f64,
    /// Robot-steps in which a robot's estimates were outside `F` and it followed the cost
    /// without the barrier.
    pub unbarred_robot_steps: usize,
    /// Steps in which the network was disconnected and every robot held its position.
    pub disconnected_steps: usize,
    /// When the network was first disconnected.
    pub disconnected_at: Option<f64>,
    /// The robots' wall-clock compute per robot per control step, in microseconds (all
    /// threads): message passing, consensus and the gradient, not the simulator's own
    /// measurements of the path.
    pub compute_per_robot_per_step_us: f64,
}

/// A decentralized flow: the centralized flow's report, the decentralized statistics and
/// the sampled trajectory.
#[derive(Debug, Clone, Serialize)]
pub struct DecentralizedReport {
    /// What the flow did, in the shape of the centralized flow's report.
    #[serde(flatten)]
    pub flow: FlowReport,
    /// Communication and agreement.
    pub decentralized: DecentralizedStats,
}

/// A decentralized run: the report and the sampled trajectory.
#[derive(Debug, Clone)]
pub struct Decentralized {
    /// The summary.
    pub report: DecentralizedReport,
    /// Sample times.
    pub times: Vec<f64>,
    /// Stacked positions at the sample times.
    pub states: Vec<Vec<f64>>,
}

/// One robot's view after the message passing of a step.
struct Local {
    /// Its rows `(A^p)_{i·}`, `p = 0..s−1`, as sorted `(j, value)`.
    rows: Vec<Vec<(usize, f64)>>,
    /// Its closed walks `[A^k]_ii`, `k = 1..s`.
    walks: Vec<f64>,
}

/// What the robots computed in a step: their velocities, their shares `∂m_k/∂x_i` of the
/// moments' gradients, whether each followed the cost without the barrier, their moment
/// estimates, and the links they used.
struct Velocities {
    u: Vec<f64>,
    moment_gradients: Vec<Vec<f64>>,
    unbarred: Vec<bool>,
    estimates: Vec<Vec<f64>>,
    links: Vec<Vec<(usize, f64)>>,
}

/// The fraction of the way to the barrier's wall a step may go, by the robots' prediction
/// of the moments after it (as interior-point methods keep their iterates inside).
const TO_THE_WALL: f64 = 0.5;

/// Each robot's step gain, adapted from the cost its own estimates give: a step after
/// which the cost rose was too long for a stiff direction (an explicit step beyond
/// `2/λ_max` of the Hessian oscillates), so the gain halves; after a step that lowered it
/// the gain grows by a fifth, up to 1. With exact consensus every robot sees the same
/// cost and keeps the same gain. No messages: the estimates are already there.
struct Gains {
    gain: Vec<f64>,
    last: Vec<f64>,
}

impl Gains {
    fn new(n: usize) -> Gains {
        Gains {
            gain: vec![1.0; n],
            last: vec![f64::INFINITY; n],
        }
    }

    fn apply(
        &mut self,
        cost: &dyn crate::control::costs::SpectralCost,
        unbarred: &dyn crate::control::costs::SpectralCost,
        v: &Velocities,
        moves: &mut [f64],
        d: usize,
    ) {
        let s = v.estimates.first().map_or(0, Vec::len);
        let mut scratch = vec![0.0; s];
        for (i, z) in v.estimates.iter().enumerate() {
            let c: &dyn crate::control::costs::SpectralCost =
                if v.unbarred[i] { unbarred } else { cost };
            let f = c.value_and_moment_derivative(z, &mut scratch);
            if f.is_finite() && self.last[i].is_finite() {
                if f > self.last[i] + 1e-14 * self.last[i].abs() {
                    self.gain[i] *= 0.5;
                } else {
                    self.gain[i] = (self.gain[i] * 1.2).min(1.0);
                }
            }
            self.last[i] = f;
            moves[i * d..(i + 1) * d]
                .iter_mut()
                .for_each(|m| *m *= self.gain[i]);
        }
    }
}

/// The robots' state between steps: their moment estimates and last walks.
struct Memory {
    z: Vec<Vec<f64>>,
    walks: Vec<Vec<f64>>,
}

/// The communication graph at stacked positions `x`: robot `i`'s neighbours `j` (those
/// within the range) with the weights `a_ij > 0` of the links.
///
/// ```
/// use spectral_design::control::decentralized::communication_links;
/// use spectral_design::{Metric, NetworkModel};
/// let m = NetworkModel::new(1, 1.0, Metric::L2).unwrap().with_range(Some(1.5)).unwrap();
/// let links = communication_links(&m, &[0.0, 1.0, 2.0]);
/// assert_eq!(links[0].len(), 1); // 0 — 1 — 2: robot 0 does not reach robot 2
/// assert_eq!(links[1].len(), 2);
/// ```
pub fn communication_links(model: &NetworkModel, x: &[f64]) -> Vec<Vec<(usize, f64)>> {
    links(model, x, x.len() / model.dim)
}

/// The closed walks `[A^k]_ii`, `k = 1..s`, of every robot `i`, as the robots compute them
/// by `s − 1` rounds of message passing over `links` ([`communication_links`]).
pub fn closed_walks(links: &[Vec<(usize, f64)>], s: usize) -> Vec<Vec<f64>> {
    walk_rows(links, s.max(1))
        .0
        .into_iter()
        .map(|l| l.walks)
        .collect()
}

/// `rounds` rounds of Metropolis consensus on the robots' vectors `z` over `links`:
/// `z_i ← z_i + Σ_j W_ij (z_j − z_i)`, `W_ij = 1/(1 + max(deg_i, deg_j))`.
pub fn metropolis_consensus(z: &mut [Vec<f64>], links: &[Vec<(usize, f64)>], rounds: usize) {
    consensus(z, links, rounds);
}

/// The Metropolis matrix `W` of `links` (symmetric, doubly stochastic): after `K` rounds
/// the estimates' distance from their average shrinks by at least `ρ^K`, where `ρ` is
/// the largest `|λ|` of `W` other than its eigenvalue 1 (on a connected network).
pub fn metropolis_matrix(links: &[Vec<(usize, f64)>]) -> nalgebra::DMatrix<f64> {
    let n = links.len();
    let degree: Vec<usize> = links.iter().map(Vec::len).collect();
    let mut w = nalgebra::DMatrix::zeros(n, n);
    for (i, l) in links.iter().enumerate() {
        let mut diag = 1.0;
        for &(j, _) in l {
            let v = 1.0 / (1.0 + degree[i].max(degree[j]) as f64);
            w[(i, j)] = v;
            diag -= v;
        }
        w[(i, i)] = diag;
    }
    w
}

/// The communication graph: robot `i`'s neighbours and link weights `a_ij > 0`.
fn links(model: &NetworkModel, x: &[f64], n: usize) -> Vec<Vec<(usize, f64)>> {
    let d = model.dim;
    let row = |i: usize| -> Vec<(usize, f64)> {
        (0..n)
            .filter(|&j| j != i)
            .filter_map(|j| {
                let a = model.weight(&x[i * d..(i + 1) * d], &x[j * d..(j + 1) * d]);
                (a > 0.0).then_some((j, a))
            })
            .collect()
    };
    if n >= PARALLEL_FROM {
        (0..n).into_par_iter().map(row).collect()
    } else {
        (0..n).map(row).collect()
    }
}

/// The number of connected components of the communication graph.
fn components(links: &[Vec<(usize, f64)>]) -> usize {
    let n = links.len();
    let mut seen = vec![false; n];
    let mut count = 0;
    let mut stack = Vec::new();
    for s in 0..n {
        if seen[s] {
            continue;
        }
        count += 1;
        seen[s] = true;
        stack.push(s);
        while let Some(i) = stack.pop() {
            for &(j, _) in &links[i] {
                if !seen[j] {
                    seen[j] = true;
                    stack.push(j);
                }
            }
        }
    }
    count
}

/// The walk rows of every robot by `s − 1` rounds of message passing, and the bytes each
/// robot sent doing it.
fn walk_rows(links: &[Vec<(usize, f64)>], s: usize) -> (Vec<Local>, Vec<usize>) {
    let n = links.len();
    let mut rows: Vec<Vec<Vec<(usize, f64)>>> = (0..n).map(|i| vec![vec![(i, 1.0)]]).collect();
    let mut bytes = vec![0usize; n];
    for p in 1..s {
        // Round p: every robot sends its row of A^{p−1} to each neighbour; each forms its
        // row of A^p from the rows received.
        for (i, b) in bytes.iter_mut().enumerate() {
            *b += links[i].len() * (HEADER_BYTES + ENTRY_BYTES * rows[i][p - 1].len());
        }
        let next = |i: usize| -> Vec<(usize, f64)> {
            let mut acc: std::collections::BTreeMap<usize, f64> = std::collections::BTreeMap::new();
            for &(j, a) in &links[i] {
                for &(k, v) in &rows[j][p - 1] {
                    *acc.entry(k).or_insert(0.0) += a * v;
                }
            }
            acc.into_iter().collect()
        };
        let new: Vec<Vec<(usize, f64)>> = if n >= PARALLEL_FROM {
            (0..n).into_par_iter().map(next).collect()
        } else {
            (0..n).map(next).collect()
        };
        for (r, row) in rows.iter_mut().zip(new) {
            r.push(row);
        }
    }
    let locals = rows
        .into_iter()
        .zip(links)
        .map(|(rows, l)| {
            // [A^k]_ii = Σ_j a_ij [A^{k−1}]_ij, from the robot's own rows.
            let walks = (1..=s)
                .map(|k| {
                    let row = &rows[k - 1];
                    l.iter().map(|&(j, a)| a * entry(row, j)).sum::<f64>()
                })
                .collect();
            Local { rows, walks }
        })
        .collect();
    (locals, bytes)
}

/// Entry `j` of a sorted sparse row.
fn entry(row: &[(usize, f64)], j: usize) -> f64 {
    row.binary_search_by_key(&j, |e| e.0)
        .map_or(0.0, |k| row[k].1)
}

/// `K` rounds of Metropolis consensus on the estimates `z`, over `links`.
fn consensus(z: &mut [Vec<f64>], links: &[Vec<(usize, f64)>], rounds: usize) {
    let n = z.len();
    let degree: Vec<usize> = links.iter().map(Vec::len).collect();
    for _ in 0..rounds {
        let step = |i: usize| -> Vec<f64> {
            let mut out = z[i].clone();
            for &(j, _) in &links[i] {
                let w = 1.0 / (1.0 + degree[i].max(degree[j]) as f64);
                for (o, (a, b)) in out.iter_mut().zip(z[j].iter().zip(&z[i])) {
                    *o += w * (a - b);
                }
            }
            out
        };
        let next: Vec<Vec<f64>> = if n >= PARALLEL_FROM {
            (0..n).into_par_iter().map(step).collect()
        } else {
            (0..n).map(step).collect()
        };
        z.clone_from_slice(&next);
    }
}

/// The decentralized controller on the law of a centralized [`Controller`].
pub struct DecentralizedController<'a> {
    controller: &'a Controller,
    settings: DecentralizedSettings,
}

impl<'a> DecentralizedController<'a> {
    /// The decentralized version of `controller`'s law (the same cost, barrier, moments
    /// and horizon). Fails for the eigenvalue cost and for Laplacian targets.
    pub fn new(
        controller: &'a Controller,
        settings: DecentralizedSettings,
    ) -> Result<Self, DecentralizedError> {
        let law = controller.law();
        if law.model.matrix != NetworkMatrix::Adjacency {
            return Err(DecentralizedError::Laplacian);
        }
        if law.cost.moment_order().is_none() {
            return Err(DecentralizedError::NotMoments);
        }
        Ok(DecentralizedController {
            controller,
            settings,
        })
    }

    /// The velocities every robot computes at `x` from `memory` (updated), with the
    /// per-robot bytes sent and the number of robots that followed the unbarred cost.
    /// `None` for the velocities when the network is disconnected.
    fn velocities(
        &self,
        x: &[f64],
        memory: &mut Option<Memory>,
    ) -> (Option<Velocities>, StepCounts) {
        let law = self.controller.law();
        let (model, n, s) = (law.model, law.n, law.s);
        let d = model.dim;
        let links = links(model, x, n);
        let degree_max = links.iter().map(Vec::len).max().unwrap_or(0);
        let mut bytes: Vec<usize> = links
            .iter()
            .map(|l| l.len() * (HEADER_BYTES + POSITION_BYTES * d))
            .collect();
        let mut messages: Vec<usize> = links.iter().map(Vec::len).collect();
        let (locals, walk_bytes) = walk_rows(&links, s);
        for (i, b) in walk_bytes.iter().enumerate() {
            bytes[i] += b;
            messages[i] += links[i].len() * (s - 1);
        }
        // Dynamic average consensus: warm start, moved by the change of the own walks.
        let walks: Vec<Vec<f64>> = locals.iter().map(|l| l.walks.clone()).collect();
        let mut z = match memory.take() {
            Some(m) => {
                m.z.iter()
                    .zip(&m.walks)
                    .zip(&walks)
                    .map(|((z, old), new)| {
                        z.iter()
                            .zip(old.iter().zip(new))
                            .map(|(z, (o, w))| z + w - o)
                            .collect()
                    })
                    .collect()
            }
            None => walks.clone(),
        };
        let k = self.settings.consensus_rounds;
        consensus(&mut z, &links, k);
        for (i, b) in bytes.iter_mut().enumerate() {
            *b += k * links[i].len() * (HEADER_BYTES + 8 * s);
            messages[i] += k * links[i].len();
        }
        // The consensus error against the true moments (an observer's measure).
        let truth: Vec<f64> = (0..s)
            .map(|q| walks.iter().map(|w| w[q]).sum::<f64>() / n as f64)
            .collect();
        let error = z
            .iter()
            .flat_map(|zi| {
                zi.iter()
                    .zip(&truth)
                    .map(|(a, b)| (a - b).abs() / b.abs().max(1.0))
            })
            .fold(0.0, f64::max);
        let neighbourhood = locals
            .iter()
            .map(|l| l.rows.last().map_or(1, Vec::len))
            .max()
            .unwrap_or(1);
        let connected = components(&links) == 1;
        let counts = StepCounts {
            messages,
            bytes,
            consensus_error: error,
            neighbourhood,
            degree_max,
            unbarred: 0,
            connected,
        };
        *memory = Some(Memory {
            z: z.clone(),
            walks,
        });
        let z = z;
        if !connected {
            return (None, counts);
        }
        // Each robot's share of the gradient from its own estimates.
        let robot = |i: usize| -> (Vec<f64>, Vec<f64>, bool) {
            let mut g = vec![0.0; s];
            let mut unbarred = false;
            let f = law.cost.value_and_moment_derivative(&z[i], &mut g);
            if !f.is_finite() || g.iter().any(|v| !v.is_finite()) {
                unbarred = true;
                g.iter_mut().for_each(|v| *v = 0.0);
                law.unbarred.value_and_moment_derivative(&z[i], &mut g);
            }
            let xi = &x[i * d..(i + 1) * d];
            let mut u = vec![0.0; d];
            // ∂m_k/∂x_i, k = 1..s, stacked: for the step's prediction of the moments.
            let mut dm = vec![0.0; s * d];
            let mut dir = [0.0; 3];
            let local = &locals[i];
            for &(j, a) in &links[i] {
                let xj = &x[j * d..(j + 1) * d];
                let slope = -model.c * model.rate(model.metric.distance(xi, xj), a);
                model.metric.distance_gradient(xi, xj, &mut dir[..d]);
                // ∂tr(A^k)/∂a_ij = 2k [A^{k−1}]_ij, so ∂m_k/∂a_ij = (2k/n) [A^{k−1}]_ij and
                // ∂F/∂a_ij = Σ_k g_k ∂m_k/∂a_ij.
                let mut df_da = 0.0;
                for k in 1..=s {
                    let dk = 2.0 * k as f64 / n as f64 * entry(&local.rows[k - 1], j);
                    df_da += g[k - 1] * dk;
                    for r in 0..d {
                        dm[(k - 1) * d + r] += dk * slope * dir[r];
                    }
                }
                for r in 0..d {
                    u[r] -= df_da * slope * dir[r];
                }
            }
            (u, dm, unbarred)
        };
        let per: Vec<(Vec<f64>, Vec<f64>, bool)> = if n >= PARALLEL_FROM {
            (0..n).into_par_iter().map(robot).collect()
        } else {
            (0..n).map(robot).collect()
        };
        let mut counts = counts;
        counts.unbarred = per.iter().filter(|p| p.2).count();
        let mut velocity = Vec::with_capacity(n * d);
        let mut gradients = Vec::with_capacity(n);
        let mut unbarred = Vec::with_capacity(n);
        for (u, dm, ub) in per {
            velocity.extend(u);
            gradients.push(dm);
            unbarred.push(ub);
        }
        (
            Some(Velocities {
                u: velocity,
                moment_gradients: gradients,
                unbarred,
                estimates: z,
                links,
            }),
            counts,
        )
    }

    /// The robots' moves over a step of length `dt` from their velocities: each limited to
    /// the speed, then, with the barrier, shortened so that the moments the robots
    /// predict after the step stay inside `F`. The prediction is a sum over the robots,
    /// `Δm_k = Σ_i ∂m_k/∂x_i · Δx_i`, found by `K` more rounds of consensus on the robots'
    /// shares; each robot keeps `θ_i = min(1, ½ (ẑ_ik − m*_k)/(−Δm̂_k))` of its move over the
    /// moments `k ≥ 2` its estimates say would fall (a robot whose estimates are outside
    /// `F` already moves in full).
    fn moves(&self, v: &Velocities, dt: f64, counts: &mut StepCounts) -> Vec<f64> {
        let law = self.controller.law();
        let (n, d, s) = (law.n, law.model.dim, law.s);
        let limit = self.settings.max_speed;
        let mut moves = v.u.clone();
        for chunk in moves.chunks_mut(d) {
            let speed = chunk.iter().map(|a| a * a).sum::<f64>().sqrt();
            let scale = if speed > limit { limit / speed } else { 1.0 };
            chunk.iter_mut().for_each(|m| *m *= dt * scale);
        }
        if !law.barred || s < 2 {
            return moves;
        }
        // Each robot's share n·∂m_k/∂x_i·Δx_i, averaged by consensus into Δm_k.
        let mut share: Vec<Vec<f64>> = (0..n)
            .map(|i| {
                (0..s)
                    .map(|k| {
                        n as f64
                            * (0..d)
                                .map(|r| v.moment_gradients[i][k * d + r] * moves[i * d + r])
                                .sum::<f64>()
                    })
                    .collect()
            })
            .collect();
        let rounds = self.settings.consensus_rounds;
        consensus(&mut share, &v.links, rounds);
        for (i, l) in v.links.iter().enumerate() {
            counts.bytes[i] += rounds * l.len() * (HEADER_BYTES + 8 * s);
            counts.messages[i] += rounds * l.len();
        }
        for i in 0..n {
            if v.unbarred[i] {
                continue;
            }
            let mut theta: f64 = 1.0;
            for k in 2..=s {
                let fall = -share[i][k - 1];
                let room = v.estimates[i][k - 1] - law.target_moments[k - 1];
                if fall > 0.0 && room > 0.0 {
                    theta = theta.min(TO_THE_WALL * room / fall);
                }
            }
            moves[i * d..(i + 1) * d]
                .iter_mut()
                .for_each(|m| *m *= theta);
        }
        moves
    }

    /// Every robot's velocity at `x` after one step's message passing and consensus from
    /// scratch (no warm start), before the speed limit: with `R = ∞` the centralized
    /// gradient's `−∇F`. `None` when the network is disconnected.
    pub fn velocity(&self, x: &[f64]) -> Option<Vec<f64>> {
        self.control_step(x).0
    }

    /// One control step at `x` from scratch: the velocities ([`Self::velocity`], before
    /// the speed limit and the step's shortening) and what the robots sent and held doing
    /// it, the prediction rounds of the step included.
    pub fn control_step(&self, x: &[f64]) -> (Option<Vec<f64>>, StepSummary) {
        let mut memory = None;
        let (v, mut c) = self.velocities(x, &mut memory);
        // The step's prediction rounds are part of the step's messages.
        if let Some(v) = &v {
            self.moves(v, self.settings.control_period, &mut c);
        }
        let u = v.map(|v| v.u);
        let n = c.messages.len().max(1) as f64;
        let summary = StepSummary {
            messages_per_robot: c.messages.iter().sum::<usize>() as f64 / n,
            max_messages: c.messages.iter().copied().max().unwrap_or(0),
            bytes_per_robot: c.bytes.iter().sum::<usize>() as f64 / n,
            max_bytes: c.bytes.iter().copied().max().unwrap_or(0),
            largest_neighbourhood: c.neighbourhood,
            max_degree: c.degree_max,
            consensus_error: c.consensus_error,
            connected: c.connected,
        };
        (u, summary)
    }

    /// Run from `start` to the horizon.
    pub fn flow(&self, start: &Formation) -> Result<Decentralized, DecentralizedError> {
        let clock = Instant::now();
        self.controller.check_start(start)?;
        let law = self.controller.law();
        // A start outside F: the robots first contract towards their centroid, as the
        // centralized controller does, until every moment is inside F with a margin. The
        // centroid and the moments are averages the robots can agree on by consensus; this
        // phase is simulated with their exact values, and its messages are not counted.
        let (entry, start_report) =
            if law.barred && !self.controller.in_feasible_set(start.coords()) {
                let (entry, report) = self
                    .controller
                    .enter_feasible_set(start, Some(self.settings.max_speed));
                if !report.barrier_active {
                    return Err(DecentralizedError::StartOutsideF);
                }
                (entry, report)
            } else {
                (
                    None,
                    StartReport {
                        in_feasible_set: true,
                        remedy: None,
                        barrier_active: law.barred,
                        flow_started_at: 0.0,
                    },
                )
            };
        let x0 = entry.as_ref().map_or(start.coords(), |m| m.last()).to_vec();
        let (model, n) = (law.model, law.n);
        let d = model.dim;
        let period = self.settings.control_period;
        let t0 = start_report.flow_started_at;
        let horizon = t0 + law.horizon;
        let mut recorder = Recorder::new(model, law.workspace, t0, &x0, horizon, law.samples);
        let mut x = x0.clone();
        let mut memory = None;
        // Each robot's gain and the cost its estimates gave last step.
        let mut gains = Gains::new(n);
        let mut robots_time = 0.0;
        let mut t = t0;
        let mut step = 0usize;
        let mut stats = Totals::default();
        let mut consensus_error = Vec::new();
        let mut next_record = t0;
        let record_every = horizon / law.samples.max(1) as f64;
        let mut ending = (Ending::Horizon, "horizon reached".to_string());
        while t < horizon * (1.0 - 1e-12) {
            // The flow's step limit bounds the control steps: at a small control period
            // a long horizon is millions of them, each a round of messages.
            if step >= law.max_steps {
                ending = (
                    Ending::StepLimit,
                    format!(
                        "the step limit ({} control steps) was reached at t = {} before the \
                         horizon",
                        law.max_steps,
                        crate::control::motion::Time(t)
                    ),
                );
                break;
            }
            let dt = period.min(horizon - t);
            let robots_clock = Instant::now();
            let (velocities, mut counts) = self.velocities(&x, &mut memory);
            if let Some(v) = velocities {
                let mut moves = self.moves(&v, dt, &mut counts);
                gains.apply(law.cost, law.unbarred, &v, &mut moves, d);
                for (xi, m) in x.iter_mut().zip(&moves) {
                    *xi += m;
                }
            }
            // The robots' own work; the observer's measurements (the path's closest
            // approaches, O(n²) per step) are not theirs.
            robots_time += robots_clock.elapsed().as_secs_f64();
            stats.add(&counts, t);
            if t >= next_record {
                consensus_error.push((t, counts.consensus_error));
                next_record = t + record_every.min(10.0 * period.max(t * 0.01));
            }
            if x.iter().any(|v| !v.is_finite()) {
                return Err(DecentralizedError::NonFinite { t });
            }
            // The time from the step count, not a running sum: a million sums of 10⁻³
            // fell short of a horizon of 1000 by more than its rounding, and the run
            // "reached the step limit at t = 1000 before the horizon".
            t = if horizon - t <= period {
                horizon
            } else {
                (t0 + (step + 1) as f64 * period).min(horizon)
            };
            step += 1;
            recorder.step(t, &x);
        }
        let motion = recorder.finish(ending.0, ending.1, step as u64, Integrator::SampledData);
        let motion = match entry {
            Some(entry) => entry.then(motion),
            None => motion,
        };
        let eval = crate::control::costs::evaluate(model, &x, law.cost);
        let steps = step.max(1) as f64;
        let elapsed = clock.elapsed().as_secs_f64();
        let flow = FlowReport {
            cost: law.cost_kind,
            moments_matched: law.s,
            barrier_epsilon: law.barrier_epsilon,
            moment_scale: law.sigma,
            start: start_report,
            final_formation: x.chunks(d).map(<[f64]>::to_vec).collect(),
            target_eigenvalues: law.target_eigenvalues.map(<[f64]>::to_vec),
            target_moments: law.target_moments.to_vec(),
            motion: MotionReport::of(model, &motion, law.target_eigenvalues, law.target_moments),
            final_cost: eval.value,
            final_gradient_norm: eval.gradient.iter().map(|g| g * g).sum::<f64>().sqrt(),
            time_s: elapsed,
        };
        let decentralized = DecentralizedStats {
            range: model.range,
            consensus_rounds: self.settings.consensus_rounds,
            control_period: period,
            max_speed: self.settings.max_speed,
            control_steps: step,
            rounds_per_step: 1
                + (law.s - 1)
                + self.settings.consensus_rounds * if law.barred && law.s >= 2 { 2 } else { 1 },
            messages_per_robot_per_step: stats.messages as f64 / (n as f64 * steps),
            max_messages_per_robot_per_step: stats.max_messages,
            bytes_per_robot_per_step: stats.bytes as f64 / (n as f64 * steps),
            max_bytes_per_robot_per_step: stats.max_bytes,
            largest_neighbourhood: stats.neighbourhood,
            max_degree: stats.degree,
            consensus_error,
            max_consensus_error: stats.consensus_error,
            unbarred_robot_steps: stats.unbarred,
            disconnected_steps: stats.disconnected,
            disconnected_at: stats.disconnected_at,
            compute_per_robot_per_step_us: 1e6 * robots_time / (n as f64 * steps),
        };
        Ok(Decentralized {
            report: DecentralizedReport {
                flow,
                decentralized,
            },
            times: motion.times,
            states: motion.states,
        })
    }
}

/// What one control step cost the robots.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct StepSummary {
    /// Messages sent per robot, averaged over the robots.
    pub messages_per_robot: f64,
    /// The most any robot sent.
    pub max_messages: usize,
    /// Bytes sent per robot, averaged.
    pub bytes_per_robot: f64,
    /// The most bytes any robot sent.
    pub max_bytes: usize,
    /// The largest `(s − 1)`-hop neighbourhood held.
    pub largest_neighbourhood: usize,
    /// The largest degree.
    pub max_degree: usize,
    /// The consensus error after the step's rounds.
    pub consensus_error: f64,
    /// Whether the network was connected.
    pub connected: bool,
}

/// One step's counts.
struct StepCounts {
    messages: Vec<usize>,
    bytes: Vec<usize>,
    consensus_error: f64,
    neighbourhood: usize,
    degree_max: usize,
    unbarred: usize,
    connected: bool,
}

/// Counts over the run.
#[derive(Default)]
struct Totals {
    messages: usize,
    max_messages: usize,
    bytes: usize,
    max_bytes: usize,
    neighbourhood: usize,
    degree: usize,
    consensus_error: f64,
    unbarred: usize,
    disconnected: usize,
    disconnected_at: Option<f64>,
}

impl Totals {
    fn add(&mut self, c: &StepCounts, t: f64) {
        self.messages += c.messages.iter().sum::<usize>();
        self.max_messages = self
            .max_messages
            .max(c.messages.iter().copied().max().unwrap_or(0));
        self.bytes += c.bytes.iter().sum::<usize>();
        self.max_bytes = self
            .max_bytes
            .max(c.bytes.iter().copied().max().unwrap_or(0));
        self.neighbourhood = self.neighbourhood.max(c.neighbourhood);
        self.degree = self.degree.max(c.degree_max);
        self.consensus_error = self.consensus_error.max(c.consensus_error);
        self.unbarred += c.unbarred;
        if !c.connected {
            self.disconnected += 1;
            self.disconnected_at.get_or_insert(t);
        }
    }
}
