"""``servoid sim dataset`` — write a seeded closed-loop dataset and its true plant.

Columns ``t, r, u, y`` (SISO) or ``t, r1.., u1.., y1..`` (MIMO); ``--truth`` writes the plant in
the ``servoid.model/1`` schema.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from servoid.edge.cli import CommandParser, parse_command, usage_failure
from servoid.edge.files import write_csv

from servoid.sim.plants.closed_loop import simulate_closed_loop
from servoid.sim.plants.registry import PLANTS, plant


def dataset_columns(signals) -> dict[str, np.ndarray]:
    """``{"t": …, "r": …}`` or numbered names per channel for MIMO."""
    cols = {"t": np.arange(signals.n_samples) * signals.ts}
    for role in ("r", "u", "y"):
        arr = getattr(signals, role)
        if arr.shape[1] == 1:
            cols[role] = arr[:, 0]
        else:
            cols.update({f"{role}{k + 1}": arr[:, k] for k in range(arr.shape[1])})
    return cols


PROG = "servoid sim dataset"


def main(argv: list[str] | None = None) -> int:
    p = CommandParser(prog=PROG, description=__doc__.splitlines()[0])
    p.add_argument("--plant", required=True, choices=sorted(PLANTS), help="plant name")
    p.add_argument("--samples", required=True, type=int, help="number of samples")
    p.add_argument("--seed", type=int, default=0, help="random seed [0]")
    p.add_argument("--out", required=True, type=Path, help="output .csv (or .npz)")
    p.add_argument("--truth", type=Path, default=None, help="write the true model JSON here")
    p.add_argument("--excite", choices=("r1", "r2", "both"), default=None,
                   help="where the excitation enters (default: the plant's own choice)")
    a = parse_command(p, argv)
    if isinstance(a, int):
        return a
    if a.samples < 1:
        return usage_failure(PROG, f"--samples must be >= 1, got {a.samples}")
    spec = plant(a.plant)
    data = simulate_closed_loop(spec, a.samples, np.random.default_rng(a.seed), excite=a.excite)
    cols = dataset_columns(data.signals)
    try:
        if a.out.suffix.lower() == ".npz":
            np.savez(a.out, **cols)
        else:
            write_csv(a.out, cols)
        if a.truth is not None:
            a.truth.write_text(spec.truth.to_json() + "\n")
    except OSError as exc:
        return usage_failure(PROG, f"cannot write: {exc}")
    print(f"wrote {a.samples} samples of plant {spec.name!r} (ts {spec.ts:g} s, seed {a.seed}) to {a.out}"
          + (f"; truth to {a.truth}" if a.truth else ""))
    return 0
