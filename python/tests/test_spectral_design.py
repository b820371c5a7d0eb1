"""The Python package against NumPy and against its own promises: spectra, designs that
reproduce their targets, trajectories of the right shapes, errors as ValueError with the
CLI's one-line messages, and calls that release the GIL."""

import json
import pathlib
import threading

import numpy as np
import pytest

import spectral_design as sd

ROOT = pathlib.Path(__file__).resolve().parents[2]
TARGETS = ROOT / "targets"


def network(x, c, metric, matrix):
    """The paper's network in NumPy: a_ij = exp(-c ||x_i - x_j||), a_ii = 0."""
    diff = x[:, None, :] - x[None, :, :]
    if metric == "l2":
        dist = np.sqrt((diff**2).sum(axis=2))
    else:
        dist = np.abs(diff).sum(axis=2)
    a = np.exp(-c * dist)
    np.fill_diagonal(a, 0.0)
    if matrix == "laplacian":
        return np.diag(a.sum(axis=1)) - a
    return a


@pytest.mark.parametrize("seed", range(12))
def test_spectrum_matches_numpy(seed):
    rng = np.random.default_rng(seed)
    n = int(rng.integers(2, 30))
    d = int(rng.integers(1, 4))
    c = float(rng.uniform(0.2, 3.0))
    metric = ["l1", "l2"][seed % 2]
    matrix = ["adjacency", "laplacian"][(seed // 2) % 2]
    x = rng.uniform(-2, 2, size=(n, d))
    values, moments = sd.spectrum(x, c=c, metric=metric, matrix=matrix)
    m = network(x, c, metric, matrix)
    expected = np.linalg.eigvalsh(m)
    assert values.shape == (n,) and moments.shape == (n,)
    assert values.dtype == np.float64
    np.testing.assert_allclose(values, expected, rtol=0, atol=1e-12 * max(1.0, np.abs(expected).max()))
    powers = [np.trace(np.linalg.matrix_power(m, k)) / n for k in range(1, n + 1)]
    np.testing.assert_allclose(moments, powers, rtol=1e-9, atol=1e-12)


def test_spectrum_takes_lists_and_default_arguments():
    hexagon = [[np.cos(a), np.sin(a)] for a in np.arange(6) * np.pi / 3]
    values, moments = sd.spectrum(hexagon)
    np.testing.assert_allclose(values, np.linalg.eigvalsh(network(np.array(hexagon), 1.0, "l2", "adjacency")), atol=1e-13)
    assert abs(moments[0]) < 1e-14  # tr A = 0


def test_check_on_files_and_dicts():
    assert sd.check(str(TARGETS / "hex.json"))["verdict"] == "realizable"
    assert sd.check(TARGETS / "hex.json")["verdict"] == "realizable"  # os.PathLike
    with open(TARGETS / "hex.json") as f:
        as_dict = json.load(f)
    report = sd.check(as_dict)
    assert report["verdict"] == "realizable"
    assert all(isinstance(c["passed"], bool) for c in report["checks"])
    # NumPy arrays and scalars may stand for the lists and numbers.
    x = np.array(as_dict["formation"])
    assert sd.check({"dim": np.int64(2), "c": np.float64(1.0), "metric": "l2", "formation": x})["verdict"] == "realizable"


def test_check_calls_a_broken_spectrum_unrealizable():
    # tr A = 0 fails: the eigenvalues of an adjacency matrix sum to zero.
    report = sd.check({"dim": 2, "c": 1, "metric": "l2", "eigenvalues": [0.5, 1.0, 2.0]})
    assert report["verdict"] == "unrealizable"
    assert not all(c["passed"] for c in report["checks"])


def test_every_shipped_target_checks():
    for path in sorted(TARGETS.glob("*.json")) + sorted((TARGETS / "connectivity").glob("*.json")):
        verdict = sd.check(path)["verdict"]
        assert verdict in {"realizable", "unrealizable", "unknown", "feasible", "infeasible"}, path


@pytest.mark.parametrize("name", ["hex.json", "ring8.json", "hex-laplacian.json", "box8-laplacian.json"])
def test_optimized_formation_reproduces_the_target(name):
    path = TARGETS / name
    with open(path) as f:
        target = json.load(f)
    design = sd.optimize(path, starts=16, seed=1)
    n = len(design["eigenvalues"])
    d = target["dim"]
    x = design["formation"]
    assert isinstance(x, np.ndarray) and x.shape == (n, d)
    # The design's own spectrum, recomputed here, meets the target to 1e-8.
    values, _ = sd.spectrum(x, c=target["c"], metric=target["metric"], matrix=target.get("matrix", "adjacency"))
    wanted = design["target_eigenvalues"]
    assert np.abs(values - wanted).max() <= 1e-8
    assert np.abs(values - design["eigenvalues"]).max() <= 1e-10
    assert design["max_error"] <= 1e-8
    assert design["violation"] == 0.0
    if "spacing" in target:
        gaps = [np.linalg.norm(x[i] - x[j], ord=1 if target["metric"] == "l1" else 2) for i in range(n) for j in range(i)]
        assert min(gaps) >= target["spacing"] * (1 - 1e-9)


def test_optimize_is_reproducible_by_seed():
    a = sd.optimize(TARGETS / "rgg10.json", starts=2, seed=3)
    b = sd.optimize(TARGETS / "rgg10.json", starts=2, seed=3)
    np.testing.assert_array_equal(a["formation"], b["formation"])


def test_flow_returns_the_trajectory():
    start = np.random.default_rng(4).uniform(0, 1, size=(7, 2))
    run = sd.flow(TARGETS / "hex.json", start=start, moments=4, horizon=500.0)
    t, x = run["t"], run["x"]
    assert t.ndim == 1 and x.shape == (t.shape[0], 7, 2)
    assert t[0] == 0.0 and t[-1] == pytest.approx(500.0)
    assert np.all(np.diff(t) > 0)
    np.testing.assert_array_equal(x[0], start)
    np.testing.assert_allclose(x[-1], run["final_formation"], atol=1e-12)
    assert run["ended_by"] == "horizon"
    # The flow descends the moment cost: its final moments are those of x[-1].
    _, m = sd.spectrum(x[-1])
    np.testing.assert_allclose(m[:4], run["final_moments"][:4], atol=1e-12)


def test_flow_eigen_cost_and_seeded_start():
    run = sd.flow(TARGETS / "hex.json", seed=2, cost="eigen", horizon=50.0)
    assert run["cost"] == "eigen"
    assert run["x"].shape[1:] == (7, 2)


def test_flow_max_steps_ends_at_the_step_limit():
    run = sd.flow(TARGETS / "hex.json", seed=1, max_steps=20)
    assert run["ended_by"] == "step_limit"
    assert run["t"][-1] < 2000.0
    # The same flow without the limit reaches the horizon or converges.
    assert sd.flow(TARGETS / "hex.json", seed=1)["ended_by"] in ("horizon", "converged")


def test_flow_with_a_safety_radius_keeps_it_and_the_workspace():
    target = json.loads((TARGETS / "line5-l1.json").read_text())
    run = sd.flow(TARGETS / "line5-l1.json", seed=1, safety_radius=0.5)
    assert run["safety"]["filter"]["radius"] == 0.5
    assert run["safety"]["filter"]["workspace"]["max"] == target["workspace"]["max"]
    x = run["x"]
    n = x.shape[1]
    closest = min(np.linalg.norm(x[:, i] - x[:, j], axis=1).min() for i in range(n) for j in range(i))
    assert closest >= 0.5, closest
    lo, hi = np.array(target["workspace"]["min"]), np.array(target["workspace"]["max"])
    assert np.all(x >= lo - 1e-8) and np.all(x <= hi + 1e-8)
    # Without the filter the same flow leaves the workspace (tests/reliability.rs).
    free = sd.flow(TARGETS / "line5-l1.json", seed=1)
    assert free["safety"] is None
    assert free["max_workspace_violation"] > 1e-3


def test_pipeline_max_steps_bounds_both_motions():
    job = sd.pipeline(TARGETS / "hex.json", seed=1, max_steps=20)
    assert job["flow"]["ended_by"] == "step_limit"


def test_spectrum_stops_before_moments_beyond_the_double_range():
    # A 300-robot Laplacian at the paper's density: its spectral radius is far above 1,
    # and m_k overflows long before k = 300.
    x = np.random.default_rng(1).uniform(0, np.sqrt(30), size=(300, 2))
    values, moments = sd.spectrum(x, matrix="laplacian")
    assert values.shape == (300,)
    assert 2 < moments.shape[0] < 300
    assert np.all(np.isfinite(moments))
    k = moments.shape[0]
    with np.errstate(over="ignore"):
        beyond = np.mean(values ** (k + 1))
    assert not np.isfinite(beyond)
    np.testing.assert_allclose(moments[:3], [np.mean(values**j) for j in (1, 2, 3)], rtol=1e-12)


def test_pipeline_returns_both_motions():
    job = sd.pipeline(TARGETS / "hex.json", seed=1)
    assert job["check"]["verdict"] == "realizable"
    for motion in ("flow", "direct"):
        t, x = job[motion]["t"], job[motion]["x"]
        assert x.shape == (t.shape[0], 7, 2)
        np.testing.assert_allclose(x[0], job["start"], atol=1e-12)
    assert job["design"]["max_error"] <= 1e-8


def test_pipeline_on_a_connectivity_objective():
    job = sd.pipeline(TARGETS / "connectivity" / "seven.json", seed=1)
    assert job["design"]["algebraic_connectivity"] > 1.5
    assert job["direct"]["x"].shape[1:] == (7, 2)


def test_3d_targets_give_3d_arrays():
    design = sd.optimize(TARGETS / "cube-l1.json", starts=4)
    assert design["formation"].shape == (8, 3)


@pytest.mark.parametrize(
    "call, needle",
    [
        (lambda: sd.check("no/such/target.json"), "no/such/target.json: cannot read file"),
        (lambda: sd.check({"dim": 2, "c": 1, "metric": "l3", "formation": [[0, 0], [1, 0]]}), "target: unknown variant `l3`"),
        (lambda: sd.check({"dim": 2, "c": 1, "metric": "l2", "formation": [[0, 0], [1, float("nan")]]}), "target: the dict is not valid JSON"),
        (lambda: sd.check({"dim": 2, "metric": "l2", "formation": [[0, 0], [1, 0]]}), "missing field `c`"),
        (lambda: sd.check(3), "expected a path or a dict"),
        (lambda: sd.flow(TARGETS / "hex.json", horizon=-1.0), "hex.json: the horizon must be a finite number > 0"),
        (lambda: sd.flow(TARGETS / "hex.json", cost="nope"), "cost must be"),
        (lambda: sd.flow(TARGETS / "hex.json", start=np.zeros((3, 2))), "start: start formation has 3 robots"),
        (lambda: sd.flow(TARGETS / "hex.json", start=np.zeros(3)), "start: expected an (n, d) array"),
        (lambda: sd.flow(TARGETS / "connectivity" / "seven.json"), "asks for an `objective`"),
        (lambda: sd.optimize(TARGETS / "hex.json", starts=0), "starts must be an integer from 1 up"),
        (lambda: sd.flow(TARGETS / "hex.json", max_steps=0), "max_steps must be an integer from 1 up"),
        (lambda: sd.flow(TARGETS / "hex.json", safety_radius=-1.0), "hex.json: the safety radius must be a finite number > 0"),
        (lambda: sd.pipeline(TARGETS / "hex.json", max_steps=1.5), "max_steps must be an integer"),
        (lambda: sd.optimize(TARGETS / "hex.json", seed=-1), "seed must be an integer from 0 up"),
        (lambda: sd.spectrum(np.zeros((3, 2)), metric="l7"), "metric must be"),
        (lambda: sd.spectrum(np.zeros((3, 2)), c=float("nan")), "model:"),
        (lambda: sd.spectrum(np.zeros((1, 2))), "formation:"),
        (lambda: sd.spectrum(np.zeros((3, 4))), "formation:"),
    ],
)
def test_bad_input_raises_value_error_on_one_line(call, needle):
    with pytest.raises(ValueError) as info:
        call()
    message = str(info.value)
    assert needle in message, message
    assert "\n" not in message


def test_messages_are_the_clis(tmp_path):
    """A file the CLI refuses gives the same one-line message here."""
    import subprocess

    binary = ROOT / "target" / "release" / "spectral-design"
    if not binary.exists():
        pytest.skip("the CLI is not built (cargo build --release)")
    bad = tmp_path / "bad.json"
    bad.write_text('{"dim": 7, "c": 1, "metric": "l2", "formation": [[0, 0], [1, 0]]}')
    cli = subprocess.run([str(binary), "check", str(bad)], capture_output=True, text=True)
    assert cli.returncode == 2
    with pytest.raises(ValueError) as info:
        sd.check(bad)
    assert cli.stderr.strip() == "error: " + str(info.value)


def test_long_calls_release_the_gil():
    done = threading.Event()
    result = {}

    def work():
        result["job"] = sd.pipeline(TARGETS / "rgg10.json", seed=1)
        done.set()

    worker = threading.Thread(target=work)
    worker.start()
    ticks = 0
    while not done.is_set():
        ticks += 1
    worker.join()
    # With the GIL held through the call, this loop could not run while the pipeline did
    # (a fraction of a second: hundreds of thousands of iterations when it is released).
    assert ticks > 10_000, ticks
    assert result["job"]["flow"]["x"].shape[1:] == (10, 2)
