"""``servoid demo`` — the whole product on loopback, in one command.

Starts, as separate processes the way a user would run them: the identification service
(``servoid serve``, embedded zenoh hub on 127.0.0.1), a plant emulator (``servoid sim mavlink`` — a
PX4-like quadrotor roll-rate loop — or ``servoid sim canbus`` + ``servoid sim canservo``, a DroneCAN
servo) and its driver (``servoid drive mavlink`` / ``servoid drive can``). The service is given a
``--config`` naming each emulated actuator's physical template (the quadrotor's roll-rate axis is an
integrator behind a motor lag, ``integrator-lag``; the DroneCAN servo ``second-order``). When the
flight is over and the service has identified every batch the driver sent (its stream status counts
them against the driver's last link status), it asks the service for its models (zenoh ``get``),
prints identified vs true poles, the frequency-response error, bandwidth and phase delay and the
template's parameters beside the true ones per actuator, and leaves the rerun recording to open.

``--offline`` skips the processes: simulate the servo benchmark, identify it with the correlation
method and with open-loop PO-MOESP, and show the closed-loop bias the method removes.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from servoid.core.wire import MODEL_KEYS
from servoid.core import Model, frequency_response_error, identify
from servoid.core.errors import DataShapeError
from servoid.core.model import Estimate
from servoid.core.physical import fit_physical
from servoid.core.trust import band_coverage
from servoid.core.lti import pole_spreads
from servoid.edge.cli import CommandParser, parse_command, usage_failure

PROG = "servoid demo"
SERVICE_START_TIMEOUT_S = 30.0
#: More seconds to wait when the service says it is compiling its fit kernels (docs/dependencies.md, numba).
COMPILE_TIMEOUT_S = 120.0
#: What the service says then (service/app.py).
COMPILING = "compiling the fit kernels"
#: The longest the service may take to identify what the driver sent after the flight [s]: every model
#: fits its template (≈ 2 s for the roll axis's 20 s windows on 2 cores) while the emulator flies 20x
#: faster than real time.
CATCH_UP_TIMEOUT_S = 300.0
#: Each emulated actuator's physical template (what the plant is: docs/contracts.md, mapping files).
TEMPLATES = {("uav1", "roll"): "integrator-lag", ("bench", "servo3"): "second-order"}
#: Re-identify every 5 s of vehicle time, not every 1 s: each model's template fit costs ≈ 2 s here.
UPDATE_S = 5.0


@dataclass(frozen=True, slots=True)
class DemoArgs:
    duration: float
    rrd: Path
    source: str
    speed: float
    seed: int
    offline: bool
    keep: Path | None

    @classmethod
    def from_args(cls, argv: list[str] | None) -> "DemoArgs | int":
        """The arguments, or the exit status after a usage error or ``--help``."""
        p = CommandParser(prog=PROG, description=__doc__.splitlines()[0])
        p.add_argument("--duration", type=float, default=60.0, help="simulated flight time [s] [60]")
        p.add_argument("--rrd", type=Path, default=Path("servoid-demo.rrd"), help="rerun recording [servoid-demo.rrd]")
        p.add_argument("--source", choices=("mavlink", "can", "both"), default="mavlink",
                       help="telemetry path: MAVLink over UDP, DroneCAN over a socketcand hub, or both [mavlink]")
        p.add_argument("--speed", type=float, default=20.0, help="MAVLink emulator pace, x real time [20]")
        p.add_argument("--seed", type=int, default=1, help="emulator seed [1]")
        p.add_argument("--offline", action="store_true", help="no processes: simulate and identify in-process")
        p.add_argument("--keep", type=Path, default=None, metavar="DIR",
                       help="keep the run's files (truth, mappings, logs) in DIR")
        a = parse_command(p, argv)
        if isinstance(a, int):
            return a
        if a.duration < 5:
            return usage_failure(PROG, f"--duration must be at least 5 s, got {a.duration}")
        if a.speed <= 0:
            return usage_failure(PROG, f"--speed must be positive, got {a.speed}")
        return cls(a.duration, a.rrd, a.source, a.speed, a.seed, a.offline, a.keep)


def _pole_lines(model: Model) -> list[str]:
    return [f"    {ps.z.real:+.4f}{ps.z.imag:+.4f}j{'' if sd is None else f' ±{2 * max(sd):.4f}'}   {ps.describe()}"
            for ps, sd in pole_spreads(model)]


def _free_port(kind: int) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class _Processes:
    """Child processes of the demo; all stopped (SIGINT, then kill) on exit."""

    def __init__(self, workdir: Path):
        self.workdir = workdir
        self.children: list[tuple[str, subprocess.Popen, Path]] = []

    def start(self, name: str, *args: str) -> subprocess.Popen:
        log = self.workdir / f"{name}.log"
        env = dict(os.environ, CI=os.environ.get("CI", "1"), TELEMETRY_ENABLED="false")
        with log.open("w") as fh:
            proc = subprocess.Popen([sys.executable, "-m", "servoid.cli", *args], stdout=fh, stderr=subprocess.STDOUT,
                                    stdin=subprocess.DEVNULL, env=env)
        self.children.append((name, proc, log))
        return proc

    def stop(self, proc: subprocess.Popen, timeout: float = 20.0) -> int:
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
            try:
                proc.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        return proc.returncode

    def wait(self, proc: subprocess.Popen, timeout: float) -> int | None:
        try:
            return proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            return None

    def tail(self, proc: subprocess.Popen, lines: int = 5) -> str:
        for _, p, log in self.children:
            if p is proc:
                return "\n".join(log.read_text(errors="replace").splitlines()[-lines:])
        return ""

    def close(self) -> None:
        for _, proc, _ in reversed(self.children):
            self.stop(proc)


def _client(endpoint: str):
    from servoid.edge.bus import make_config, open_session

    return open_session(make_config(connect=[endpoint]))


def _wait_for_service(endpoint: str, service: subprocess.Popen, procs: _Processes, say):
    """A session once the service is up; ``say`` relays its notice that it is compiling the fit kernels (the
    first run after an install), and the wait grows by :data:`COMPILE_TIMEOUT_S` for it."""
    deadline = time.monotonic() + SERVICE_START_TIMEOUT_S
    compiling = False
    while time.monotonic() < deadline:
        if service.poll() is not None:
            raise RuntimeError(f"servoid serve exited early:\n{procs.tail(service)}")
        if not compiling and COMPILING in procs.tail(service, 20):
            compiling = True
            deadline += COMPILE_TIMEOUT_S
            say(f"servoid serve is {COMPILING} (once per install, ≈ 20 s)")
        try:
            session = _client(endpoint)
        except Exception:  # the hub is not listening yet
            time.sleep(0.3)
            continue
        replies = list(session.liveliness().get("servoid/@live/service/**", timeout=2.0))
        if any(r.ok is not None for r in replies):
            return session
        session.close()
        time.sleep(0.3)
    raise RuntimeError("servoid serve did not come up")


class _BusStatus:
    """The drivers' link statuses and the service's stream statuses, as they go by (subscribed before the
    flight): how many batches a driver sent, how many the service has taken."""

    def __init__(self, session):
        self.links: dict[str, dict] = {}
        self.streams: dict[tuple[str, str], dict] = {}
        self._lock = threading.Lock()
        self._subscriber = session.declare_subscriber("servoid/**/status", self._take)

    def _take(self, sample) -> None:
        try:
            obj = json.loads(sample.payload.to_bytes().decode())
        except ValueError:
            return
        if not isinstance(obj, dict):
            return
        with self._lock:
            if isinstance(obj.get("actuators"), dict) and "vehicle" in obj:  # servoid.link_status/1
                self.links[str(obj["vehicle"])] = obj
            elif "actuator" in obj and "batches" in obj:  # servoid.status/1
                self.streams[(str(obj.get("vehicle")), str(obj["actuator"]))] = obj

    def behind(self, vehicle: str) -> dict[str, tuple[int, int]]:
        """Per actuator of ``vehicle``: (batches the service took, batches the driver sent), where it lags."""
        with self._lock:
            link = self.links.get(vehicle) or {}
            out = {}
            for actuator, counts in (link.get("actuators") or {}).items():
                sent = int(counts.get("seq", 0))
                status = self.streams.get((vehicle, actuator)) or {}
                taken = int(status.get("batches", 0)) + int(status.get("queue_drops") or 0)
                if taken < sent:
                    out[actuator] = (taken, sent)
            return out

    def close(self) -> None:
        self._subscriber.undeclare()


def _wait_for_models(bus: _BusStatus, vehicles, t0: float) -> None:
    """Until the service has taken every batch the drivers sent (or :data:`CATCH_UP_TIMEOUT_S`)."""
    time.sleep(0.5)  # the driver's last link status, put before it exited, is on its way
    deadline = time.monotonic() + CATCH_UP_TIMEOUT_S
    behind = {v: bus.behind(v) for v in vehicles}
    if any(behind.values()):
        lag = ", ".join(f"{v}/{a} {t} of {n}" for v, acts in behind.items() for a, (t, n) in acts.items())
        _print(t0, f"waiting for the service to identify what was sent (batches taken: {lag})")
    while any(behind.values()) and time.monotonic() < deadline:
        time.sleep(0.5)
        behind = {v: bus.behind(v) for v in vehicles}
    if any(behind.values()):
        _print(t0, f"the service is still behind after {CATCH_UP_TIMEOUT_S:g} s; reporting its latest models")


def _models(session) -> dict[str, tuple[Model, dict]]:
    """Latest model per model key, with its JSON object (window, vehicle, actuator)."""
    out = {}
    for reply in session.get(MODEL_KEYS, timeout=5.0):
        if reply.ok is None:
            continue
        try:
            obj = json.loads(reply.ok.payload.to_bytes().decode())
            out[str(reply.ok.key_expr)] = (Model.from_dict(obj), obj)
        except Exception:  # a malformed reply is reported as missing below
            continue
    return out


def _final_models(session, t0: float) -> dict[str, tuple[Model, dict]]:
    """:func:`_models` once none is waiting for a judgement still under way (``info.judging_block``,
    docs/contracts.md), or after :data:`CATCH_UP_TIMEOUT_S`."""
    deadline = time.monotonic() + CATCH_UP_TIMEOUT_S
    models = _models(session)
    waiting = [k for k, (_, obj) in models.items() if "judging_block" in (obj.get("info") or {})]
    if waiting:
        _print(t0, f"waiting for the judgement of the last window of {', '.join(sorted(waiting))}")
    while waiting and time.monotonic() < deadline:
        time.sleep(0.5)
        models = _models(session)
        waiting = [k for k, (_, obj) in models.items() if "judging_block" in (obj.get("info") or {})]
    return models


def _print(t0: float, text: str) -> None:
    print(f"[{time.monotonic() - t0:5.1f} s] {text}", flush=True)


def _templates(args: DemoArgs) -> dict[tuple[str, str], str]:
    """The templates of the actuators this run emulates."""
    vehicles = {"mavlink": ("uav1",), "can": ("bench",), "both": ("uav1", "bench")}[args.source]
    return {key: t for key, t in TEMPLATES.items() if key[0] in vehicles}


def _service_config(args: DemoArgs, work: Path) -> Path:
    """The service's ``--config``: the update period and each emulated actuator's template."""
    path = work / "serve.toml"
    tables = "".join(f'\n[[actuator]]\nvehicle = "{v}"\nname = "{a}"\ntemplate = "{t}"\n'
                     for (v, a), t in _templates(args).items())
    # The flight runs at --speed x real time: the search budget is per second of host time, so it scales too.
    # Judged inline: a template's fit takes seconds and the flight is replayed faster than any judge process
    # keeps up with, which would judge only the windows it reaches (docs/architecture.md, "Judgements").
    path.write_text(f"[serve]\nupdate_s = {UPDATE_S:g}\nsearches_per_s = {2 * args.speed:g}\njudge = \"inline\"\n"
                    f"{tables}")
    return path


def _truth_files(args: DemoArgs, work: Path) -> list[Path]:
    """The emulated plants' true models, for the service to draw beside what it identifies."""
    from servoid.sim import flight_plant, plant

    out = []
    if args.source in ("mavlink", "both"):
        fp = flight_plant("quad-roll-rate")
        out.append(work / "uav1-truth.json")
        out[-1].write_text(fp.spec.truth.to_json(vehicle="uav1", actuator=fp.actuator) + "\n")
    if args.source in ("can", "both"):
        out.append(work / "bench-truth.json")
        out[-1].write_text(plant("servo").truth.to_json(vehicle="bench", actuator="servo3") + "\n")
    return out


def _run_mavlink(args: DemoArgs, procs: _Processes, work: Path, hub: str, t0: float) -> dict[str, Path]:
    port = _free_port(socket.SOCK_DGRAM)
    mapping, truth = work / "mavlink.toml", work / "mavlink-truth.json"
    emulator_args = ["sim", "mavlink", "--out", f"udpout:127.0.0.1:{port}", "--duration", str(args.duration),
                     "--speed", str(args.speed), "--seed", str(args.seed), "--truth", str(truth),
                     "--mapping", str(mapping), "--vehicle", "uav1"]
    # The driver needs the mapping the emulator writes; write it with a zero-length dry run first.
    dry = procs.start("mavlink-mapping", *emulator_args[:2], "--out", f"udpout:127.0.0.1:{port}", "--duration", "0.01",
                      "--fast", "--truth", str(truth), "--mapping", str(mapping), "--vehicle", "uav1")
    if procs.wait(dry, 30) != 0 or not mapping.exists():
        raise RuntimeError(f"the MAVLink emulator could not write its mapping:\n{procs.tail(dry)}")
    driver = procs.start("drive-mavlink", "drive", "mavlink", "--connect", f"udpin:127.0.0.1:{port}",
                         "--mapping", str(mapping), "--zenoh-connect", hub, "--heartbeat-timeout", "30")
    time.sleep(1.0)
    _print(t0, f"MAVLink emulator: quad-roll-rate, {args.duration:g} s at {args.speed:g}x real time → "
               f"udp 127.0.0.1:{port} → servoid drive mavlink → zenoh")
    emulator = procs.start("sim-mavlink", *emulator_args)
    if procs.wait(emulator, args.duration / args.speed + 60) is None:
        raise RuntimeError("the MAVLink emulator did not finish")
    time.sleep(1.0)
    procs.stop(driver)
    _print(t0, "MAVLink flight over; driver flushed")
    return {"uav1": truth}


def _run_can(args: DemoArgs, procs: _Processes, work: Path, hub: str, t0: float) -> dict[str, Path]:
    port_file, mapping, truth = work / "canbus.port", work / "can.toml", work / "can-truth.json"
    canbus = procs.start("sim-canbus", "sim", "canbus", "--port", "0", "--port-file", str(port_file))
    deadline = time.monotonic() + 20
    while not port_file.exists() and time.monotonic() < deadline and canbus.poll() is None:
        time.sleep(0.1)
    if not port_file.exists():
        raise RuntimeError(f"the CAN hub did not start:\n{procs.tail(canbus)}")
    port = port_file.read_text().strip()
    mapping.write_text(
        '[[actuator]]\nvehicle = "bench"\nname = "servo3"\nrate_hz = 200\nmax_gap_s = 0.5\n'
        'r = ["uavcan.protocol.debug.KeyValue:SID_R"]\n'
        'u = ["uavcan.equipment.actuator.ArrayCommand[actuator_id=3].command_value"]\n'
        'y = ["uavcan.equipment.actuator.Status[actuator_id=3].position"]\n')
    driver = procs.start("drive-can", "drive", "can", "--interface", "socketcand", "--channel", "vcan0",
                         "--host", "127.0.0.1", "--port", port, "--mapping", str(mapping), "--zenoh-connect", hub)
    time.sleep(1.5)
    _print(t0, f"DroneCAN servo emulator: servo, {args.duration:g} s as fast as the bus allows → socketcand hub "
               f"127.0.0.1:{port} → servoid drive can → zenoh")
    servo = procs.start("sim-canservo", "sim", "canservo", "--interface", "socketcand", "--channel", "vcan0",
                        "--host", "127.0.0.1", "--port", port, "--actuator-id", "3", "--plant", "servo", "--fast",
                        "--duration", str(args.duration), "--seed", str(args.seed), "--truth", str(truth))
    if procs.wait(servo, args.duration * 2 + 60) is None:
        raise RuntimeError("the CAN servo emulator did not finish")
    time.sleep(1.0)
    procs.stop(driver)
    procs.stop(canbus)
    _print(t0, "CAN run over; driver flushed")
    return {"bench": truth}


def _report(models: dict[str, tuple[Model, dict]], truths: dict[str, Path]) -> int:
    status = 0
    for vehicle, truth_path in truths.items():
        truth = Model.from_json(truth_path.read_text())
        found = {k: m for k, m in models.items() if k.split("/")[1] == vehicle}
        if not found:
            print(f"{vehicle}: no model served")
            status = 1
            continue
        for key, (model, obj) in sorted(found.items()):
            print(f"{key}: status {model.status}, order {model.order}")
            print("  true poles:")
            print("\n".join(_pole_lines(truth)))
            if not model.ok:
                print(f"  {model.message}")
                status = 1
                continue
            print("  identified poles:")
            print("\n".join(_pole_lines(model)))
            window = obj.get("window") or {}
            if model.structure is not None:
                print(f"  structure: horizon {model.structure.horizon}, order {model.structure.order} "
                      f"({model.structure.selection})")
            held = model.fit.get("holdout_fit_pct")
            print(f"  frequency-response error vs truth: {frequency_response_error(model, truth):.3f}"
                  + (f", held-out fit {held:.1f} %" if held is not None else "")
                  + (f", window {window.get('samples')} samples" if window else ""))
            band = model.uncertainty
            if band is not None:
                print(f"  95 % band ±{band.width_db:.2f} dB / ±{band.width_deg:.1f}°: the true response lies inside it "
                      f"at {100 * band_coverage(band, truth):.0f} % of its frequencies")
            print("\n".join(_meaning_lines(model, truth)))
    return status


def _meaning_lines(model: Model, truth: Model) -> list[str]:
    """Bandwidth and phase delay, then the template's parameters (95 % intervals) beside the true ones (the
    template fitted to the true model)."""
    lines = [f"  bandwidth (-3 dB{f' of s^{c.integrators} G' if c.integrators else ''}) "
             f"{c.bandwidth_hz.describe()}, phase delay there {c.phase_delay_s.describe()}"
             if np.isfinite(c.bandwidth_hz.value) else
             f"  bandwidth: not found (no -3 dB point below Nyquist with {c.integrators} slow pole(s) taken as "
             "integrators)"
             for c in model.characteristics]
    ph = model.physical
    if ph is None:
        return lines
    fit = f"held-out fit {ph.holdout_fit_pct:.1f} %" if np.isfinite(ph.holdout_fit_pct) else "no held-out fit"
    lines.append(f"  physical template {ph.template}: {ph.status} ({fit})"
                 + (f" — {ph.message}" if ph.message else ""))
    try:
        true = fit_physical(truth, ph.template).values
    except DataShapeError:  # the true model is not of this template's shape
        true = {}
    for name, est in ph.params.items():
        known = true.get(name)
        mark = "" if known is None or not np.isfinite(est.lo) else (
            "  (inside)" if est.lo - 1e-9 <= known <= est.hi + 1e-9 else "  (outside)")
        shown = "" if known is None else f"   true {Estimate(known, unit=est.unit).describe()}{mark}"
        lines.append(f"    {name:<6} {est.describe()}{shown}")
    return lines


def run_online(args: DemoArgs) -> int:
    t0 = time.monotonic()
    with tempfile.TemporaryDirectory(prefix="servoid-demo-") as tmp:
        work = args.keep or Path(tmp)
        work.mkdir(parents=True, exist_ok=True)
        procs = _Processes(work)
        zport = _free_port(socket.SOCK_STREAM)
        hub = f"tcp/127.0.0.1:{zport}"
        try:
            truth_args = [x for path in _truth_files(args, work) for x in ("--truth", str(path))]
            config = _service_config(args, work)
            service = procs.start("serve", "serve", "--listen", hub, "--rrd", str(args.rrd.resolve()),
                                  "--state-dir", str(work / "state"), "--config", str(config), *truth_args)
            session = _wait_for_service(hub, service, procs, lambda text: _print(t0, text))
            bus = _BusStatus(session)
            _print(t0, f"servoid serve listening on {hub}, recording to {args.rrd}; templates: "
                       + ", ".join(f"{v}/{a} {t}" for (v, a), t in _templates(args).items()))
            truths = {}
            if args.source in ("mavlink", "both"):
                truths.update(_run_mavlink(args, procs, work, hub, t0))
            if args.source in ("can", "both"):
                truths.update(_run_can(args, procs, work, hub, t0))
            _wait_for_models(bus, truths, t0)
            models = _final_models(session, t0)
            bus.close()
            session.close()
            rc = procs.stop(service)
            _print(t0, f"service stopped (exit {rc}); {len(models)} model(s) served")
            status = _report(models, truths)
        except RuntimeError as exc:
            print(f"servoid demo: {exc}", file=sys.stderr)
            return 1
        finally:
            procs.close()
    print(f"\nrecording: {args.rrd}  (open it with: rerun {args.rrd})")
    return status


def run_offline(args: DemoArgs) -> int:
    from servoid.sim import plant, simulate_closed_loop

    spec = plant("servo")
    n = int(round(max(args.duration, 400.0) / spec.ts))
    print(f"plant {spec.name!r}: {spec.description}")
    print(f"simulating {n} samples in closed loop (excitation at {spec.excite}, coloured output noise, seed {args.seed}) …")
    data = simulate_closed_loop(spec, n, np.random.default_rng(args.seed))
    print("true poles:")
    print("\n".join(_pole_lines(spec.truth)))
    status = 0
    labels = {"corr": "correlation method (closed-loop consistent)", "moesp": "PO-MOESP (open-loop, biased)"}
    for method in ("corr", "moesp"):
        t = time.perf_counter()
        # corr with its defaults (structure from the data); MOESP at the true order, to show the bias alone.
        model = identify(data.signals) if method == "corr" else identify(data.signals, order=spec.truth.order,
                                                                            method=method)
        elapsed = time.perf_counter() - t
        print(f"{method}: {labels[method]} — {elapsed * 1e3:.0f} ms, status {model.status}")
        if not model.ok:
            print(f"    {model.message}")
            status = 1 if method == "corr" else status
            continue
        print("\n".join(_pole_lines(model)))
        print(f"    frequency-response error vs truth: {frequency_response_error(model, spec.truth):.3f}")
    return status


def main(argv: list[str] | None = None) -> int:
    args = DemoArgs.from_args(argv)
    if isinstance(args, int):
        return args
    return run_offline(args) if args.offline else run_online(args)

