"""Shards of the vehicle key space (``servoid.core.wire.shard_keys`` / ``shard_of``), the options that
choose them (``--workers``, ``--shard``, ``--zenoh-mode``, ``--judge-every``, ``--structure-every``) and
the command line a ``--workers`` hub gives its shards (``servoid.service.workers.child_argv``)."""

from __future__ import annotations

import os
import subprocess
import sys
from collections import Counter
from pathlib import Path

import pytest
import zenoh

from servoid.core.errors import DataShapeError
from servoid.core.wire import NAME_CHARACTERS, SAMPLES_KEYS, samples_key, shard_keys, shard_of
from servoid.service.config import ConfigError, from_args
from servoid.service.workers import child_argv

VEHICLES = [f"uav{i}" for i in range(1, 41)] + ["x_", "A-", "Z", "_", "-", "v000", "fleet-a-uav9Q"]


def serving(vehicle: str, shards: int, actuator: str = "a") -> list[int]:
    """The shards whose expressions take the samples of ``vehicle`` (as zenoh routes them)."""
    key = zenoh.KeyExpr(samples_key(vehicle, actuator))
    return [k for k in range(shards) if any(zenoh.KeyExpr(e).intersects(key) for e in shard_keys(k, shards))]


@pytest.mark.parametrize("shards", [1, 2, 3, 4, 5])
def test_every_last_character_is_served_by_exactly_one_shard(shards):
    for c in NAME_CHARACTERS:
        for vehicle in (c, f"uav{c}", f"{c}{c}"):
            assert serving(vehicle, shards) == [shard_of(vehicle, shards)], vehicle
    # The shards split the characters between them (and the key space, with one expression per character).
    counts = Counter(shard_of(c, shards) for c in NAME_CHARACTERS)
    assert set(counts) == set(range(shards)) and max(counts.values()) - min(counts.values()) <= 1
    if shards > 1:
        assert sum(len(shard_keys(k, shards)) for k in range(shards)) == len(NAME_CHARACTERS)


def test_shard_keys_are_canonical_sample_key_expressions():
    assert shard_keys(0, 1) == (SAMPLES_KEYS,)
    for shards in (2, 3, 64):
        for k in range(shards):
            for expr in shard_keys(k, shards):
                assert str(zenoh.KeyExpr(expr)) == expr
                assert expr.startswith("servoid/") and expr.endswith("/*/samples")
                assert zenoh.KeyExpr(SAMPLES_KEYS).includes(zenoh.KeyExpr(expr))


@pytest.mark.parametrize("shards", [2, 3, 5])
def test_shard_of_agrees_with_the_key_expressions_zenoh_routes(shards):
    for vehicle in VEHICLES:
        k = shard_of(vehicle, shards)
        assert 0 <= k < shards
        key = zenoh.KeyExpr(samples_key(vehicle, "a"))
        for j in range(shards):
            assert any(zenoh.KeyExpr(e).intersects(key) for e in shard_keys(j, shards)) == (j == k), (vehicle, j)


def test_a_vehicles_actuators_stay_on_one_shard():
    for vehicle in VEHICLES:
        for shards in (2, 3):
            for actuator in ("roll", "pitch", "yaw", "a1", "Z"):
                assert serving(vehicle, shards, actuator) == [shard_of(vehicle, shards)], (vehicle, actuator)


def test_uav1_to_uav40_spread_evenly_over_two_shards():
    counts = Counter(shard_of(f"uav{i}", 2) for i in range(1, 41))
    assert set(counts) == {0, 1} and all(19 <= n <= 21 for n in counts.values())  # within ±1 of 20 each


@pytest.mark.parametrize("shard, shards", [(2, 2), (-1, 2), (0, 0), (1, 1), (0, len(NAME_CHARACTERS) + 1),
                                           (0, "2"), (0, 2.0)])
def test_bad_shard_specs_are_refused(shard, shards):
    with pytest.raises(DataShapeError, match="shard must be k/n"):
        shard_keys(shard, shards)


def test_the_largest_shard_count_gives_one_character_each():
    n = len(NAME_CHARACTERS)
    assert [shard_keys(k, n) for k in range(n)] == [(f"servoid/$*{c}/*/samples",) for c in NAME_CHARACTERS]


# --- options ---------------------------------------------------------------------------------------

def test_worker_and_shard_options_give_their_fields():
    cfg = from_args(["--workers", "2"])
    assert (cfg.workers, cfg.shard, cfg.zenoh_mode) == (2, None, "peer")
    assert cfg.subscriptions == ("servoid/**",)

    cfg = from_args(["--shard", "1/3", "--zenoh-mode", "client"])
    assert (cfg.workers, cfg.shard, cfg.zenoh_mode) == (0, (1, 3), "client")
    assert cfg.subscriptions == shard_keys(1, 3)

    cfg = from_args(["--judge-every", "3", "--structure-every", "7"])
    assert (cfg.pipeline.judge_every, cfg.pipeline.structure_every) == (3, 7)
    assert (cfg.workers, cfg.shard, cfg.zenoh_mode) == (0, None, "peer")


def test_toml_serve_keys_of_the_same_names(tmp_path):
    path = tmp_path / "serve.toml"
    path.write_text('[serve]\nworkers = 3\njudge_every = 4\nstructure_every = 9\n')
    cfg = from_args(["--config", str(path)])
    assert (cfg.workers, cfg.pipeline.judge_every, cfg.pipeline.structure_every) == (3, 4, 9)
    path.write_text('[serve]\nshard = "2/3"\nzenoh_mode = "client"\n')
    cfg = from_args(["--config", str(path)])
    assert (cfg.workers, cfg.shard, cfg.zenoh_mode) == (0, (2, 3), "client")
    assert from_args(["--config", str(path), "--shard", "0/2"]).shard == (0, 2)  # the command line wins


def test_a_shard_runs_no_workers_of_its_own_whatever_the_file_says(tmp_path):
    path = tmp_path / "serve.toml"
    path.write_text("[serve]\nworkers = 2\nwindow_s = 10\n")
    assert from_args(["--config", str(path)]).workers == 2
    cfg = from_args(["--config", str(path), "--shard", "1/2"])
    assert (cfg.workers, cfg.shard, cfg.pipeline.window_s) == (0, (1, 2), 10.0)


@pytest.mark.parametrize("argv, message", [
    (["--workers", "2", "--shard", "0/2"], "exclude each other"),
    (["--shard", "0/2", "--workers", "2"], "exclude each other"),
    (["--shard", "2/2"], "--shard must be K/N"),
    (["--shard", "x"], "--shard must be K/N"),
    (["--shard", "1"], "--shard must be K/N"),
    (["--shard", "1/2/3"], "--shard must be K/N"),
    (["--shard=-1/2"], "--shard must be K/N"),
    (["--shard", "0/65"], "--shard must be K/N"),
    (["--judge-every", "0"], "--judge-every must be a positive integer"),
    (["--structure-every", "-3"], "--structure-every must be a positive integer"),
    (["--workers", "0"], "--workers must be a positive integer"),
])
def test_bad_worker_and_shard_options_are_config_errors(argv, message):
    with pytest.raises(ConfigError, match=message):
        from_args(argv)


@pytest.mark.parametrize("body, message", [
    ('zenoh_mode = "router"', "zenoh_mode must be peer or client"),
    ("workers = 2.5", "--workers must be a positive integer"),
    ("judge_every = true", "--judge-every must be a positive integer"),
    ('shard = "0/2"\nworkers = 2', "exclude each other"),
    ("shard = 3", "--shard must be K/N"),
])
def test_bad_toml_worker_and_shard_values_are_config_errors(tmp_path, body, message):
    path = tmp_path / "serve.toml"
    path.write_text(f"[serve]\n{body}\n")
    with pytest.raises(ConfigError, match=message):
        from_args(["--config", str(path)])


def test_workers_with_shard_exit_2_with_one_line():
    result = subprocess.run([sys.executable, "-m", "servoid.cli", "serve", "--workers", "2", "--shard", "0/2"],
                            capture_output=True, text=True, timeout=60, env={**os.environ, "CI": "1"})
    assert result.returncode == 2 and result.stdout == ""
    assert result.stderr.splitlines() == [
        "servoid serve: error: --workers and --shard exclude each other: --workers starts its own shards"]


# --- the shards' command line ------------------------------------------------------------------------

HUB = "tcp/127.0.0.1:40001"


def test_child_argv_replaces_the_per_shard_options_in_both_forms(tmp_path):
    argv = ["--workers", "2", "--listen", "tcp/127.0.0.1:7447", "--connect=tcp/127.0.0.1:7448",
            "--id=fleet", "--state-dir", str(tmp_path / "st"), f"--rrd={tmp_path / 'run.rrd'}",
            "--window-s", "10", "--update-s=2", "--keys", "servoid/fleet-a/**", "--template", "auto"]
    cfg = from_args(argv)
    out = child_argv(argv, cfg, 1, HUB)
    assert out[:4] == [sys.executable, "-m", "servoid.cli", "serve"]
    rest = out[4:]
    # Every other option is kept as given, in its order.
    assert rest[:7] == ["--window-s", "10", "--update-s=2", "--keys", "servoid/fleet-a/**", "--template", "auto"]
    assert rest[7:] == ["--shard", "1/2", "--zenoh-mode", "client", "--connect", HUB, "--id", "fleet-1",
                        "--state-dir", str(tmp_path / "st" / "shard-1"), "--rrd", str(tmp_path / "run-shard-1.rrd")]
    for gone in ("--workers", "--listen", "tcp/127.0.0.1:7447", "tcp/127.0.0.1:7448", "--id=fleet"):
        assert gone not in rest
    assert not any(a.startswith(("--workers", "--listen", "--connect=", "--id=", "--rrd=")) for a in rest)
    # What the shard makes of it.
    child = from_args(rest)
    assert (child.workers, child.shard, child.zenoh_mode, child.service_id) == (0, (1, 2), "client", "fleet-1")
    assert child.connect == (HUB,) and child.state_dir == tmp_path / "st" / "shard-1"
    assert child.rrd == tmp_path / "run-shard-1.rrd"
    assert (child.pipeline.window_s, child.pipeline.update_s, child.keys) == (10.0, 2.0, "servoid/fleet-a/**")


def test_child_argv_replaces_aliases_and_repeats_and_adds_no_state_or_recording_unasked():
    argv = ["--zenoh-listen=tcp/127.0.0.1:7447", "--listen", "tcp/127.0.0.1:7449", "--zenoh-connect",
            "tcp/127.0.0.1:7448", "--workers=3", "--zenoh-mode", "peer", "--judge-every", "5", "--id", "w"]
    cfg = from_args(argv)
    rest = child_argv(argv, cfg, 0, HUB)[4:]
    assert rest == ["--judge-every", "5", "--shard", "0/3", "--zenoh-mode", "client", "--connect", HUB, "--id", "w-0"]


def test_child_argv_keeps_the_config_file_and_the_shard_runs_no_workers(tmp_path):
    path = tmp_path / "serve.toml"
    path.write_text("[serve]\nworkers = 2\nupdate_s = 3\n")
    argv = ["--config", str(path), "--id", "w"]
    cfg = from_args(argv)
    assert cfg.workers == 2
    rest = child_argv(argv, cfg, 1, HUB)[4:]
    assert rest[:2] == ["--config", str(path)]
    child = from_args(rest)
    assert (child.workers, child.shard, child.pipeline.update_s) == (0, (1, 2), 3.0)


def test_child_argv_names_a_recording_without_suffix_rrd():
    argv = ["--workers", "2", "--rrd", "out/run", "--id", "w"]
    rest = child_argv(argv, from_args(argv), 0, HUB)[4:]
    assert Path(rest[rest.index("--rrd") + 1]) == Path("out/run-shard-0.rrd")
