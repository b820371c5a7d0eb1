//! `spectral_design._native`: the Python bindings of spectral-design.
//!
//! Each function is a command of the CLI (`check`, `optimize`, `flow`, the bare command as
//! `pipeline`) plus `spectrum`, and returns what the command prints with `--json`, as a
//! dict, with every numeric vector and matrix in it as a NumPy array and the trajectories
//! added as arrays. Bad input raises `ValueError` with the CLI's one-line message. The
//! work runs without the GIL. The Python package (`python/spectral_design`) re-exports
//! these functions and carries the docstrings' stubs.

use std::path::PathBuf;

use numpy::{PyArray1, PyArrayMethods, PyReadonlyArray2, PyUntypedArrayMethods};
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyList};
use serde_json::Value;

use spectral_design::control::flow::CostKind;
use spectral_design::design::connectivity::{
    ConnectivityError, ConnectivitySettings, maximize_connectivity,
};
use spectral_design::design::{DesignError, check_spectrum};
use spectral_design::model::error::one_line;
use spectral_design::model::spectrum::{eigenvalues, finite_moments};
use spectral_design::model::target::Job;
use spectral_design::pipeline::{self as stages, PipelineError, random_safe_start};
use spectral_design::{
    Controller, DesignSettings, Designer, FlowSettings, Formation, Metric, NetworkMatrix,
    NetworkModel, PipelineSettings, SafetyFilter, Target, TargetSpectrum,
};

/// The design starts of a spectrum target, as in the CLI.
const DEFAULT_STARTS: usize = 16;

/// A target as the user gave it: a path, or a dict in the target schema.
struct Given {
    job: Job,
    /// What the messages name: the path, or `target` for a dict.
    label: String,
}

impl Given {
    /// A bad-input error about this target, in the CLI's words.
    fn bad(&self, e: &dyn std::error::Error) -> PyErr {
        PyValueError::new_err(format!("{}: {}", self.label, one_line(e)))
    }

    fn spectrum_target(&self, command: &str) -> PyResult<&Target> {
        match &self.job {
            Job::Spectrum(t) => Ok(t),
            Job::Objective(_) => Err(PyValueError::new_err(format!(
                "{}: this target asks for an `objective`, not a spectrum: {command} needs a \
                 spectrum; `optimize` designs the objective and `pipeline` drives the robots \
                 there",
                self.label
            ))),
        }
    }
}

/// Read a target: a `str` or `os.PathLike` is a file, a dict is the target itself.
fn given(py: Python<'_>, target: &Bound<'_, PyAny>) -> PyResult<Given> {
    if target.is_instance_of::<PyDict>() {
        let json = py.import("json")?;
        // JSON has no NaN or infinity: refused here, where the dict can be named, rather
        // than as a parse error at a column of a text the user never wrote.
        let kwargs = PyDict::new(py);
        kwargs.set_item("allow_nan", false)?;
        let text: String = json
            .call_method("dumps", (target,), Some(&kwargs))
            .map_err(|e| {
                PyValueError::new_err(format!(
                    "target: the dict is not valid JSON ({}): targets take finite numbers, \
                     strings, lists and dicts",
                    e.value(py)
                ))
            })?
            .extract()?;
        let job = Job::from_json(&text)
            .map_err(|e| PyValueError::new_err(format!("target: {}", one_line(&e))))?;
        return Ok(Given {
            job,
            label: "target".into(),
        });
    }
    let os = py.import("os")?;
    let path: PathBuf = os
        .call_method1("fspath", (target,))
        .map_err(|_| {
            PyValueError::new_err(format!(
                "target: expected a path or a dict in the target schema, got {}",
                target
                    .get_type()
                    .name()
                    .map_or("?".into(), |n| n.to_string())
            ))
        })?
        .extract()?;
    let job = Job::load(&path).map_err(|e| PyValueError::new_err(one_line(&e)))?;
    Ok(Given {
        job,
        label: path.display().to_string(),
    })
}

/// A JSON value as a Python object, numeric vectors and matrices as NumPy arrays.
fn to_py<'py>(py: Python<'py>, v: &Value) -> PyResult<Bound<'py, PyAny>> {
    Ok(match v {
        Value::Null => py.None().into_bound(py),
        Value::Bool(b) => b.into_pyobject(py)?.to_owned().into_any(),
        Value::Number(n) => match (n.as_i64(), n.as_u64()) {
            (Some(i), _) => i.into_pyobject(py)?.into_any(),
            (None, Some(u)) => u.into_pyobject(py)?.into_any(),
            _ => n.as_f64().unwrap_or(f64::NAN).into_pyobject(py)?.into_any(),
        },
        Value::String(s) => s.into_pyobject(py)?.into_any(),
        Value::Array(items) => {
            if let Some(vector) = numeric(items) {
                return Ok(PyArray1::from_vec(py, vector).into_any());
            }
            if let Some(rows) = matrix(items) {
                let (r, c) = (rows.len(), rows[0].len());
                let flat: Vec<f64> = rows.into_iter().flatten().collect();
                return Ok(PyArray1::from_vec(py, flat).reshape([r, c])?.into_any());
            }
            let list = PyList::empty(py);
            for item in items {
                list.append(to_py(py, item)?)?;
            }
            list.into_any()
        }
        Value::Object(map) => {
            let dict = PyDict::new(py);
            for (k, item) in map {
                dict.set_item(k, to_py(py, item)?)?;
            }
            dict.into_any()
        }
    })
}

/// A non-empty array of numbers (JSON `null` is how serde writes a NaN).
fn numeric(items: &[Value]) -> Option<Vec<f64>> {
    if items.is_empty() || !items.iter().any(Value::is_number) {
        return None;
    }
    items
        .iter()
        .map(|x| match x {
            Value::Number(n) => n.as_f64(),
            Value::Null => Some(f64::NAN),
            _ => None,
        })
        .collect()
}

/// A non-empty array of numeric rows of one length.
fn matrix(items: &[Value]) -> Option<Vec<Vec<f64>>> {
    let rows: Vec<Vec<f64>> = items
        .iter()
        .map(|r| r.as_array().and_then(|r| numeric(r)))
        .collect::<Option<_>>()?;
    (!rows.is_empty() && rows.iter().all(|r| r.len() == rows[0].len())).then_some(rows)
}

/// A report as a dict.
fn report<'py>(py: Python<'py>, r: &impl serde::Serialize) -> PyResult<Bound<'py, PyDict>> {
    let v = serde_json::to_value(r)
        .map_err(|e| PyValueError::new_err(format!("cannot serialize the report: {e}")))?;
    Ok(to_py(py, &v)?.cast_into::<PyDict>()?)
}

/// A trajectory into `dict` as `t` (T,) and `x` (T, n, d).
fn set_trajectory(
    py: Python<'_>,
    dict: &Bound<'_, PyDict>,
    times: &[f64],
    states: &[Vec<f64>],
    dim: usize,
) -> PyResult<()> {
    let nd = states.first().map_or(0, Vec::len);
    let flat: Vec<f64> = states.iter().flatten().copied().collect();
    let x = PyArray1::from_vec(py, flat).reshape([states.len(), nd / dim.max(1), dim])?;
    dict.set_item("t", PyArray1::from_vec(py, times.to_vec()))?;
    dict.set_item("x", x)
}

/// A motion's trajectory into the report's sub-dict `key`, when the report has one.
fn attach(
    py: Python<'_>,
    out: &Bound<'_, PyDict>,
    key: &str,
    times: &[f64],
    states: &[Vec<f64>],
    dim: usize,
) -> PyResult<()> {
    match out.get_item(key)? {
        Some(d) => set_trajectory(py, &d.cast_into::<PyDict>()?, times, states, dim),
        None => Ok(()),
    }
}

/// An (n, d) array of positions as a formation.
fn formation(x: &PyReadonlyArray2<'_, f64>, what: &str) -> PyResult<Formation> {
    let shape = x.shape();
    let coords: Vec<f64> = x.as_array().iter().copied().collect();
    Formation::new(shape[1], coords).map_err(|e| PyValueError::new_err(format!("{what}: {e}")))
}

fn metric(name: &str) -> PyResult<Metric> {
    match name {
        "l2" => Ok(Metric::L2),
        "l1" => Ok(Metric::L1),
        _ => Err(PyValueError::new_err(format!(
            "metric must be \"l1\" or \"l2\", got {name:?}"
        ))),
    }
}

/// The eigenvalues (ascending) and moments `m_1..m_n` of a formation's network, the moments
/// up to the first beyond the double range (as the CLI's reports list them).
#[pyfunction]
#[pyo3(signature = (formation, c = 1.0, metric = "l2", matrix = "adjacency"))]
fn spectrum<'py>(
    py: Python<'py>,
    formation: PyReadonlyArray2<'py, f64>,
    c: f64,
    metric: &str,
    matrix: &str,
) -> PyResult<(Bound<'py, PyAny>, Bound<'py, PyAny>)> {
    let f = self::formation(&formation, "formation")?;
    let matrix = match matrix {
        "adjacency" => NetworkMatrix::Adjacency,
        "laplacian" => NetworkMatrix::Laplacian,
        _ => {
            return Err(PyValueError::new_err(format!(
                "matrix must be \"adjacency\" or \"laplacian\", got {matrix:?}"
            )));
        }
    };
    let model = NetworkModel::new(f.dim(), c, self::metric(metric)?)
        .map_err(|e| PyValueError::new_err(format!("model: {e}")))?
        .with_matrix(matrix);
    let (values, m) = py.detach(|| {
        let values = eigenvalues(&model.spectral_matrix(f.coords()));
        let m = finite_moments(&values, values.len());
        (values, m)
    });
    Ok((
        PyArray1::from_vec(py, values).into_any(),
        PyArray1::from_vec(py, m).into_any(),
    ))
}

/// The realizability check (`spectral-design check --json`).
#[pyfunction]
fn check<'py>(py: Python<'py>, target: &Bound<'py, PyAny>) -> PyResult<Bound<'py, PyDict>> {
    let g = given(py, target)?;
    match &g.job {
        Job::Spectrum(t) => {
            let r = py.detach(|| spectral_design::check(t));
            report(py, &r)
        }
        Job::Objective(t) => report(py, &stages::check_objective(t)),
    }
}

/// The offline design (`spectral-design optimize --json`).
#[pyfunction]
#[pyo3(signature = (target, starts = None, seed = 1))]
fn optimize<'py>(
    py: Python<'py>,
    target: &Bound<'py, PyAny>,
    starts: Option<usize>,
    seed: u64,
) -> PyResult<Bound<'py, PyDict>> {
    let g = given(py, target)?;
    let t = match &g.job {
        Job::Spectrum(t) => t,
        Job::Objective(t) => {
            let mut settings = ConnectivitySettings::default().with_seed(seed);
            if let Some(k) = starts {
                settings = settings.with_random_starts(k).map_err(|e| g.bad(&e))?;
            }
            return match py
                .detach(|| maximize_connectivity(&t.model, t.n, &t.constraints, &settings))
            {
                Ok(r) => report(py, &r),
                Err(e @ ConnectivityError::Infeasible { .. }) => report(
                    py,
                    &serde_json::json!({
                        "verdict": "infeasible",
                        "infeasible_because": [e.to_string()],
                        "checks": stages::check_objective(t).checks,
                    }),
                ),
                Err(e) => Err(g.bad(&e)),
            };
        }
    };
    let spectrum = TargetSpectrum::resolve(t);
    let settings = DesignSettings::default()
        .with_starts(starts.unwrap_or(DEFAULT_STARTS))
        .map_err(|e| g.bad(&e))?
        .with_seed(seed);
    let check = check_spectrum(t, &spectrum);
    match Designer::new(t, &spectrum, settings) {
        Ok(designer) => {
            let r = py.detach(|| designer.run(&check));
            report(py, &r)
        }
        Err(e @ DesignError::Infeasible { .. }) => report(
            py,
            &serde_json::json!({
                "verdict": check.verdict,
                "unrealizable_because": [e.to_string()],
                "check": check,
            }),
        ),
        Err(e) => Err(g.bad(&e)),
    }
}

/// The paper's gradient flow (`spectral-design flow --json`), with the trajectory.
#[pyfunction]
#[pyo3(signature = (
    target, start = None, seed = 1, moments = None, cost = "moments", horizon = 2000.0,
    max_steps = None, safety_radius = None
))]
#[allow(clippy::too_many_arguments)] // a Python signature of keyword arguments
fn flow<'py>(
    py: Python<'py>,
    target: &Bound<'py, PyAny>,
    start: Option<PyReadonlyArray2<'py, f64>>,
    seed: u64,
    moments: Option<usize>,
    cost: &str,
    horizon: f64,
    max_steps: Option<usize>,
    safety_radius: Option<f64>,
) -> PyResult<Bound<'py, PyDict>> {
    let g = given(py, target)?;
    let t = g.spectrum_target("flow")?;
    let cost = match cost {
        "moments" => CostKind::Moments,
        "weighted" => CostKind::Weighted,
        "eigen" => CostKind::Eigen,
        _ => {
            return Err(PyValueError::new_err(format!(
                "cost must be \"moments\", \"weighted\" or \"eigen\", got {cost:?}"
            )));
        }
    };
    let spectrum = TargetSpectrum::resolve(t);
    let mut settings = FlowSettings::default()
        .with_cost(cost)
        .with_horizon(horizon)
        .map_err(|e| g.bad(&e))?;
    if let Some(s) = moments {
        settings = settings.with_moments(s).map_err(|e| g.bad(&e))?;
    }
    if let Some(k) = max_steps {
        settings = settings.with_max_steps(k).map_err(|e| g.bad(&e))?;
    }
    let mut controller = Controller::new(t, &spectrum, settings).map_err(|e| g.bad(&e))?;
    if let Some(r) = safety_radius {
        // As `flow --safety-radius`: the filter keeps the target's workspace too.
        let filter = SafetyFilter::new(r, t.model.dim)
            .and_then(|f| f.within(t.constraints.workspace.as_ref()));
        controller = controller
            .with_safety(filter.map_err(|e| g.bad(&e))?)
            .map_err(|e| g.bad(&e))?;
    }
    let start = match &start {
        Some(x) => {
            let f = formation(x, "start")?;
            controller
                .check_start(&f)
                .map_err(|e| PyValueError::new_err(format!("start: {}", one_line(&e))))?;
            f
        }
        // As the CLI's: in the workspace, on the length scale 1/c, keeping the radius.
        None => random_safe_start(
            &t.model,
            t.n,
            seed,
            safety_radius,
            t.constraints.workspace.as_ref(),
        )
        .map_err(|e| g.bad(&e))?,
    };
    let flow = py
        .detach(|| controller.flow(&start))
        .map_err(|e| g.bad(&e))?;
    let out = report(py, &flow.report)?;
    set_trajectory(py, &out, &flow.times, &flow.states, t.model.dim)?;
    Ok(out)
}

/// The whole job (the bare `spectral-design TARGET --json`): check, design, and both
/// motions, each with its trajectory as `t` and `x` under `flow` and `direct`.
#[pyfunction]
#[pyo3(signature = (target, seed = 1, max_steps = None))]
fn pipeline<'py>(
    py: Python<'py>,
    target: &Bound<'py, PyAny>,
    seed: u64,
    max_steps: Option<usize>,
) -> PyResult<Bound<'py, PyDict>> {
    let g = given(py, target)?;
    match &g.job {
        Job::Spectrum(t) => {
            let mut settings = PipelineSettings::for_constraints(&t.model, &t.constraints)
                .with_starts(DEFAULT_STARTS)
                .map_err(|e| g.bad(&e))?
                .with_seed(seed);
            if let Some(k) = max_steps {
                settings = settings.with_max_steps(k).map_err(|e| g.bad(&e))?;
            }
            let run = py
                .detach(|| stages::run(t, None, &settings))
                .map_err(|e: PipelineError| g.bad(&e))?;
            let out = report(py, &run.report)?;
            let dim = t.model.dim;
            if let Some(f) = &run.flow {
                attach(py, &out, "flow", &f.times, &f.states, dim)?;
            }
            if let Some(m) = &run.direct {
                attach(py, &out, "direct", &m.times, &m.states, dim)?;
            }
            Ok(out)
        }
        Job::Objective(t) => {
            let mut settings =
                PipelineSettings::for_constraints(&t.model, &t.constraints).with_seed(seed);
            if let Some(k) = max_steps {
                settings = settings.with_max_steps(k).map_err(|e| g.bad(&e))?;
            }
            let design = ConnectivitySettings::default().with_seed(seed);
            let run = py
                .detach(|| stages::run_objective(t, None, &settings, &design))
                .map_err(|e| g.bad(&e))?;
            let out = report(py, &run.report)?;
            let d = t.model.dim;
            attach(py, &out, "direct", &run.direct.times, &run.direct.states, d)?;
            Ok(out)
        }
    }
}

/// The module.
#[pymodule]
fn _native(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(spectrum, m)?)?;
    m.add_function(wrap_pyfunction!(check, m)?)?;
    m.add_function(wrap_pyfunction!(optimize, m)?)?;
    m.add_function(wrap_pyfunction!(flow, m)?)?;
    m.add_function(wrap_pyfunction!(pipeline, m)?)?;
    Ok(())
}
