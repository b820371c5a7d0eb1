"""The paper's hexagon with the Python package: check, design, and both motions (the
gradient flow and design-then-go), plotted with matplotlib if it is installed.

    pip install ./python            # once, from the repository root
    python examples/python/hex.py   # writes hex.png next to where it runs

The script prints the verdict, the design's error and how each motion ended; with
matplotlib it also draws both paths and the spectral error over (log) time.
"""

import pathlib
import sys

import numpy as np

import spectral_design as sd

ROOT = pathlib.Path(__file__).resolve().parents[2]
target = ROOT / "targets" / "hex.json"

job = sd.pipeline(target, seed=1)
print("verdict:", job["check"]["verdict"])
print("design: max eigenvalue error %.1e" % job["design"]["max_error"])
for motion in ("flow", "direct"):
    m = job[motion]
    print(f"{motion}: {m['ended_by']} at t = {m['t_final']:.3f}, "
          f"max eigenvalue error {m['max_eigenvalue_error']:.2e}, "
          f"{m['t'].size} samples")

try:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
except ImportError:
    print("matplotlib is not installed: no plot (pip install matplotlib)", file=sys.stderr)
    sys.exit(0)

wanted = job["design"]["target_eigenvalues"]
fig, (ax, err) = plt.subplots(1, 2, figsize=(10, 4.5))
for motion, colour in (("flow", "tab:blue"), ("direct", "tab:orange")):
    x = job[motion]["x"]  # (T, n, d)
    for i in range(x.shape[1]):
        ax.plot(x[:, i, 0], x[:, i, 1], color=colour, lw=1,
                label={"flow": "gradient flow", "direct": "design then go"}[motion] if i == 0 else None)
    ax.plot(x[-1, :, 0], x[-1, :, 1], "o", color=colour, ms=6)
    # The spectral error along the motion, from the trajectory itself.
    t = job[motion]["t"]
    e = [np.abs(sd.spectrum(xs, c=1.0)[0] - wanted).max() for xs in x]
    err.semilogx(np.maximum(t, t[t > 0].min()), e, color=colour, label=motion)
start = job["start"]
ax.plot(start[:, 0], start[:, 1], "s", color="black", ms=5, label="start")
ax.set_aspect("equal")
ax.margins(0.08)
ax.set_title("paths")
ax.legend(loc="best", fontsize=8)
err.set_xlabel("t (log)")
err.set_ylabel("max |λ − λ*|")
err.set_title("spectral error")
err.legend(fontsize=8)
fig.tight_layout()
fig.savefig("hex.png", dpi=120)
print("wrote hex.png")
