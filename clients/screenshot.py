"""`hrm screenshot OUT.png`: the Rerun web viewer in headless Chromium, saved as a PNG.

Two sources:

- live (default): starts `python -m service --rerun serve=...` on free loopback ports,
  publishes a simulated robot (`--trajectory`, as `hrm sim`) or a recording with its
  tracker (`--replay REC.csv`, as `hrm replay`) at `--rate` Hz, and shoots the web viewer
  of the service's gRPC server once the stream has ended and the view has settled;
- `--rrd FILE.rrd`: serves a saved file with `rerun --serve-web` (e.g. the output of
  `hrm diagnose --rerun`) and shoots that.

The browser is Chromium driven by Playwright (`pip install playwright`; the browser is
Debian's `chromium` package at `--chromium`, default /usr/bin/chromium), drawing with its
software rasteriser (SwiftShader).  On 2 cores the viewer takes ~30-45 s to load and draw.
The shot is taken when two successive frames, `--poll` s apart, are nearly the same and
the page is not blank; it fails after `--timeout` s.
"""

from __future__ import annotations

import argparse
import io
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from urllib.parse import quote

import numpy as np

from service import schema
from service.config import ZenohOptions
from solver.params import RobotParams

CHROMIUM = "/usr/bin/chromium"
#: SwiftShader: WebGL without a GPU
CHROMIUM_ARGS = ("--no-sandbox", "--enable-unsafe-swiftshader", "--use-angle=swiftshader")
#: a frame is "settled" when its mean absolute difference from the previous one is below
#: this (0-255 grey levels), and "drawn" when its grey-level standard deviation is above
SETTLED_DIFF, DRAWN_STD = 0.5, 12.0
ROOT = Path(__file__).resolve().parents[1]


@dataclass
class Shot:
    """A saved screenshot: path, pixels (H, W, 3) uint8, seconds from page open to the shot."""

    path: Path
    pixels: np.ndarray
    seconds: float


def missing_browser(chromium: str = CHROMIUM) -> str | None:
    """Why a screenshot cannot be taken here (no Playwright, no Chromium), or None."""
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError:
        return "playwright is not installed (pip install playwright)"
    if not Path(chromium).exists() and shutil.which(chromium) is None:
        return f"no Chromium at {chromium} (Debian: apt-get install chromium)"
    return None


def decode_png(data: bytes) -> np.ndarray:
    """RGB pixels (H, W, 3) uint8 of a PNG."""
    from PIL import Image

    return np.asarray(Image.open(io.BytesIO(data)).convert("RGB"))


def save_png(pixels: np.ndarray, path: Path, colours: int = 256) -> None:
    """Save RGB pixels as a palette PNG of at most `colours` colours (a UI screenshot stays
    legible and gets several times smaller)."""
    from PIL import Image

    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(pixels).quantize(colours, method=Image.Quantize.MEDIANCUT).save(path, optimize=True)


def shoot(url: str, out: Path, size: tuple[int, int] = (1280, 720), timeout: float = 90.0,
          poll: float = 3.0, chromium: str = CHROMIUM) -> Shot:
    """Open `url` in headless Chromium (dark theme), wait until the page is drawn and two
    frames `poll` s apart agree, save the last frame to `out`."""
    why = missing_browser(chromium)
    if why:
        raise RuntimeError(f"cannot take a screenshot: {why}")
    from playwright.sync_api import Error as PlaywrightError
    from playwright.sync_api import sync_playwright

    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=chromium, args=list(CHROMIUM_ARGS))
        try:
            page = browser.new_page(viewport={"width": size[0], "height": size[1]}, color_scheme="dark")
            t0 = time.monotonic()
            page.goto(url)
            last: np.ndarray | None = None
            frame = None
            while True:
                time.sleep(poll)
                left = timeout - (time.monotonic() - t0)
                try:  # a page busy loading may not give a frame in time: try again
                    frame = decode_png(page.screenshot(timeout=1e3 * max(left, 1.0)))
                except PlaywrightError:
                    frame = None
                if frame is not None:
                    grey = frame.mean(axis=2)
                    diff = np.inf if last is None else float(np.abs(grey - last).mean())
                    print(f"\rscreenshot: {time.monotonic() - t0:4.0f} s, frame change {diff:5.2f}, "
                          f"contrast {grey.std():5.1f}", end="", file=sys.stderr, flush=True)
                    if diff < SETTLED_DIFF and grey.std() > DRAWN_STD:
                        print(file=sys.stderr)
                        break
                    last = grey
                if time.monotonic() - t0 > timeout:
                    if frame is not None:
                        save_png(frame, out)
                    raise TimeoutError(f"the viewer at {url} did not settle in {timeout:g} s"
                                       + (f" (last frame saved to {out})" if frame is not None else ""))
        finally:
            browser.close()
    save_png(frame, out)
    return Shot(out, frame, time.monotonic() - t0)


def free_port() -> int:
    """A TCP port that was free a moment ago."""
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def viewer_url(grpc_port: int, web_port: int) -> str:
    """The web viewer's address for the gRPC server on `grpc_port`."""
    return f"http://127.0.0.1:{web_port}/?url={quote(f'rerun+http://127.0.0.1:{grpc_port}/proxy', safe=':/')}"


def wait_for_line(proc: subprocess.Popen, pattern: str, timeout: float) -> str:
    """The first line of `proc`'s stdout matching `pattern` (its output otherwise)."""
    deadline, seen = time.monotonic() + timeout, []
    assert proc.stdout is not None
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if not line:
            if proc.poll() is not None:
                break
            continue
        seen.append(line)
        if re.search(pattern, line):
            return line
    raise RuntimeError(f"{proc.args[:3]} did not print {pattern!r}:\n{''.join(seen)}")


def stop(proc: subprocess.Popen, timeout: float = 20.0, group: bool = False) -> None:
    """SIGTERM, then SIGKILL if it hangs; to its whole process group if `group` (a process
    started with `start_new_session`, such as the `rerun` wrapper and the viewer it runs)."""
    def send(sig: int) -> None:
        try:
            os.killpg(proc.pid, sig) if group else proc.send_signal(sig)
        except ProcessLookupError:
            pass

    if group or proc.poll() is None:
        send(signal.SIGTERM)
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            send(signal.SIGKILL)
            proc.wait(timeout)


def publish(endpoint: str, robot: str, rate: float, trajectory_name: str, recording: Path | None,
            duration: float | None) -> int:
    """Publish a simulated trajectory, or a recording with its measured tip and markers, to
    the service at `endpoint` at `rate` Hz (after it answers); the commands sent."""
    from clients.bench_latency import wait_for_service
    from clients.recording import read_recording
    from clients.replay import replay
    from clients.sim import RobotPublisher, publish_trajectory, trajectory

    with ZenohOptions(mode="peer", connect=(endpoint,)).open() as session:
        wait_for_service(session, schema.Keys(robot))
        pub = RobotPublisher(session, robot)
        time.sleep(0.2)
        try:
            if recording is not None:
                return replay(pub, read_recording(recording), rate=rate)
            return publish_trajectory(pub, RobotParams(), trajectory(trajectory_name, rate, duration), rate)
        finally:
            pub.undeclare()


def shoot_live(out: Path, trajectory_name: str = "circle", recording: Path | None = None,
               rate: float = 200.0, duration: float | None = None, **shot: Any) -> Shot:
    """Screenshot of `hrm serve --rerun serve=...` fed by `publish` (see the module doc)."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    grpc_port, web_port = free_port(), free_port()
    robot = "screenshot"
    cmd = [sys.executable, "-m", "service", "--listen", endpoint, "--robot", robot,
           "--rerun", f"serve={grpc_port},{web_port}"]
    svc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        wait_for_line(svc, r"rerun: open ", 60.0)
        threading.Thread(target=lambda: svc.stdout.read(), daemon=True).start()  # drain its output
        publish(endpoint, robot, rate, trajectory_name, recording, duration)
        time.sleep(0.5)  # the logger's last draw
        return shoot(viewer_url(grpc_port, web_port), out, **shot)
    finally:
        stop(svc)


def shoot_rrd(out: Path, rrd: Path, **shot: Any) -> Shot:
    """Screenshot of a saved Rerun file served by `rerun --serve-web`."""
    if not rrd.exists():
        raise FileNotFoundError(f"no such Rerun file: {rrd}")
    grpc_port, web_port = free_port(), free_port()
    rerun = shutil.which("rerun", path=os.path.dirname(sys.executable)) or "rerun"
    with tempfile.TemporaryFile("w+") as log:
        viewer = subprocess.Popen([rerun, "--serve-web", "--port", str(grpc_port), "--web-viewer-port",
                                   str(web_port), str(rrd)], stdout=log, stderr=subprocess.STDOUT,
                                  start_new_session=True)
        try:
            return shoot(viewer_url(grpc_port, web_port), out, **shot)
        except Exception:
            log.seek(0)
            print(log.read(), file=sys.stderr)
            raise
        finally:
            stop(viewer, group=True)


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("screenshot", help="the Rerun web viewer in headless Chromium, as a PNG",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("out", help="PNG to write")
    src = p.add_mutually_exclusive_group()
    src.add_argument("--rrd", type=Path, help="shoot this saved Rerun file instead of a live service")
    src.add_argument("--replay", type=Path, metavar="REC.csv",
                     help="live: publish this recording (SPEC §6 CSV) with its tracker")
    src.add_argument("--trajectory", default="circle",
                     choices=("pan", "tilt", "diagonal", "circle", "loads", "demo"),
                     help="live: publish this simulated trajectory (default: %(default)s)")
    p.add_argument("--rate", type=float, default=200.0, metavar="HZ",
                   help="live: command rate (default: %(default)s)")
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help="live: length of the trajectory (default: its own)")
    p.add_argument("--size", default="1280x720", metavar="WxH", help="viewport (default: %(default)s)")
    p.add_argument("--timeout", type=float, default=120.0, metavar="S",
                   help="give up after this long (default: %(default)s)")
    p.add_argument("--poll", type=float, default=3.0, metavar="S",
                   help="interval between the frames compared (default: %(default)s)")
    p.add_argument("--chromium", default=CHROMIUM, help="Chromium executable (default: %(default)s)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    m = re.fullmatch(r"(\d+)x(\d+)", args.size)
    if not m:
        raise ValueError(f"bad --size {args.size!r}: use WIDTHxHEIGHT, e.g. 1280x720")
    why = missing_browser(args.chromium)
    if why:
        raise ValueError(f"cannot take a screenshot: {why}")
    shot = {"size": (int(m[1]), int(m[2])), "timeout": args.timeout, "poll": args.poll,
            "chromium": args.chromium}
    out = Path(args.out)
    if args.rrd is not None:
        res = shoot_rrd(out, args.rrd, **shot)
    else:
        res = shoot_live(out, args.trajectory, args.replay, args.rate, args.duration, **shot)
    print(f"wrote {res.path} ({res.path.stat().st_size // 1024} KiB) after {res.seconds:.0f} s")
    return 0
