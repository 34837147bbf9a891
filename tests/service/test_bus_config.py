"""Zenoh config files are re-shaped to the role before a session opens (docs/resources.md, "Exits
and stops"): the role's mode, scouting off, no wildcard address, loopback endpoints when the file
names none, a listening port 0 resolved so that what is printed is what the session listens on."""

from __future__ import annotations

import json
import re
import subprocess
import sys

import numpy as np
import pytest
import zenoh
from service_helpers import TIMEOUT_S, ServeProcess, get_models, publish, to_batches, wait_for, zenoh_threads
from servoid.edge.bus import DEFAULT_ENDPOINT, BusConfigError, endpoints, make_config
from servoid.sim import plant, simulate_closed_loop


def write(tmp_path, text: str):
    path = tmp_path / "z.json5"
    path.write_text(text)
    return path


def test_a_file_without_endpoints_gets_loopback_ones_for_its_role(tmp_path):
    bare = write(tmp_path, "{ }")
    peer = make_config(mode="peer", config_file=bare)
    assert endpoints(peer, "listen") == [DEFAULT_ENDPOINT] and endpoints(peer, "connect") == []
    client = make_config(mode="client", config_file=bare)
    assert endpoints(client, "connect") == [DEFAULT_ENDPOINT] and endpoints(client, "listen") == []
    for config in (peer, client):
        assert json.loads(config.get_json("scouting/multicast/enabled")) is False


def test_a_driver_given_a_peer_file_stays_a_client(tmp_path):
    path = write(tmp_path, '{ mode: "peer", listen: { endpoints: ["tcp/127.0.0.1:7500"] }, '
                           'connect: { endpoints: ["tcp/127.0.0.1:7447"] } }')
    config = make_config(mode="client", config_file=path)
    assert json.loads(config.get_json("mode")) == "client" and endpoints(config, "listen") == []
    assert endpoints(config, "connect") == ["tcp/127.0.0.1:7447"]


@pytest.mark.parametrize("endpoint", ["tcp/0.0.0.0:7447", "tcp/[::]:7447", "tcp/:7447"])
def test_wildcard_addresses_are_refused(tmp_path, endpoint):
    path = write(tmp_path, json.dumps({"listen": {"endpoints": [endpoint]}}))
    with pytest.raises(BusConfigError, match="every interface"):
        make_config(mode="peer", config_file=path)


def test_per_mode_endpoint_lists_take_the_roles_entry(tmp_path):
    path = write(tmp_path, '{ listen: { endpoints: { peer: ["tcp/127.0.0.1:0"], router: ["tcp/0.0.0.0:1"] } } }')
    (listen,) = endpoints(make_config(mode="peer", config_file=path), "listen")
    assert re.fullmatch(r"tcp/127\.0\.0\.1:\d+", listen) and not listen.endswith(":0")


def a_model_comes_from(endpoint: str) -> None:
    """Publish 2 001 samples of the servo loop to the service at ``endpoint`` as ``uav1/roll``; wait for its model."""
    session = zenoh.open(make_config(mode="client", connect=[endpoint]))
    try:
        data = simulate_closed_loop(plant("servo"), 2001, np.random.default_rng(0)).signals
        publish(session, to_batches(data, "uav1", "roll", 100))
        wait_for(lambda: "servoid/uav1/roll/model" in get_models(session), what=f"a model from {endpoint}")
    finally:
        session.close()


def test_serve_prints_the_port_it_really_listens_on(tmp_path):
    """A config file with port 0: the start-up line names a real port, and a client reaches it there."""
    path = write(tmp_path, '{ listen: { endpoints: ["tcp/127.0.0.1:0"] } }')
    out, err = tmp_path / "serve.out", tmp_path / "serve.err"
    with open(out, "wb") as o, open(err, "wb") as e:
        proc = subprocess.Popen([sys.executable, "-m", "servoid.cli", "serve", "--zenoh-config", str(path),
                                 "--window-s", "10", "--update-s", "10"], stdout=o, stderr=e)
    try:
        line = wait_for(lambda: re.search(r"listening on (tcp/127\.0\.0\.1:(\d+))", out.read_text()),
                        what="the listening line")
        assert line.group(2) != "0"
        a_model_comes_from(line.group(1))
    finally:
        proc.terminate()
        assert proc.wait(timeout=TIMEOUT_S) == 0


def test_serve_runs_zenoh_on_the_application_runtime_unless_the_environment_says_otherwise(tmp_path):
    """servoid's runtime for a service that listens (docs/resources.md, "zenoh's threads" and "A peer that forwards"):
    no transmit, accept or network threads of their own, one to receive, and a model still comes; a ``ZENOH_RUNTIME``
    of the user's (here zenoh's defaults) is kept."""
    serve = ServeProcess(tmp_path, ["--window-s", "10", "--update-s", "10"], env={"ZENOH_RUNTIME": None})
    zenoh_default = ServeProcess(tmp_path, ["--window-s", "10", "--update-s", "10"], name="default",
                                 env={"ZENOH_RUNTIME": "()"})
    try:
        serve.wait_ready(), zenoh_default.wait_ready()
        a_model_comes_from(serve.endpoint)
        ours, theirs = zenoh_threads(serve.proc.pid), zenoh_threads(zenoh_default.proc.pid)
        assert ours and all(n.startswith(("app-", "rx-")) for n in ours), ours
        assert "rx-0" in ours, ours  # the batches came in on the receive runtime's thread
        assert {"acc-0", "net-0"} <= set(theirs), theirs  # rx and tx threads start with a first link
        assert "(multicast scouting off, zenoh on one thread and one to receive)" in serve.stdout
        assert "zenoh threads ZENOH_RUNTIME='()'" in zenoh_default.stdout
    finally:
        assert serve.stop() == 0 and zenoh_default.stop() == 0


def test_serve_with_a_wildcard_file_exits_2_with_one_line(tmp_path):
    path = write(tmp_path, '{ listen: { endpoints: ["tcp/0.0.0.0:7447"] } }')
    result = subprocess.run([sys.executable, "-m", "servoid.cli", "serve", "--zenoh-config", str(path)],
                            capture_output=True, text=True, timeout=TIMEOUT_S)
    assert result.returncode == 2 and "Traceback" not in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1 and "every interface" in result.stderr
