#!/usr/bin/env python3
"""Write an eigenvalue target built from a random formation, as the scale examples are.

    python3 scripts/random_target.py N SEED > target.json

N robots uniform in a sqrt(N/10) x sqrt(N/10) square (about the paper's density of 10
robots per unit square), c = 1, l2. The target lists the eigenvalues of that
formation's adjacency matrix (so it is realizable), not the formation. NumPy only.
"""

import json
import sys

import numpy as np


def main() -> int:
    if len(sys.argv) != 3:
        print("usage: random_target.py N SEED", file=sys.stderr)
        return 2
    n, seed = int(sys.argv[1]), int(sys.argv[2])
    if n < 2:
        print("error: N must be at least 2", file=sys.stderr)
        return 2
    side = np.sqrt(n / 10)
    x = np.random.default_rng(seed).uniform(0.0, side, (n, 2))
    distance = np.linalg.norm(x[:, None, :] - x[None, :, :], axis=2)
    a = np.exp(-distance)
    np.fill_diagonal(a, 0.0)
    target = {
        "name": f"{n} random robots uniform in a {side:.4g} square (numpy seed {seed})",
        "dim": 2,
        "c": 1.0,
        "metric": "l2",
        "eigenvalues": [float(v) for v in np.linalg.eigvalsh(a)],
    }
    json.dump(target, sys.stdout, indent=None)
    sys.stdout.write("\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
