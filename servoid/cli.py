"""The ``servoid`` command: one entry point, lazy per-subcommand imports.

Each subcommand lives beside the code it drives as ``main(argv: list[str] | None) -> int``; this
dispatcher only maps names to ``module:function`` so that ``drivers`` and ``service`` never import
each other and ``servoid identify`` does not pay for zenoh or rerun.
"""

from __future__ import annotations

import importlib
import sys

from servoid.edge.blas import single_threaded

#: Subcommands whose linear algebra is many small matrices on one core each (the service and its shards):
#: one BLAS thread, set before numpy loads (servoid.edge.blas).
SINGLE_THREADED = {("serve",)}

#: ``subcommand words → (module, function, one-line help)``
COMMANDS: dict[tuple[str, ...], tuple[str, str, str]] = {
    ("identify",): ("servoid.identify_cmd", "main", "identify a model from a CSV/NPZ/tlog file"),
    ("templates",): ("servoid.templates_cmd", "main", "list the physical templates of --template"),
    ("demo",): ("servoid.demo_cmd", "main", "simulate, identify and compare with the truth"),
    ("sim", "dataset"): ("servoid.sim.dataset", "main", "write a simulated closed-loop dataset (CSV)"),
    ("sim", "mavlink"): ("servoid.sim.emulators.mavlink", "main", "MAVLink flight-stack emulator over UDP"),
    ("sim", "canbus"): ("servoid.sim.emulators.can_hub", "main", "socketcand-protocol CAN hub on 127.0.0.1"),
    ("sim", "canservo"): ("servoid.sim.emulators.can_servo", "main", "DroneCAN servo node with a simulated loop"),
    ("drive", "mavlink"): ("servoid.drivers.mavlink.driver", "main", "MAVLink telemetry → sample streams on zenoh"),
    ("drive", "can"): ("servoid.drivers.can.driver", "main", "CAN servo bus (DroneCAN) → sample streams on zenoh"),
    ("replay",): ("servoid.drivers.files.replay", "main", "replay a .tlog / CAN log onto zenoh as a live driver would"),
    ("serve",): ("servoid.service.app", "main", "the identification service on zenoh (+ rerun recording)"),
    ("watch",): ("servoid.service.watch", "main", "live terminal table of every actuator's latest model"),
    ("paper", "montecarlo"): ("servoid.paper_cmd", "montecarlo_main", "the paper's Monte Carlo study (Figs. 3-9)"),
    ("paper", "table1"): ("servoid.paper_cmd", "table1_main", "the paper's Table 1 convergence experiment"),
}


def _usage() -> str:
    lines = ["usage: servoid COMMAND [options]   (servoid COMMAND --help for details)", "", "commands:"]
    for words, (_, _, text) in COMMANDS.items():
        lines.append(f"  {' '.join(words):<16} {text}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    if not args or args[0] in ("-h", "--help", "help"):
        print(_usage())
        return 0
    for words, (module, func, _) in sorted(COMMANDS.items(), key=lambda kv: -len(kv[0])):
        if tuple(args[:len(words)]) == words:
            if words in SINGLE_THREADED:
                single_threaded()
            try:
                entry = getattr(importlib.import_module(module), func)
            except ModuleNotFoundError as exc:
                print(f"servoid {' '.join(words)}: not available ({exc})", file=sys.stderr)
                return 2
            try:
                return int(entry(args[len(words):]) or 0)
            except BrokenPipeError:  # stdout closed (``servoid … | head``): stop, without a traceback
                from servoid.edge.cli import silence_broken_stdout

                silence_broken_stdout()
                print(f"servoid {' '.join(words)}: output closed; stopped", file=sys.stderr)
                return 1
    print(f"servoid: unknown command {' '.join(args[:2])!r}\n\n{_usage()}", file=sys.stderr)
    return 2


if __name__ == "__main__":
    raise SystemExit(main())
