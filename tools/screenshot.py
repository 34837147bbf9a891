"""Render a rerun recording in the real rerun viewer, headless, and save what it shows as a PNG.

    python tools/screenshot.py RECORDING.rrd --out shot.png [--size 1600x1000]
    python tools/screenshot.py --demo --out-dir docs/figures      # run `servoid demo` first, then shoot

The viewer is rerun's own native viewer (``rerun --headless``: an offscreen window, no X server),
rendering with Mesa's software Vulkan driver (lavapipe); the script installs ``mesa-vulkan-drivers``
with apt-get when no Vulkan driver is present and it may (root on Debian or Ubuntu). It listens
on 127.0.0.1 only; the script opens the file through the viewer's gRPC API, waits until two
screenshots a few seconds apart are identical (the recording has streamed in) and saves the last.
rerun's analytics are off.
"""

from __future__ import annotations

import argparse
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("CI", "1")
os.environ.setdefault("TELEMETRY_ENABLED", "false")

VULKAN_ICD = Path("/usr/share/vulkan/icd.d")
PACKAGES = ("mesa-vulkan-drivers",)


def ensure_vulkan() -> None:
    """A Vulkan driver (software is fine), installed with apt-get if absent and possible."""
    if VULKAN_ICD.is_dir() and any(VULKAN_ICD.glob("*.json")):
        return
    if shutil.which("apt-get") is None or os.geteuid() != 0:
        raise SystemExit(f"screenshot: needs a Vulkan driver, e.g. Debian's {' '.join(PACKAGES)}; install it")
    print(f"screenshot: installing {' '.join(PACKAGES)} …", file=sys.stderr, flush=True)
    env = dict(os.environ, DEBIAN_FRONTEND="noninteractive")
    subprocess.run(["apt-get", "update", "-qq"], check=True, env=env)
    subprocess.run(["apt-get", "install", "-y", "-qq", *PACKAGES], check=True, env=env)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _connect(port: int, viewer: subprocess.Popen, timeout_s: float = 30.0):
    import rerun.experimental as rx

    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if viewer.poll() is not None:
            raise SystemExit(f"screenshot: the rerun viewer exited ({viewer.returncode})")
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=1.0):
                return rx.ViewerClient(f"rerun+http://127.0.0.1:{port}/proxy")
        except OSError:
            time.sleep(0.3)
    raise SystemExit("screenshot: the rerun viewer did not start listening")


def screenshot(recording: Path, out: Path, *, size: str = "1600x1000", wait_s: float = 120.0,
               settle_s: float = 4.0) -> Path:
    """Open ``recording`` in a headless rerun viewer and save its settled view to ``out``."""
    ensure_vulkan()
    port = _free_port()
    viewer = subprocess.Popen(["rerun", "--headless", "--bind", "127.0.0.1", "--port", str(port),
                               "--hide-welcome-screen", "--window-size", size],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        client = _connect(port, viewer)
        client.open(str(Path(recording).resolve()))
        deadline = time.monotonic() + wait_s
        last = client.take_screenshot()
        while time.monotonic() < deadline:
            time.sleep(settle_s)
            now = client.take_screenshot()
            if now == last:
                break
            last = now
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_bytes(last)
        return out
    finally:
        viewer.terminate()
        try:
            viewer.wait(10)
        except subprocess.TimeoutExpired:
            viewer.kill()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("recording", nargs="?", type=Path, help=".rrd file to render")
    p.add_argument("--out", type=Path, default=Path("screenshot.png"), help="PNG to write [screenshot.png]")
    p.add_argument("--demo", action="store_true", help="run servoid demo (MAVLink, then CAN) and render each recording")
    p.add_argument("--out-dir", type=Path, default=Path("."), help="with --demo: where the PNGs go [.]")
    p.add_argument("--size", default="1600x1000", help="viewer window size [1600x1000]")
    p.add_argument("--wait", type=float, default=120.0, help="longest wait for the data to stream in [120 s]")
    a = p.parse_args(argv)
    if a.demo:
        with tempfile.TemporaryDirectory(prefix="servoid-shot-") as tmp:
            for source in ("mavlink", "can"):
                rrd = Path(tmp) / f"demo-{source}.rrd"
                subprocess.run([sys.executable, "-m", "servoid.cli", "demo", "--source", source, "--rrd", str(rrd)],
                               check=False)
                print(f"screenshot: {screenshot(rrd, a.out_dir / f'demo-{source}.png', size=a.size, wait_s=a.wait)}")
        return 0
    if a.recording is None or not a.recording.is_file():
        p.error("give a .rrd recording, or --demo")
    print(f"screenshot: {screenshot(a.recording, a.out, size=a.size, wait_s=a.wait)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
