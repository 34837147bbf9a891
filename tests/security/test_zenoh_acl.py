"""The example zenoh configs of ``examples/zenoh`` on loopback: ``servoid serve --zenoh-config`` as the hub
with user/password logins and an ACL (default deny), drivers and clients connecting with their own
credentials, and the TLS variant with certificates made here by the ``openssl`` CLI.

Non-delivery is checked behind a barrier, never by waiting a while: a ``get`` on the same link (zenoh
keeps a link's messages in order), or a later message that can only arrive after the denied one.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import zenoh
from service_helpers import (
    TIMEOUT_S,
    free_port,
    get_models,
    publish,
    to_batches,
    wait_for,
)
from servoid.core.wire import SampleBatch, bundle_key, encode_bundle, samples_key
from servoid.edge.bus import make_config
from servoid.sim import plant, simulate_closed_loop

pytestmark = pytest.mark.bus

EXAMPLES = Path(__file__).resolve().parents[2] / "examples" / "zenoh"
SERVE_ARGS = ["--window-s", "25", "--update-s", "25"]


def stream(vehicle: str, actuator: str, seed: int, n: int = 10_000):
    """50 s of a simulated servo at 200 Hz: two models (at 25 s and 50 s) with the options above."""
    data = simulate_closed_loop(plant("servo"), n, np.random.default_rng(seed)).signals
    return to_batches(data, vehicle, actuator, 500)


def patched(name: str, tmp_path: Path, port: int, certs: Path | None = None) -> Path:
    """A temp copy of an example config: the free port, absolute paths to the dictionary and certificates."""
    text = (EXAMPLES / name).read_text().replace(":7447", f":{port}")
    text = text.replace('"examples/zenoh/credentials.txt"', json.dumps(str(EXAMPLES / "credentials.txt")))
    if certs is not None:
        text = re.sub(r'"examples/zenoh/certs/([\w.]+)"', lambda m: json.dumps(str(certs / m.group(1))), text)
    settings = "\n".join(line for line in text.splitlines() if not line.lstrip().startswith("//"))
    assert "\"examples/zenoh/" not in settings, f"{name}: a relative path left unpatched"
    out = tmp_path / name
    out.write_text(text)
    return out


class Hub:
    """``servoid serve --zenoh-config FILE`` (no ``--listen``: the endpoint comes from the file)."""

    def __init__(self, tmp_path: Path, config: Path, args: list[str], name: str):
        self.out_path, self.err_path = tmp_path / f"{name}.out", tmp_path / f"{name}.err"
        env = {**os.environ, "CI": "1", "TELEMETRY_ENABLED": "false"}
        with open(self.out_path, "wb") as out, open(self.err_path, "wb") as err:
            self.proc = subprocess.Popen([sys.executable, "-m", "servoid.cli", "serve", "--zenoh-config", str(config),
                                          *args], stdout=out, stderr=err, env=env)

    @property
    def stdout(self) -> str:
        return self.out_path.read_text()

    def wait_ready(self) -> Hub:
        def ready():
            if self.proc.poll() is not None:
                raise AssertionError(f"serve exited with {self.proc.returncode}: {self.err_path.read_text()}")
            return "ready" in self.stdout

        wait_for(ready, what="servoid serve to be ready")
        return self

    def stop(self) -> int:
        self.proc.send_signal(signal.SIGINT)
        return self.proc.wait(timeout=TIMEOUT_S)

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(timeout=TIMEOUT_S)


@pytest.fixture
def bus(tmp_path):
    """``bus.hub(config)`` starts the service on a patched copy; ``bus.open(config, **overrides)`` a session."""

    class Bus:
        port = free_port()
        certs: Path | None = None

        def __init__(self):
            self.hubs: list[Hub] = []
            self.sessions: list[zenoh.Session] = []

        def hub(self, name: str) -> Hub:
            hub = Hub(tmp_path, patched(name, tmp_path, self.port, self.certs), SERVE_ARGS, f"hub{len(self.hubs)}")
            self.hubs.append(hub)
            return hub.wait_ready()

        def open(self, name: str, **overrides) -> zenoh.Session:
            config = make_config(config_file=patched(name, tmp_path, self.port, self.certs))
            for key, value in overrides.items():
                config.insert_json5(key, json.dumps(value))
            session = zenoh.open(config)
            self.sessions.append(session)
            return session

    b = Bus()
    yield b
    for s in b.sessions:
        s.close()
    for h in b.hubs:
        h.kill()


class Collect:
    """Samples received by a subscriber, from other sessions only."""

    def __init__(self, session: zenoh.Session, key: str):
        self.got: list[tuple[str, str]] = []
        self.sub = session.declare_subscriber(key, lambda s: self.got.append((str(s.key_expr), s.payload.to_string())),
                                              allowed_origin=zenoh.Locality.REMOTE)

    def seen(self) -> set[str]:
        return {k for k, _ in list(self.got)}


def test_example_configs_keep_scouting_off_and_endpoints_on_loopback():
    files = sorted(EXAMPLES.glob("*.json5"))
    assert {f.name for f in files} >= {"hub.json5", "driver.json5", "client.json5", "hub-tls.json5",
                                       "driver-tls.json5", "client-tls.json5"}
    for f in files:
        config = zenoh.Config.from_file(str(f))
        assert json.loads(config.get_json("scouting/multicast/enabled")) is False, f.name
        for what in ("listen", "connect"):
            for ep in json.loads(config.get_json(f"{what}/endpoints")):
                assert re.fullmatch(r"(tcp|tls)/127\.0\.0\.1:7447", ep), (f.name, ep)


def test_driver_may_only_publish_samples_and_client_only_read_models(bus):
    hub = bus.hub("hub.json5")
    driver, client = bus.open("driver.json5"), bus.open("client.json5")
    models_seen, status_seen = Collect(client, "servoid/*/*/model"), Collect(client, "servoid/*/*/status")
    driver_reads = Collect(driver, "servoid/*/*/model")

    # the driver publishes (the publisher sees the service's subscriber: matching status) ...
    publish(driver, stream("uav1", "roll", seed=1))
    # ... and the client reads: get, and the model/status puts to its subscribers
    wait_for(lambda: get_models(client, "servoid/uav1/roll/model").get("servoid/uav1/roll/model", {})
             .get("window", {}).get("end") == pytest.approx(50.0), what="the client to get the 50 s model")
    wait_for(lambda: "servoid/uav1/roll/model" in models_seen.seen(), what="a model put to the client")
    wait_for(lambda: "servoid/uav1/roll/status" in status_seen.seen(), what="a status put to the client")

    # the driver cannot read models: a denied query gets no reply at all (no error either)
    replies = list(driver.get("servoid/*/*/model", timeout=5.0))
    assert replies == []
    # the driver cannot forge a model: its put on a model key never reaches the client
    driver.put("servoid/uav1/roll/model", json.dumps({"schema": "servoid.model/1", "forged": True}))
    # the client cannot inject samples: its puts on a sample key never reach the service
    for b in stream("uav9", "roll", seed=9):
        client.put(samples_key(b.vehicle, b.actuator), b.encode(), attachment=f"seq={b.seq}".encode())
    assert "servoid/uav9/roll/model" not in get_models(client)  # barrier: same link, after the puts

    # nor answer model queries: its queryable's declaration is not let in, so a client's get never reaches it
    forger = driver.declare_queryable("servoid/*/*/model", lambda q: q.reply(
        "servoid/uav1/roll/model", json.dumps({"schema": "servoid.model/1", "forged": True})), complete=False)

    # barrier for the forged put and the queryable: a later stream of the driver's, modelled by the
    # service, reached the client
    publish(driver, stream("uav1", "pitch", seed=2))
    wait_for(lambda: "servoid/uav1/pitch/model" in models_seen.seen(), what="the pitch model put to the client")
    # and its last batch was identified (the 50 s model), so that stopping now loses nothing in flight
    wait_for(lambda: get_models(client, "servoid/uav1/pitch/model").get("servoid/uav1/pitch/model", {})
             .get("window", {}).get("end") == pytest.approx(50.0), what="the client to get the 50 s pitch model")
    assert not any("forged" in body for _, body in models_seen.got)
    assert driver_reads.got == []  # the driver's subscriber on models was never served either
    bodies = [r.ok.payload.to_string() for r in client.get("servoid/*/*/model", timeout=5.0) if r.ok is not None]
    assert len(bodies) == 2 and not any("forged" in b for b in bodies)
    assert set(get_models(client)) == {"servoid/uav1/roll/model", "servoid/uav1/pitch/model"}
    forger.undeclare()

    assert hub.stop() == 0
    # exactly the driver's batches were identified (20 + 20); the client's 20 never arrived
    assert re.search(r"stopped: 40 batches, 4 models, 0 decode errors", hub.stdout), hub.stdout


def test_a_driver_may_publish_only_under_its_own_vehicle(bus):
    """``driver-uav1`` cannot put on uav2's keys, alone or bundled: no reset of uav2's stream (another shape and rate
    would make a new stream under that name), no batch of it counted by the service."""
    hub = bus.hub("hub.json5")
    uav1 = bus.open("driver.json5")
    uav2 = bus.open("driver.json5", **{"transport/auth/usrpwd/user": "driver-uav2",
                                       "transport/auth/usrpwd/password": "change-me-uav2"})
    client = bus.open("client.json5")
    publish(uav2, stream("uav2", "roll", seed=3))
    wait_for(lambda: get_models(client, "servoid/uav2/roll/model").get("servoid/uav2/roll/model", {})
             .get("window", {}).get("end") == pytest.approx(50.0), what="uav2's 50 s model")
    before = get_models(client, "servoid/uav2/roll/model")["servoid/uav2/roll/model"]

    # uav1's login puts a different shape under uav2's name, then a legitimate stream of its own
    rng = np.random.default_rng(0)
    t = 60_000_000 + np.arange(100, dtype=np.int64) * 1000
    forged = SampleBatch.of("uav2", "roll", 7, 0, 1000.0, t, rng.standard_normal(100),
                            rng.standard_normal((100, 2)), rng.standard_normal((100, 2)))
    for _ in range(5):
        uav1.put(samples_key("uav2", "roll"), forged.encode())
        uav1.put(bundle_key("uav2"), encode_bundle([forged]))  # uav2's bundle key: denied like its stream keys
    uav1.put(bundle_key("uav1"), encode_bundle([forged]))  # its own bundle key: delivered, the batch refused
    # barrier: uav1's own stream, bundled, after the forged puts on the same link
    pub = uav1.declare_publisher(bundle_key("uav1"), congestion_control=zenoh.CongestionControl.BLOCK)
    wait_for(lambda: pub.matching_status.matching, what="the service's subscriber on uav1's bundles")
    for batch in stream("uav1", "roll", seed=4):
        pub.put(encode_bundle([batch]))
    wait_for(lambda: get_models(client, "servoid/uav1/roll/model").get("servoid/uav1/roll/model", {})
             .get("window", {}).get("end") == pytest.approx(50.0), what="uav1's own 50 s model")

    after = get_models(client, "servoid/uav2/roll/model")["servoid/uav2/roll/model"]
    assert after == before  # uav2's stream was not reset nor touched
    assert hub.stop() == 0
    # exactly the two legitimate streams (20 + 20 batches); the 10 forged puts never arrived, the forged batch
    # inside uav1's own bundle is one decode error
    assert re.search(r"stopped: 40 batches, 4 models, 1 decode errors", hub.stdout), hub.stdout


@pytest.mark.parametrize("login", [{"transport/auth/usrpwd/password": "wrong"},
                                   {"transport/auth/usrpwd/user": "mallory"},
                                   {"transport/auth/usrpwd": {}}], ids=["wrong-password", "unknown-user", "none"])
def test_bad_or_missing_credentials_cannot_connect(bus, login):
    bus.hub("hub.json5")
    bus.open("client.json5")  # the right credentials do
    with pytest.raises(zenoh.ZError, match="Unable to connect"):
        bus.open("client.json5", **login)


def make_certs(out: Path) -> Path:
    """A CA and a hub certificate it signs (SAN DNS:localhost, IP:127.0.0.1), and an unrelated CA."""
    out.mkdir()

    def openssl(*args: str) -> None:
        subprocess.run(["openssl", *args], cwd=out, check=True, capture_output=True, timeout=TIMEOUT_S)

    ec = ["-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes"]
    for ca in ("ca", "other-ca"):
        openssl("req", "-x509", *ec, "-keyout", f"{ca}.key", "-out", f"{ca}.pem", "-days", "2",
                "-subj", f"/CN=servoid test {ca}")
    openssl("req", *ec, "-keyout", "hub.key", "-out", "hub.csr", "-subj", "/CN=localhost")
    (out / "san.ext").write_text("subjectAltName=DNS:localhost,IP:127.0.0.1\n")
    openssl("x509", "-req", "-in", "hub.csr", "-CA", "ca.pem", "-CAkey", "ca.key", "-CAcreateserial",
            "-out", "hub.pem", "-days", "2", "-extfile", "san.ext")
    return out


@pytest.mark.skipif(shutil.which("openssl") is None, reason="needs the openssl CLI to make certificates")
def test_tls_hub_accepts_clients_trusting_its_ca_only(bus, tmp_path):
    bus.certs = make_certs(tmp_path / "certs")
    bus.hub("hub-tls.json5")
    driver, client = bus.open("driver-tls.json5"), bus.open("client-tls.json5")
    publish(driver, stream("uav1", "roll", seed=1))
    wait_for(lambda: "servoid/uav1/roll/model" in get_models(client), what="a model over TLS")

    with pytest.raises(zenoh.ZError, match="Unable to connect"):  # no CA: the system roots don't know ours
        bus.open("client-tls.json5", **{"transport/link/tls/root_ca_certificate": None})
    with pytest.raises(zenoh.ZError, match="Unable to connect"):  # another CA
        bus.open("client-tls.json5", **{"transport/link/tls/root_ca_certificate": str(bus.certs / "other-ca.pem")})
    with pytest.raises(zenoh.ZError, match="Unable to connect"):  # plain TCP to the TLS port
        bus.open("client.json5")
    with pytest.raises(zenoh.ZError, match="Unable to connect"):  # TLS still needs the login
        bus.open("client-tls.json5", **{"transport/auth/usrpwd/password": "wrong"})
