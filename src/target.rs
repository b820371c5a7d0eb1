//! Target files: what spectrum to design for, under which model and constraints.
//! The schema is documented in `docs/targets.md`.

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::error::{ModelError, TargetError, TargetProblem};
use crate::network::{Formation, Metric, NetworkModel};

/// An axis-aligned box the robots must stay in.
///
/// ```
/// use spectral_design::Workspace;
/// let w = Workspace::new(vec![0.0, 0.0], vec![2.0, 1.0]).unwrap();
/// assert!(w.contains(&[1.0, 0.5]) && !w.contains(&[3.0, 0.5]));
/// assert!(Workspace::new(vec![1.0], vec![0.0]).is_err());
/// ```
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Workspace {
    /// Lower corner.
    pub min: Vec<f64>,
    /// Upper corner.
    pub max: Vec<f64>,
}

impl Workspace {
    /// A box with `min < max` in every coordinate.
    pub fn new(min: Vec<f64>, max: Vec<f64>) -> Result<Self, String> {
        if min.len() != max.len() {
            return Err(format!(
                "workspace min has {} coordinates but max has {}",
                min.len(),
                max.len()
            ));
        }
        if let Some(r) =
            (0..min.len()).find(|&r| min[r].partial_cmp(&max[r]).is_none_or(|o| o.is_ge()))
        {
            return Err(format!(
                "workspace is inverted or empty in coordinate {r}: min {} is not below max {}",
                min[r], max[r]
            ));
        }
        Ok(Workspace { min, max })
    }

    /// Whether a point lies in the closed box (with a relative slack of `1e-12` for
    /// rounding in exported coordinates).
    pub fn contains(&self, p: &[f64]) -> bool {
        p.iter().enumerate().all(|(r, &v)| {
            let slack = 1e-12 * (1.0 + self.min[r].abs().max(self.max[r].abs()));
            v >= self.min[r] - slack && v <= self.max[r] + slack
        })
    }

    /// Side lengths.
    pub fn sides(&self) -> Vec<f64> {
        self.min.iter().zip(&self.max).map(|(a, b)| b - a).collect()
    }

    /// The largest distance between two points of the box under `metric`.
    pub fn diameter(&self, metric: Metric) -> f64 {
        metric.distance(&self.min, &self.max)
    }
}

/// The spacing and workspace constraints of a target.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Constraints {
    /// Minimum distance between any two robots, under the target's metric (0 = none).
    pub spacing: f64,
    /// Box every robot must stay in, if any.
    pub workspace: Option<Workspace>,
}

impl Constraints {
    /// The worst violation of the constraints by a formation (0 when all hold): the
    /// spacing shortfall `r − min_ij ‖x_i − x_j‖` and the largest distance outside the box.
    pub fn violation(&self, formation: &Formation, metric: Metric) -> f64 {
        let mut worst: f64 = 0.0;
        if self.spacing > 0.0 {
            worst = worst.max(self.spacing - formation.min_distance(metric).0);
        }
        if let Some(w) = &self.workspace {
            for i in 0..formation.n() {
                for (r, &v) in formation.position(i).iter().enumerate() {
                    worst = worst.max(w.min[r] - v).max(v - w.max[r]);
                }
            }
        }
        worst
    }
}

/// What the target asks for.
#[derive(Debug, Clone, PartialEq)]
pub enum Spec {
    /// A formation whose spectrum is wanted; it is its own certificate of realizability.
    Formation(Formation),
    /// The full spectrum, ascending.
    Eigenvalues(Vec<f64>),
    /// The moments `m_1..m_s`, `s ≤ n`.
    Moments(Vec<f64>),
}

/// A validated target.
///
/// ```
/// use spectral_design::Target;
/// let t = Target::from_json(r#"{"dim": 2, "c": 1, "metric": "l2",
///     "eigenvalues": [-0.5, 0.5]}"#).unwrap();
/// assert_eq!((t.n, t.moments_to_match), (2, 2));
/// let err = Target::from_json(r#"{"dim": 2, "c": 1, "metric": "l2"}"#).unwrap_err();
/// assert!(err.to_string().contains("exactly one of"));
/// ```
#[derive(Debug, Clone, PartialEq)]
pub struct Target {
    /// Display name.
    pub name: Option<String>,
    /// Dimension, decay constant and metric.
    pub model: NetworkModel,
    /// Number of robots.
    pub n: usize,
    /// What is to be matched.
    pub spec: Spec,
    /// How many moments the moment-based costs match (`s`, 1..=n).
    pub moments_to_match: usize,
    /// Spacing and workspace.
    pub constraints: Constraints,
}

/// The file as written, before validation.
#[derive(Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct TargetFile {
    #[serde(default, skip_serializing_if = "Option::is_none")]
    name: Option<String>,
    dim: usize,
    c: f64,
    metric: Metric,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    n: Option<usize>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    formation: Option<Vec<Vec<f64>>>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    eigenvalues: Option<Vec<f64>>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    moments: Option<Vec<f64>>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    moments_to_match: Option<usize>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    spacing: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    workspace: Option<Workspace>,
}

/// Read a JSON file into a string, with the errors a user can act on.
pub(crate) fn read_json_file(path: &Path) -> Result<String, TargetError> {
    let wrap = |problem| TargetError {
        path: path.to_path_buf(),
        problem,
    };
    if path.is_dir() {
        return Err(wrap(TargetProblem::Directory));
    }
    let text = std::fs::read_to_string(path).map_err(|e| wrap(TargetProblem::Io(e)))?;
    if text.trim().is_empty() {
        return Err(wrap(TargetProblem::Empty));
    }
    Ok(text)
}

impl Target {
    /// Load and validate a target file.
    pub fn load(path: &Path) -> Result<Target, TargetError> {
        let text = read_json_file(path)?;
        Target::from_json(&text).map_err(|problem| TargetError {
            path: path.to_path_buf(),
            problem,
        })
    }

    /// Parse and validate a target from JSON text.
    pub fn from_json(text: &str) -> Result<Target, TargetProblem> {
        let file: TargetFile = serde_json::from_str(text)?;
        Target::validate(file)
    }

    fn validate(file: TargetFile) -> Result<Target, TargetProblem> {
        let invalid = |s: String| TargetProblem::Invalid(s);
        let model = NetworkModel::new(file.dim, file.c, file.metric)?;
        let given = [
            file.formation.is_some(),
            file.eigenvalues.is_some(),
            file.moments.is_some(),
        ];
        if given.iter().filter(|g| **g).count() != 1 {
            return Err(invalid(
                "give exactly one of `formation`, `eigenvalues` or `moments`".into(),
            ));
        }
        let (spec, n) = if let Some(rows) = file.formation {
            if let Some(i) = rows.iter().position(|r| r.len() != file.dim) {
                return Err(ModelError::RaggedRow {
                    robot: i,
                    len: rows[i].len(),
                    dim: file.dim,
                }
                .into());
            }
            let f = Formation::from_rows(&rows)?;
            if let Some((i, j)) = f.coincident_pair() {
                return Err(invalid(format!(
                    "robots {i} and {j} are at the same position"
                )));
            }
            let n = f.n();
            (Spec::Formation(f), n)
        } else if let Some(mut l) = file.eigenvalues {
            if l.len() < 2 {
                return Err(invalid(format!(
                    "`eigenvalues` needs at least 2 values (n ≥ 2), got {}",
                    l.len()
                )));
            }
            l.sort_by(f64::total_cmp);
            let n = l.len();
            (Spec::Eigenvalues(l), n)
        } else {
            let m = file.moments.unwrap_or_default();
            let n = file
                .n
                .ok_or_else(|| invalid("a `moments` target needs `n`".into()))?;
            if m.is_empty() {
                return Err(invalid("`moments` is empty".into()));
            }
            if m.len() > n {
                return Err(invalid(format!(
                    "{} moments given but n = {n}: at most n moments determine the spectrum",
                    m.len()
                )));
            }
            (Spec::Moments(m), n)
        };
        if let Some(given_n) = file.n
            && given_n != n
        {
            return Err(invalid(format!(
                "`n` = {given_n} disagrees with the {n} robots the data describes"
            )));
        }
        if n < 2 {
            return Err(ModelError::TooFewRobots(n).into());
        }
        let available = match &spec {
            Spec::Moments(m) => m.len(),
            _ => n,
        };
        let s = file.moments_to_match.unwrap_or(available);
        if s < 1 || s > available {
            return Err(invalid(format!(
                "`moments_to_match` = {s} is outside 1..={available}"
            )));
        }
        let spacing = file.spacing.unwrap_or(0.0);
        if spacing < 0.0 {
            return Err(invalid(format!("`spacing` must be ≥ 0, got {spacing}")));
        }
        let workspace = match file.workspace {
            None => None,
            Some(w) => {
                if w.min.len() != file.dim || w.max.len() != file.dim {
                    return Err(invalid(format!(
                        "workspace min/max have {}/{} coordinates, expected dim = {}",
                        w.min.len(),
                        w.max.len(),
                        file.dim
                    )));
                }
                Some(Workspace::new(w.min, w.max).map_err(invalid)?)
            }
        };
        Ok(Target {
            name: file.name,
            model,
            n,
            spec,
            moments_to_match: s,
            constraints: Constraints { spacing, workspace },
        })
    }

    /// The target's display name: its `name`, or a description of what it holds.
    pub fn display_name(&self) -> String {
        self.name.clone().unwrap_or_else(|| {
            let what = match self.spec {
                Spec::Formation(_) => "formation",
                Spec::Eigenvalues(_) => "spectrum",
                Spec::Moments(_) => "moments",
            };
            format!("{what} target, n = {}", self.n)
        })
    }

    /// A target-schema JSON document for `formation` under this target's model and
    /// constraints, so an exported formation can be fed back to `check`.
    pub fn formation_json(&self, formation: &Formation, name: &str) -> serde_json::Value {
        let file = TargetFile {
            name: Some(name.to_string()),
            dim: self.model.dim,
            c: self.model.c,
            metric: self.model.metric,
            n: Some(formation.n()),
            formation: Some(formation.rows()),
            eigenvalues: None,
            moments: None,
            moments_to_match: Some(self.moments_to_match),
            spacing: (self.constraints.spacing > 0.0).then_some(self.constraints.spacing),
            workspace: self.constraints.workspace.clone(),
        };
        serde_json::to_value(file).expect("a target file always serializes")
    }
}

/// Load a start formation: either a bare array of rows, or an object with a `formation`
/// field (a target file with a formation qualifies).
///
/// ```
/// let dir = tempfile::tempdir().unwrap();
/// let p = dir.path().join("start.json");
/// std::fs::write(&p, "[[0, 0], [1, 0]]").unwrap();
/// let f = spectral_design::target::load_formation(&p).unwrap();
/// assert_eq!(f.n(), 2);
/// ```
pub fn load_formation(path: &Path) -> Result<Formation, TargetError> {
    let wrap = |problem| TargetError {
        path: path.to_path_buf(),
        problem,
    };
    let text = read_json_file(path)?;
    let value: serde_json::Value =
        serde_json::from_str(&text).map_err(|e| wrap(TargetProblem::Json(e)))?;
    let rows = match &value {
        serde_json::Value::Array(_) => Some(value),
        serde_json::Value::Object(map) => map.get("formation").cloned(),
        _ => None,
    }
    .ok_or_else(|| {
        wrap(TargetProblem::Invalid(
            "expected an array of rows or an object with a `formation` field".into(),
        ))
    })?;
    let rows: Vec<Vec<f64>> = serde_json::from_value(rows)
        .map_err(|e| wrap(TargetProblem::Invalid(format!("`formation`: {e}"))))?;
    let f = Formation::from_rows(&rows).map_err(|e| wrap(TargetProblem::Model(e)))?;
    if let Some((i, j)) = f.coincident_pair() {
        return Err(wrap(TargetProblem::Invalid(format!(
            "robots {i} and {j} are at the same position"
        ))));
    }
    Ok(f)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn problem(json: &str) -> String {
        Target::from_json(json).unwrap_err().to_string()
    }

    #[test]
    fn rejects_schema_violations() {
        let base = r#""dim": 2, "c": 1, "metric": "l2""#;
        assert!(
            problem(&format!(
                "{{{base}, \"eigenvalues\": [0.5, -0.5], \"x\": 1}}"
            ))
            .contains("unknown field")
        );
        assert!(problem(&format!("{{{base}, \"formation\": [[0,0],[1]]}}")).contains("robot 1"));
        assert!(
            problem(&format!("{{{base}, \"formation\": [[0,0],[0,0]]}}")).contains("same position")
        );
        assert!(problem(&format!("{{{base}, \"moments\": [0, 1]}}")).contains("needs `n`"));
        assert!(
            problem(&format!("{{{base}, \"n\": 2, \"moments\": [0, 1, 0]}}")).contains("at most n")
        );
        assert!(
            problem(&format!(
                "{{{base}, \"eigenvalues\": [0.5, -0.5], \"n\": 3}}"
            ))
            .contains("disagrees")
        );
        assert!(
            problem(&format!(
                "{{{base}, \"eigenvalues\": [0.5, -0.5], \"moments_to_match\": 3}}"
            ))
            .contains("outside 1..=2")
        );
        assert!(
            problem(&format!(
                "{{{base}, \"eigenvalues\": [0.5, -0.5], \"spacing\": -1}}"
            ))
            .contains("spacing")
        );
        assert!(problem(&format!(
            "{{{base}, \"eigenvalues\": [0.5, -0.5], \"workspace\": {{\"min\": [0, 0], \"max\": [1]}}}}"
        ))
        .contains("expected dim"));
        assert!(problem(&format!(
            "{{{base}, \"eigenvalues\": [0.5, -0.5], \"workspace\": {{\"min\": [0, 2], \"max\": [1, 1]}}}}"
        ))
        .contains("inverted"));
        assert!(
            problem(r#"{"dim": 4, "c": 1, "metric": "l2", "eigenvalues": [1, -1]}"#)
                .contains("dim must be")
        );
        assert!(
            problem(r#"{"dim": 2, "c": 0, "metric": "l2", "eigenvalues": [1, -1]}"#)
                .contains("c must be")
        );
        assert!(
            problem(r#"{"dim": 2, "c": 1, "metric": "l3", "eigenvalues": [1, -1]}"#)
                .contains("unknown variant")
        );
        assert!(
            problem(r#"{"dim": 2, "c": 1, "metric": "l2", "eigenvalues": [1]}"#)
                .contains("at least 2")
        );
    }

    #[test]
    fn formation_json_round_trips() {
        let t = Target::from_json(
            r#"{"dim": 1, "c": 2, "metric": "l1", "formation": [[0], [1.5]], "spacing": 0.5}"#,
        )
        .unwrap();
        let Spec::Formation(f) = &t.spec else {
            unreachable!()
        };
        let again = Target::from_json(&t.formation_json(f, "copy").to_string()).unwrap();
        assert_eq!(again.spec, t.spec);
        assert_eq!(again.constraints, t.constraints);
        assert_eq!(again.model, t.model);
    }
}
