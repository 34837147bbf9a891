"""``servoid templates`` — the physical templates ``--template`` and a mapping's ``template =`` accept.

Each parameter with its unit and meaning; ``known`` parameters are held at their default unless given
(``servoid identify --fix NAME=VALUE``, a mapping's ``fixed = {…}``). docs/physical.md explains the fit.
"""

from __future__ import annotations

import json

from servoid.core.physical import AUTO_TEMPLATES, TEMPLATES
from servoid.edge.cli import CommandParser, parse_command

PROG = "servoid templates"


def listing() -> list[dict]:
    """Every template as a JSON-ready dict (name, description, channels, parameters)."""
    out = []
    for t in TEMPLATES.values():
        _, b, c, _, _ = t.build(t.defaults())
        out.append({"name": t.name, "description": t.description, "inputs": b.shape[1], "outputs": c.shape[0],
                    "auto": t.name in AUTO_TEMPLATES,
                    "parameters": [{"name": p.name, "unit": p.unit, "description": p.description,
                                    "default": p.default, "known": p.name in t.fixed_by_default}
                                   for p in t.parameters]})
    return out


def _text(items: list[dict]) -> str:
    lines = []
    for t in items:
        io = f"{t['inputs']} input, {t['outputs']} output" if t["inputs"] * t["outputs"] == 1 else (
            f"{t['inputs']} inputs, {t['outputs']} outputs")
        lines.append(f"{t['name']}{'  (auto)' if t['auto'] else ''} — {t['description']} [{io}]")
        for p in t["parameters"]:
            known = f"  known, default {p['default']:g}" if p["known"] else ""
            lines.append(f"    {p['name']:<11} [{p['unit']}]  {p['description']}{known}")
    lines.append("auto: picks among " + ", ".join(n for n in TEMPLATES if n in AUTO_TEMPLATES)
                 + " by held-out fit (docs/physical.md)")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = CommandParser(prog=PROG, description=__doc__.splitlines()[0])
    p.add_argument("--json", action="store_true", help="print the templates as one JSON array")
    a = parse_command(p, argv)
    if isinstance(a, int):
        return a
    items = listing()
    print(json.dumps(items, indent=1) if a.json else _text(items))
    return 0
