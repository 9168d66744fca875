"""The vqff-lerf viewer as a user sees it: train, start the viewer (loopback only), type a prompt, screenshot.

1. Trains vqff-lerf as ``ns-vqff demo`` does by default (``vqff_ns.recipes.demo``): the synthetic room written
   without features, vqff-lerf-tiny (room settings) learning the CLIP pyramid of the images encoded by the shipped
   world CLIP, so the viewer embeds typed prompts with that same CLIP. ``--load-config`` views a run instead (e.g.
   ``demo/outputs/.../config.yml`` of ``ns-vqff demo``).
2. Loads the run from its checkpoint and starts nerfstudio's viewer on 127.0.0.1.
3. Drives headless Chromium over the DevTools protocol: opens the viewer, moves the view to a training camera,
   hides the training cameras, types the prompt into the "Relevancy prompt" box, picks the ``relevancy`` output
   (or ``relevancy_composited``), and saves a screenshot once a full-resolution render of it has arrived.
4. With ``--relevancy-out``, also saves that render's relevancy as the viewer sent it, cropped to the training
   camera's frame (``relevancy`` [H, W], ``frame_name``) and whole (``relevancy_full``, the browser's aspect; an
   .npz), to score against ground truth (``tests/test_demo.py``).
5. With ``--points-vqff``, after the screenshot: types that file into the "3D points VQ-FF" box, checks "Show 3D
   points", waits for the prompt's point cloud, unchecks it and waits for its removal (the count drawn goes into
   the .npz as ``points_drawn``).

    python benchmarks/viewer_screenshot.py --prompt cat --output docs/images/vqff_lerf_viewer.png

Needs Chromium (Debian: ``apt-get install -y chromium``). Nothing leaves the machine.
"""

from __future__ import annotations

import argparse
import base64
import itertools
import json
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import threading
import time
import traceback
import urllib.request
from pathlib import Path

import numpy as np
import torch


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# ----------------------------------------------------------------------------------------------------------------------
# Scene and training
# ----------------------------------------------------------------------------------------------------------------------


def train(work_dir: Path, iterations: int, num_frames: int) -> Path:
    """The demo's default run (world-CLIP pyramid teacher, no features in the scene); returns its config.yml."""
    from vqff_ns.recipes.grounding import GroundingConfig, room_scene, world_clip_trainer_config
    from vqff_ns.recipes.pipeline import write_scene
    from vqff_ns.recipes.training import train as train_run

    config = GroundingConfig(num_frames=num_frames, iterations=iterations)
    scene_dir = write_scene(room_scene(config), work_dir / "scene", None, write_features=False, overwrite=True)
    device = "cuda" if torch.cuda.is_available() else "cpu"
    return train_run(world_clip_trainer_config(scene_dir, work_dir / "outputs", config, device))


# ----------------------------------------------------------------------------------------------------------------------
# Viewer
# ----------------------------------------------------------------------------------------------------------------------


def start_viewer(config_path: Path, port: int, scales: int | None = None):
    """Loads the run and starts nerfstudio's viewer on 127.0.0.1:port; returns (viewer, pipeline). ``scales``: the
    number of scales the model computes relevancy at on each render (None: the run's ``num_feature_scales``)."""
    import nerfstudio.configs.base_config  # noqa: F401 - before nerfstudio's writer, which cannot be imported first
    from nerfstudio.utils import writer
    from nerfstudio.viewer.viewer import Viewer

    from vqff_ns.models.lerf import VQFFLerfModelConfig
    from vqff_ns.runs import load_run

    run = load_run(config_path, test_mode="test", expect_model=VQFFLerfModelConfig)
    config, pipeline = run.config, run.pipeline
    if scales is not None:
        pipeline.model.config.num_feature_scales = scales
    config.viewer.websocket_host = "127.0.0.1"
    config.viewer.websocket_port = port
    config.logging.local_writer.enable = False
    writer.setup_local_writer(config.logging, max_iter=config.max_num_iterations)
    viewer = Viewer(
        config.viewer,
        log_filename=config.get_base_dir() / config.viewer.relative_log_filename,
        datapath=pipeline.datamanager.get_datapath(),
        pipeline=pipeline,
        train_lock=threading.Lock(),
    )
    viewer.init_scene(
        train_dataset=pipeline.datamanager.train_dataset,
        train_state="completed",
        eval_dataset=pipeline.datamanager.eval_dataset,
    )
    viewer.update_scene(step=config.max_num_iterations)
    return viewer, pipeline


def move_clients_to_camera(viewer, camera) -> int:
    """Puts every connected browser's view at a training camera (as clicking its frustum does)."""
    import viser.transforms as vtf
    from nerfstudio.viewer.viewer import VISER_NERFSTUDIO_SCALE_RATIO

    c2w = camera.camera_to_worlds[0].cpu().numpy()
    rotation = vtf.SO3.from_matrix(c2w[:3, :3]) @ vtf.SO3.from_x_radians(np.pi)
    clients = list(viewer.viser_server.get_clients().values())
    for client in clients:
        with client.atomic():
            client.camera.fov = float(2 * np.arctan(float(camera.cy[0, 0]) / float(camera.fy[0, 0])))
            client.camera.wxyz = rotation.wxyz
            client.camera.position = c2w[:3, 3] * VISER_NERFSTUDIO_SCALE_RATIO
    return len(clients)


# ----------------------------------------------------------------------------------------------------------------------
# Chromium over the DevTools protocol
# ----------------------------------------------------------------------------------------------------------------------


def find_chromium() -> str:
    """The Chromium executable on PATH.

    Raises:
        FileNotFoundError: none is installed.
    """
    exe = shutil.which("chromium") or shutil.which("chromium-browser") or shutil.which("google-chrome")
    if exe is None:
        raise FileNotFoundError("Chromium not found; install it (Debian: apt-get install -y chromium)")
    return exe


def _die_with_parent() -> None:
    """In the browser's process before it starts: on Linux, ask for SIGTERM when this script dies, so a killed run
    (a test's timeout) leaves no headless Chromium rendering on."""
    if sys.platform.startswith("linux"):
        import ctypes
        import signal

        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG


class Browser:
    """Headless Chromium driven through the DevTools protocol (no Selenium/Playwright needed)."""

    def __init__(self, width: int, height: int) -> None:
        from websockets.sync.client import connect

        exe = find_chromium()
        self.profile = tempfile.mkdtemp(prefix="vqff-chromium-")
        port = free_port()
        # Headless without a sandbox or GPU (CI runs as root in a container); viser's WebGL renders on SwiftShader
        # (Chromium's CPU rasterizer, which it no longer picks by itself). A fresh profile, and nothing fetched from
        # the network (QUIC, component updates, sync, background requests): only the loopback viewer is opened.
        self.process = subprocess.Popen(
            [
                exe, "--headless", "--no-sandbox", "--disable-gpu", "--use-angle=swiftshader",
                "--enable-unsafe-swiftshader", "--disable-quic", "--no-first-run", "--disable-background-networking",
                "--disable-component-update", "--disable-sync", f"--remote-debugging-port={port}",
                "--remote-debugging-address=127.0.0.1", f"--user-data-dir={self.profile}",
                f"--window-size={width},{height}", "about:blank",
            ],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            preexec_fn=_die_with_parent,
        )  # fmt: skip
        deadline = time.time() + 60
        while True:
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=2) as r:
                    pages = [t for t in json.loads(r.read()) if t["type"] == "page"]
                if pages:
                    break
            except OSError:
                pass
            if time.time() > deadline:
                raise TimeoutError("Chromium did not open its DevTools port")
            time.sleep(0.5)
        self.ws = connect(pages[0]["webSocketDebuggerUrl"], max_size=None, open_timeout=30)
        self.ids = itertools.count(1)
        self.call("Page.enable")
        self.call("Emulation.setDeviceMetricsOverride", width=width, height=height, deviceScaleFactor=1, mobile=False)

    def call(self, method: str, **params):
        msg_id = next(self.ids)
        self.ws.send(json.dumps({"id": msg_id, "method": method, "params": params}))
        while True:
            reply = json.loads(self.ws.recv(timeout=120))
            if reply.get("id") == msg_id:
                if "error" in reply:
                    raise RuntimeError(f"{method}: {reply['error']}")
                return reply.get("result", {})

    def js(self, expression: str):
        result = self.call("Runtime.evaluate", expression=expression, returnByValue=True, awaitPromise=True)
        if "exceptionDetails" in result:
            raise RuntimeError(f"JavaScript failed: {result['exceptionDetails']}")
        return result["result"].get("value")

    def wait_for(self, expression: str, timeout: float, what: str):
        deadline = time.time() + timeout
        while time.time() < deadline:
            value = self.js(expression)
            if value:
                return value
            time.sleep(0.5)
        raise TimeoutError(f"timed out waiting for {what}")

    def click(self, x: float, y: float) -> None:
        for kind in ("mousePressed", "mouseReleased"):
            self.call("Input.dispatchMouseEvent", type=kind, x=x, y=y, button="left", clickCount=1)

    def screenshot(self) -> bytes:
        return base64.b64decode(self.call("Page.captureScreenshot", format="png")["data"])

    def close(self) -> None:
        try:
            self.ws.close()
        finally:
            self.process.terminate()
            self.process.wait(timeout=30)
            shutil.rmtree(self.profile, ignore_errors=True)


# Centre of the input that belongs to the label with the given text (viser renders Mantine inputs).
_INPUT_CENTRE_JS = """
(() => {
  const label = [...document.querySelectorAll('label, p, span, div')].find(e =>
      e.childElementCount === 0 && e.textContent.trim() === %s);
  if (!label) return null;
  let box = label;
  for (let i = 0; i < 6 && box; i++, box = box.parentElement) {
    const input = box.querySelector('input, textarea');
    if (input) {
      input.scrollIntoView({block: 'center'});
      const r = input.getBoundingClientRect(); return [r.x + r.width / 2, r.y + r.height / 2];
    }
  }
  return null;
})()
"""

_OPTION_CENTRE_JS = """
(() => {
  const option = [...document.querySelectorAll('[role=option], .mantine-Select-option, .mantine-Combobox-option')]
      .find(e => e.textContent.trim() === %s);
  if (!option) return null;
  option.scrollIntoView({block: 'center'});
  const r = option.getBoundingClientRect(); return [r.x + r.width / 2, r.y + r.height / 2];
})()
"""

_BUTTON_CENTRE_JS = """
(() => {
  const button = [...document.querySelectorAll('button')].find(e => e.textContent.trim() === %s);
  if (!button) return null;
  button.scrollIntoView({block: 'center'});
  const r = button.getBoundingClientRect(); return [r.x + r.width / 2, r.y + r.height / 2];
})()
"""


def type_into(browser: Browser, label: str, text: str) -> None:
    """Types into the text box of that label as a user does: click the box, type, press Enter."""
    x, y = browser.js(_INPUT_CENTRE_JS % json.dumps(label))
    browser.click(x, y)
    browser.call("Input.insertText", text=text)
    typed = browser.js("document.activeElement && document.activeElement.value")
    print(f"typed {typed!r} into {label!r}", file=sys.stderr)
    for kind in ("keyDown", "keyUp"):
        browser.call("Input.dispatchKeyEvent", type=kind, key="Enter", code="Enter", windowsVirtualKeyCode=13)


def show_points(browser: Browser, model, vqff: Path, timeout: float) -> tuple[int, str]:
    """Types the VQ-FF's path into the "3D points VQ-FF" box, checks "Show 3D points" in the browser and waits for
    the point cloud (``vqff_ns.viewer.points``), then unchecks it and waits for its removal; returns the points drawn
    and the status line."""
    points = model.viewer_relevancy.points
    type_into(browser, "3D points VQ-FF", str(vqff))
    browser.click(*browser.js(_INPUT_CENTRE_JS % json.dumps("Show 3D points")))
    deadline = time.time() + timeout
    while not points.shown:
        if time.time() > deadline:
            raise TimeoutError(f"no 3D points were drawn: {points.status.value}")
        time.sleep(0.2)
    drawn, status = points.drawn_points, str(points.status.value)
    print(f"'Show 3D points': {status}", file=sys.stderr)
    browser.click(*browser.js(_INPUT_CENTRE_JS % json.dumps("Show 3D points")))
    while points.shown:
        if time.time() > deadline:
            raise TimeoutError("unchecking 'Show 3D points' did not remove the points")
        time.sleep(0.2)
    print("unchecked 'Show 3D points': the points are removed", file=sys.stderr)
    return drawn, status


def drive(
    browser: Browser, url: str, viewer, pipeline, prompt: str, option: str, output: Path, timeout: float
) -> np.ndarray:
    """Drives the viewer (see the module docstring) and writes the screenshot; returns the relevancy [H, W] of the
    full-resolution render in it, as the viewer rendered it (the client's aspect)."""
    model = pipeline.model
    browser.call("Page.navigate", url=url)
    browser.wait_for(_INPUT_CENTRE_JS % json.dumps("Relevancy prompt"), timeout, "the viewer's prompt box")
    print("the viewer page is up", file=sys.stderr)
    deadline = time.time() + timeout
    while not move_clients_to_camera(viewer, pipeline.datamanager.train_dataset.cameras[0:1]):
        if time.time() > deadline:
            raise TimeoutError("the browser never connected to the viewer")
        time.sleep(0.5)
    renders = track_renders(viewer)
    # The training camera's frustum (with its image) sits right in front of the view: hide the train cams.
    browser.click(*browser.wait_for(_BUTTON_CENTRE_JS % json.dumps("Hide Train Cams"), timeout, "Hide Train Cams"))
    while any(handle.visible for handle in viewer.camera_handles.values()):
        if time.time() > deadline:
            raise TimeoutError("the training cameras did not hide")
        time.sleep(0.2)
    print("moved the view to training camera 0 and hid the training cameras", file=sys.stderr)

    type_into(browser, "Relevancy prompt", prompt)
    deadline = time.time() + timeout
    while model.viewer_relevancy.prompt != prompt:  # vqff_ns.viewer.relevancy.RelevancyPrompt
        if time.time() > deadline:
            raise TimeoutError("the typed prompt never reached the model")
        time.sleep(0.2)
    print(f"prompt {prompt!r} reached the model", file=sys.stderr)

    # Wait for a render with the relevancy outputs, then pick one in the "Output type" dropdown.
    deadline = time.time() + timeout
    while True:
        x, y = browser.js(_INPUT_CENTRE_JS % json.dumps("Output type"))
        browser.click(x, y)
        time.sleep(0.5)
        centre = browser.js(_OPTION_CENTRE_JS % json.dumps(option))
        if centre:
            browser.click(*centre)
            break
        browser.click(x, y)  # close the list; the option appears after the first render with a prompt
        if time.time() > deadline:
            raise TimeoutError(f"the output {option!r} never appeared in the viewer")
        time.sleep(2.0)
    while viewer.control_panel.output_render != option:
        if time.time() > deadline:
            raise TimeoutError(f"the viewer did not switch to {option!r}")
        time.sleep(0.2)
    print(f"viewer shows {option!r}", file=sys.stderr)

    # The screenshot is taken once a full-resolution render of that output has reached the browser.
    sent_after = len(renders)
    while not any(output == option and state == "high" for output, state, _ in renders[sent_after:]):
        if time.time() > deadline:
            raise TimeoutError(f"no full-resolution render of {option!r} within the timeout")
        time.sleep(1.0)
    browser.js(_INPUT_CENTRE_JS % json.dumps("Relevancy prompt"))  # scroll the prompt box into view
    time.sleep(3.0)
    output.parent.mkdir(parents=True, exist_ok=True)
    output.write_bytes(browser.screenshot())
    print(f"wrote {output}", file=sys.stderr)
    high = [rel for out, state, rel in renders[sent_after:] if out == option and state == "high" and rel is not None]
    return high[-1]


def crop_to_camera(relevancy: np.ndarray, camera) -> np.ndarray:
    """The part of a viewer render that the training camera sees: the viewer's camera has the training camera's
    pose and vertical field of view but the browser's aspect, so the centre columns (or rows) of the camera's aspect
    (a centred principal point)."""
    h, w = relevancy.shape
    aspect = float(camera.width[0, 0]) / float(camera.height[0, 0])
    if w / h >= aspect:
        keep = int(round(h * aspect))
        return relevancy[:, (w - keep) // 2 : (w - keep) // 2 + keep]
    keep = int(round(w / aspect))
    return relevancy[(h - keep) // 2 : (h - keep) // 2 + keep]


def track_renders(viewer) -> list[tuple[str, str, np.ndarray | None]]:
    """(output, resolution state, relevancy [H, W] or None) of every image the viewer sends to a browser from now
    on."""
    sent: list[tuple[str, str, np.ndarray | None]] = []
    for machine in viewer.render_statemachines.values():
        send = machine._send_output_to_viewer

        def recorded(outputs, static_render=True, _send=send, _machine=machine):
            state = _machine.state
            _send(outputs, static_render=static_render)
            relevancy = outputs.get("relevancy")
            relevancy = None if relevancy is None else relevancy[..., 0].float().cpu().numpy()
            sent.append((viewer.control_panel.output_render, state, relevancy))
            print(f"the viewer sent a {state} render of {sent[-1][0]!r}", file=sys.stderr)  # minutes apart on a CPU

        machine._send_output_to_viewer = recorded
    return sent


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--prompt", default="cat")
    parser.add_argument(
        "--view",
        default="relevancy",
        choices=("relevancy", "relevancy_composited"),
        help="output shown: relevancy (the viewer's colormap, normalized) or LERF's composite (heat where > 0.5)",
    )
    parser.add_argument("--output", type=Path, default=Path("docs/images/vqff_lerf_viewer.png"))
    parser.add_argument("--relevancy-out", type=Path, default=None, help="also save the shown relevancy (.npz)")
    parser.add_argument(
        "--points-vqff",
        type=Path,
        default=None,
        help="after the screenshot, show and hide the prompt's 3D points of this VQ-FF (the run's export, with depth)",
    )
    parser.add_argument("--work-dir", type=Path, default=Path("bench_out/viewer_screenshot"))
    parser.add_argument("--iterations", type=int, default=300, help="training iterations (the demo's default)")
    parser.add_argument("--frames", type=int, default=24)
    parser.add_argument("--load-config", type=Path, default=None, help="skip training: view this run instead")
    parser.add_argument(
        "--scales", type=int, default=8, help="scales of the viewer's relevancy (the run's 30 are slow on a CPU)"
    )
    parser.add_argument(
        "--max-res",
        type=int,
        default=256,
        help="the viewer's 'Max res' of a full-resolution render (nerfstudio's 512 takes minutes per render on a CPU; "
        "the demo's images are 96x72)",
    )
    parser.add_argument("--size", type=int, nargs=2, default=(1280, 800), metavar=("W", "H"))
    parser.add_argument("--timeout", type=float, default=900.0)
    args = parser.parse_args()
    os.environ.setdefault("NERFSTUDIO_METHOD_CONFIGS", "vqff-lerf=vqff_ns.configs.methods:vqff_lerf")

    try:
        find_chromium()  # before minutes of training
    except FileNotFoundError as err:
        sys.exit(str(err))
    config_path = args.load_config
    if config_path is None:
        config_path = train(args.work_dir, args.iterations, args.frames)
    port = free_port()
    viewer, pipeline = start_viewer(config_path, port, args.scales)
    viewer.control_panel._max_res.value = args.max_res  # the panel's "Max res" slider (no public setter)
    code = 1
    try:
        browser = Browser(*args.size)
        try:
            url = f"http://127.0.0.1:{port}"
            relevancy = drive(browser, url, viewer, pipeline, args.prompt, args.view, args.output, args.timeout)
            if args.points_vqff is not None:
                drawn, status = show_points(browser, pipeline.model, args.points_vqff, args.timeout)
        finally:
            browser.close()
        if args.relevancy_out is not None:
            dataset = pipeline.datamanager.train_dataset
            args.relevancy_out.parent.mkdir(parents=True, exist_ok=True)
            np.savez(
                args.relevancy_out,
                relevancy=crop_to_camera(relevancy, dataset.cameras[0:1]),
                relevancy_full=relevancy,
                **({} if args.points_vqff is None else {"points_drawn": drawn, "points_status": np.array(status)}),
                frame_name=np.array(Path(dataset.image_filenames[0]).stem),
            )
            print(f"wrote {args.relevancy_out}", file=sys.stderr)
        code = 0
    except Exception:
        traceback.print_exc()
    finally:
        viewer.viser_server.stop()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)  # the viewer's render threads are not daemons


if __name__ == "__main__":
    main()
