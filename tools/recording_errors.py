"""Per window of a service recording that holds a truth (``servoid demo``, simulations, ``--truth``): the
status the service published and how far the Bode curves it drew lie from the true ones.

    python tools/recording_errors.py servoid-demo.rrd

The error is ``‖Ĝ − G‖₂ / ‖G‖₂`` over the recorded frequencies (the Bode plot's log grid, its curves as
drawn: float32, clipped to the plot's depth), read back with rerun's own reader — the figure a reviewer
sees, not :func:`servoid.core.lti.frequency_response_error` (a linear grid up to Nyquist). A window's last
row is taken (a later judgement republishes it); a window whose grid differs from the truth's is ``-``.
"""

from __future__ import annotations

import argparse
import os
import sys
import warnings
from dataclasses import dataclass
from pathlib import Path

os.environ.setdefault("CI", "1")
os.environ.setdefault("TELEMETRY_ENABLED", "false")

import numpy as np  # noqa: E402
import pyarrow as pa  # noqa: E402
from rerun.chunk import RrdReader  # noqa: E402

from servoid.edge.recording import PHASE_SCALE  # noqa: E402

MAGNITUDE, PHASE = "/model/bode/magnitude_db", "/model/bode/phase_deg"


@dataclass(frozen=True, slots=True)
class WindowError:
    stream: str  # "/vehicle/actuator" (and "/y1_u2" for a pair of a MIMO model)
    end_s: float  # the window's end on the vehicle clock
    status: str  # the status text the service published last for it
    bode_error: float | None  # None: no curve of its own, or another grid than the truth's


def _rows(chunks, column: str) -> dict[float | None, object]:
    """The last row (by log time) of ``column`` at each vehicle time (``None``: static)."""
    tabs = [pa.Table.from_batches([c.to_record_batch()]) for c in chunks]
    tab = pa.concat_tables(tabs, promote_options="default")
    times = (tab["vehicle_time"].cast(pa.int64()).to_numpy() / 1e9 if "vehicle_time" in tab.column_names
             else [None] * len(tab))
    order = (np.argsort(tab["log_time"].cast(pa.int64()).to_numpy(), kind="stable") if "log_time" in tab.column_names
             else range(len(tab)))
    values = tab[column].to_pylist()
    out: dict = {}
    for i in order:
        if values[i]:
            out[None if times[i] is None else round(float(times[i]), 6)] = values[i]
    return out


def _response(magnitude_strip, phase_strip) -> np.ndarray:
    mag, phase = np.asarray(magnitude_strip, float), np.asarray(phase_strip, float)
    return 10 ** (-mag[:, 1] / 20) * np.exp(-1j * np.deg2rad(phase[:, 1] / PHASE_SCALE))


def _same_grid(strip, truth_x: np.ndarray) -> bool:
    x = np.asarray(strip, float)[:, 0]
    return x.shape == truth_x.shape and bool(np.allclose(x, truth_x, rtol=0, atol=1e-4))


def window_errors(path: str | Path) -> list[WindowError]:
    """Every window of every stream with a recorded truth, in time order."""
    chunks: dict[str, list] = {}
    with warnings.catch_warnings():  # the service's recordings have no footer, on purpose
        warnings.filterwarnings("ignore", message="RRD file has no footer")
        for chunk in RrdReader(str(path)).stream().to_chunks():
            chunks.setdefault(chunk.entity_path, []).append(chunk)
    out = []
    for truth_path in sorted(p for p in chunks if p.endswith("/truth") and MAGNITUDE in p):
        magnitude = truth_path[:-len("/truth")]
        stream_root, pair = magnitude.split(MAGNITUDE)
        phase = f"{stream_root}{PHASE}{pair}"
        truth_strip = next(iter(_rows(chunks[truth_path], "LineStrips2D:strips").values()))[0]
        truth = _response(truth_strip, next(iter(_rows(chunks[f"{phase}/truth"], "LineStrips2D:strips").values()))[0])
        truth_x = np.asarray(truth_strip, float)[:, 0]
        mags, phases = (_rows(chunks[p], "LineStrips2D:strips") if p in chunks else {} for p in (magnitude, phase))
        statuses = _rows(chunks[f"{stream_root}/model/status"], "TextLog:text")
        for end in sorted(t for t in set(statuses) | set(mags) if t is not None):
            error = None
            if end in mags and end in phases and _same_grid(mags[end][0], truth_x):
                g = _response(mags[end][0], phases[end][0])
                error = float(np.linalg.norm(g - truth) / np.linalg.norm(truth))
            text = statuses.get(end)
            out.append(WindowError(stream_root + pair, end, "" if text is None else str(text[0]), error))
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("recording", type=Path, help="a .rrd written by servoid serve or servoid demo")
    args = p.parse_args(argv)
    try:
        rows = window_errors(args.recording)
    except (OSError, ValueError, KeyError, RuntimeError) as exc:  # rerun says RuntimeError for a bad file
        print(f"recording_errors: {args.recording}: cannot read it ({type(exc).__name__}: {exc})", file=sys.stderr)
        return 1
    if not rows:
        print(f"recording_errors: {args.recording}: no stream with a truth", file=sys.stderr)
        return 1
    print("stream | window end s | Bode error vs truth | status")
    for r in rows:
        error = "-" if r.bode_error is None else f"{r.bode_error:.3f}"
        print(f"{r.stream} | {r.end_s:g} | {error} | {r.status.splitlines()[0][:110] if r.status else ''}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
