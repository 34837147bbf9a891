"""Nothing from the bus is executed or used as a path: no pickle/eval/exec in the product, stream names
from a batch or a key are checked (``[A-Za-z0-9_-]{1,64}``) before they name a state file."""

from __future__ import annotations

import ast
from pathlib import Path

import numpy as np
import pytest
from servoid.core.errors import DataShapeError
from servoid.core.wire import DecodeError, SampleBatch, parse_stream_key
from servoid.service.state import ModelStore

ROOT = Path(__file__).resolve().parents[2]
PRODUCT = ["servoid", "core", "drivers", "service", "sim"]
FORBIDDEN_CALLS = {"eval", "exec", "compile", "__import__"}
FORBIDDEN_MODULES = {"pickle", "cPickle", "marshal", "shelve", "dill", "cloudpickle"}


def product_files():
    for top in PRODUCT:
        yield from sorted((ROOT / top).rglob("*.py"))


def test_product_code_never_unpickles_or_evaluates():
    findings = []
    for path in product_files():
        tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
        for node in ast.walk(tree):
            if isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id in FORBIDDEN_CALLS:
                findings.append(f"{path}:{node.lineno}: {node.func.id}()")
            if isinstance(node, (ast.Import, ast.ImportFrom)):
                names = [a.name for a in node.names] if isinstance(node, ast.Import) else [node.module or ""]
                findings += [f"{path}:{node.lineno}: import {n}" for n in names if n.split(".")[0] in FORBIDDEN_MODULES]
            if isinstance(node, ast.keyword) and node.arg == "allow_pickle" and not (
                    isinstance(node.value, ast.Constant) and node.value.value is False):
                findings.append(f"{path}:{node.lineno}: allow_pickle not False")
    assert findings == []


HOSTILE_NAMES = ["..", ".", "../etc", "a/b", "/abs", "a\\b", "", "x" * 65, "a b", "é", "a\0b", "**", "$*"]


@pytest.mark.parametrize("name", HOSTILE_NAMES)
def test_path_like_stream_names_are_rejected_everywhere(name, tmp_path):
    good = SampleBatch.of("aq", "zz", 0, 0, 200.0, np.zeros(2, np.int64), np.zeros(2), np.zeros(2), np.zeros(2))
    with pytest.raises(DataShapeError):
        SampleBatch.of(name, "zz", 0, 0, 200.0, good.t_us, good.r, good.u, good.y)
    raw, encoded = name.encode(), good.encode()  # vehicle length at byte 18, names from byte 44
    forged = encoded[:18] + bytes([len(raw)]) + encoded[19:44] + raw + encoded[46:]
    with pytest.raises(DecodeError):
        SampleBatch.decode(forged)
    with pytest.raises(DataShapeError):
        parse_stream_key(f"servoid/{name}/zz/samples")
    store = ModelStore(tmp_path / "state")
    for vehicle, actuator in ((name, "zz"), ("aq", name)):
        with pytest.raises(DataShapeError):
            store.save(vehicle, actuator, "{}", ok=True)
    assert not any(p.is_file() for p in tmp_path.rglob("*"))
