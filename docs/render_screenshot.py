"""Render an ``xtrack viz`` recording (.rrd) to a PNG headlessly, for the docs.

    python docs/render_screenshot.py viz.rrd [--out docs/img/demo.png] [--size 1400x800] [--track ID]

It starts ``rerun --headless --renderer vulkan --window-size WxH`` (the ``rerun`` executable of this
Python environment, rerun-sdk 0.41), opens the file in it over gRPC, puts the time cursor on the first
scenario's t0 and saves the screenshot (see :func:`render` for why not the one-shot
``rerun X.rrd --screenshot-to PNG``). The recording's own blueprint (scene beside per-target plots) is
what the screenshot shows.

Requirements: no display and no GPU are needed, but the viewer needs a Vulkan driver. On Debian/Ubuntu
install Mesa's software rasteriser (lavapipe) and the Vulkan loader, as root::

    apt-get update && apt-get install -y mesa-vulkan-drivers libvulkan1

Without them the viewer panics with "Failed to get render context"; this script checks for the two
packages first (``dpkg-query``, or the lavapipe ICD file on non-dpkg systems) and prints that command
instead. Exit codes: 0 written, 2 bad input / missing requirements, 1 the viewer failed.
"""

from __future__ import annotations

import argparse
import glob
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

PACKAGES = ("mesa-vulkan-drivers", "libvulkan1")
INSTALL_HINT = "apt-get update && apt-get install -y mesa-vulkan-drivers libvulkan1"
# Where Debian's lavapipe puts its Vulkan ICD manifest; used when dpkg is unavailable.
LVP_ICD_GLOBS = ("/usr/share/vulkan/icd.d/lvp_icd*.json", "/etc/vulkan/icd.d/lvp_icd*.json")


def missing_packages() -> list[str]:
    """Names of the required Debian packages that are not installed (empty list: all present)."""
    if shutil.which("dpkg-query"):
        missing = []
        for pkg in PACKAGES:
            r = subprocess.run(["dpkg-query", "-W", "-f=${Status}", pkg], capture_output=True, text=True)
            if r.returncode != 0 or "install ok installed" not in r.stdout:
                missing.append(pkg)
        return missing
    have_icd = any(glob.glob(g) for g in LVP_ICD_GLOBS)
    return [] if have_icd else list(PACKAGES)


def rerun_executable() -> str | None:
    here = Path(sys.executable).with_name("rerun")
    return str(here) if here.is_file() else shutil.which("rerun")


def first_scenario_frame(rrd: Path, track: int | None = None) -> int | None:
    """The first t0 frame of the recording (the first ``/notes/...`` row; of ``/notes/{track}`` when a track
    is given), to put the time cursor on."""
    from rerun.chunk import RrdReader

    frames = []
    prefix = "/notes/" if track is None else f"/notes/{track}"
    for c in RrdReader(str(rrd)).stream().collect().stream():
        if c.entity_path == prefix or (track is None and c.entity_path.startswith(prefix)):
            rb = c.to_record_batch()
            if "frame" in rb.schema.names:
                frames += [int(f) for f in rb.column("frame").to_pylist()]
    return min(frames) if frames else None


def _stop(proc: subprocess.Popen) -> None:
    """Stop the viewer and anything it started (its whole process group), waiting for it to exit."""
    for sig in (signal.SIGTERM, signal.SIGKILL):
        try:
            os.killpg(proc.pid, sig)
        except ProcessLookupError:
            return
        try:
            proc.wait(timeout=10)
            return
        except subprocess.TimeoutExpired:
            continue


def _port_free(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        return s.connect_ex(("127.0.0.1", port)) != 0


#: the viewer's command that shows / hides its top panel (the menu bar with the "Software rasterizer" and
#: "Docker" badges of a headless software-rendered viewer; the recording's tabs are below it and stay)
TOGGLE_TOP_PANEL = "ui.toggle_top_panel"


def hide_badges(viewer) -> bool:
    """Hide the viewer's top panel, where it has the command (False: left as it is)."""
    try:
        if not any(c.id == TOGGLE_TOP_PANEL for c in viewer.list_commands([TOGGLE_TOP_PANEL])):
            return False
        viewer.run_command(TOGGLE_TOP_PANEL)
    except Exception:  # an older viewer without commands: the badges stay
        return False
    time.sleep(1.5)  # the layout settles over a few frames
    return True


def select_tab(viewer, name: str) -> bool:
    """Make the top-level tab named ``name`` (e.g. "track 6") the active one: the recording's blueprint as
    the viewer holds it, with the root container's ``active_tab`` changed. False when there is no such tab."""
    bp = viewer.get_blueprint()
    parts = bp.blueprint
    root = f"/container/{parts['/viewport']['ViewportBlueprint']['root_container']}"
    tabs = parts[root]["ContainerBlueprint"]
    for child in tabs.get("contents", []):
        if parts.get(child, {}).get("ContainerBlueprint", {}).get("display_name") == name:
            tabs["active_tab"] = child
            viewer.set_blueprint(parts, store_id=bp.store_id)
            time.sleep(1.0)
            return True
    return False


def render(rrd: Path, png: Path, size: str = "1400x800", timeout_s: float = 120.0, frame: int | None = None,
           settle_s: float = 3.0, port: int = 9877, hide_top_panel: bool = True, track: int | None = None) -> Path:
    """Render ``rrd`` to ``png`` (written atomically) at source frame ``frame`` (default: first scenario's t0).

    Starts ``rerun --headless --renderer vulkan --window-size WxH --port P`` and drives it over gRPC
    (``rerun.experimental.ViewerClient``): open the file, wait ``settle_s`` for it to load, move the time
    cursor, save the screenshot; with ``hide_top_panel`` the menu bar and its badges are hidden first
    (:func:`hide_badges`); with ``track`` its tab is shown (:func:`select_tab`), at its first t0. Why not ``rerun X.rrd --screenshot-to``: in rerun 0.41 that one-shot mode
    shoots before a recording of more than a few hundred chunks has loaded ("Data source finished without
    loading a recording"), and it leaves the cursor at the end, where every overlay is cleared.
    """
    from rerun.experimental import ViewerClient

    exe = rerun_executable()
    if exe is None:
        raise RuntimeError("the `rerun` executable was not found (install rerun-sdk 0.41 into this environment)")
    rrd, png = rrd.resolve(), png.resolve()
    png.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(prefix=f".{png.stem}.", suffix=".png", dir=png.parent)
    os.close(fd)
    tmp = Path(tmp_name)
    tmp.unlink()  # the viewer creates the file itself; an existing empty file must not pass as success
    frame = first_scenario_frame(rrd, track) if frame is None else frame
    if not _port_free(port):
        # Connecting to some other viewer would screenshot *its* state: refuse instead.
        raise RuntimeError(f"port {port} is already in use (another viewer?); pass --port")
    cmd = [exe, "--headless", "--renderer", "vulkan", "--window-size", size, "--port", str(port),
           "--hide-welcome-screen"]
    # A private data/config dir: the viewer would otherwise restore a blueprint it persisted for the same
    # application id from an earlier session, instead of the recording's default blueprint.
    home = tempfile.mkdtemp(prefix="rerun-shot-")
    env = {**os.environ, "XDG_DATA_HOME": home, "XDG_CONFIG_HOME": home, "XDG_CACHE_HOME": home,
           "XDG_RUNTIME_DIR": home}
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=env,
                            start_new_session=True)  # own process group: `rerun` may be a launcher + child
    deadline = time.monotonic() + timeout_s
    try:
        viewer = None
        while viewer is None:
            if proc.poll() is not None:
                tail = (proc.stderr.read() if proc.stderr else "").strip().splitlines()[-3:]
                raise RuntimeError(f"rerun exited {proc.returncode}: " + " | ".join(tail))
            if time.monotonic() > deadline:
                raise RuntimeError(f"the headless viewer did not start within {timeout_s:.0f} s")
            try:
                viewer = ViewerClient.connect(f"rerun+http://127.0.0.1:{port}/proxy")
                viewer.get_state()
            except Exception:  # not listening yet
                viewer = None
                time.sleep(0.5)
        viewer.open(str(rrd))
        time.sleep(settle_s)  # open() returns before the data has loaded and painted
        if hide_top_panel:
            hide_badges(viewer)
        if track is not None and not select_tab(viewer, f"track {track}"):
            raise RuntimeError(f"the recording has no tab 'track {track}'")
        if frame is not None:
            viewer.set_time("frame", sequence=int(frame), play_state="paused")
            time.sleep(1.0)
        viewer.save_screenshot(str(tmp))
        for _ in range(20):  # the file appears asynchronously
            if tmp.is_file() and tmp.stat().st_size:
                break
            time.sleep(0.25)
        if not tmp.is_file() or tmp.stat().st_size == 0:
            raise RuntimeError("the viewer wrote no screenshot")
        os.replace(tmp, png)
    finally:
        _stop(proc)
        tmp.unlink(missing_ok=True)
        shutil.rmtree(home, ignore_errors=True)
    return png


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("rrd", type=Path, help="recording written by `xtrack viz`")
    ap.add_argument("--out", type=Path, default=Path("docs/img/demo.png"), help="PNG to write")
    ap.add_argument("--size", default="1400x800", help="window size WxH in pixels")
    ap.add_argument("--timeout", type=float, default=120.0, help="seconds to wait for the viewer to start")
    ap.add_argument("--frame", type=int, default=None, help="source frame to show (default: first scenario t0)")
    ap.add_argument("--settle", type=float, default=3.0, help="seconds to let the recording load")
    ap.add_argument("--port", type=int, default=9877, help="gRPC port of the headless viewer")
    ap.add_argument("--track", type=int, default=None, help="show this target's tab (default: the first tab)")
    ap.add_argument("--keep-top-panel", action="store_true",
                    help="keep the viewer's menu bar (and its 'Software rasterizer' badge) in the picture")
    a = ap.parse_args(argv)
    if not a.rrd.is_file():
        print(f"error: {a.rrd}: file not found", file=sys.stderr)
        return 2
    missing = missing_packages()
    if missing:
        print(f"error: Vulkan software rendering needs the package(s) {', '.join(missing)}; "
              f"install them (as root) with: {INSTALL_HINT}", file=sys.stderr)
        return 2
    try:
        render(a.rrd, a.out, a.size, a.timeout, a.frame, a.settle, a.port, hide_top_panel=not a.keep_top_panel,
               track=a.track)
    except RuntimeError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    print(f"wrote {a.out} ({a.out.stat().st_size} bytes)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
