"""nerfstudio's own tools on vqff runs: ``ns-eval --load-config`` and ``ns-viewer --load-config`` as a user types them.

One tiny CPU run of each vqff model family (2 iterations on a 12-view 48x64 synthetic room): vqff-lerf-tiny as the
demo trains it (the world-CLIP pyramid teacher; vqff-lerf, -lite and -big build the same classes), vqff-langsplat,
vqff-edit-nerfacto and vqff-edit-splatfacto (naive recolour lifting without a source run: ``eval_setup`` of an edit
builds neither the lifting nor the source run, so the loaded classes are those of any edit). Every checkpoint holds
nerfstudio's numpy scalars, which torch's weights-only ``torch.load`` refuses unless the plugin has allowed them
(:mod:`vqff_ns.models.checkpoints`); the runs are written by nerfstudio's trainer as before that change, so they are
the "old" checkpoints too.

- ``ns-eval`` runs as a subprocess per run; its JSON must name the run's checkpoint and give the PSNR of the trained
  model on the held-out view, computed here from the trainer's own model (random weights would give another).
- ``ns-viewer`` runs as a subprocess per run (loopback, a free port); its HTTP port must answer with the viser
  client, and a websocket client must receive every training camera's frustum (the viewer's scene is built) and a
  rendered image after sending a camera pose (the viewer renders the model), with no traceback.

The subprocesses of one tool run concurrently (each spends about 10 s of CPU importing nerfstudio).
"""

from __future__ import annotations

import copy
import json
import math
import os
import pickle
import re
import socket
import subprocess
import sys
import time
import urllib.request
import warnings
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import torch

# Imported as nerfstudio's plugin discovery imports it: allows the checkpoints' numpy scalars in this process too.
from vqff_ns.configs import methods as _methods  # noqa: F401
from vqff_ns.models.checkpoints import register_checkpoint_safe_globals

ITERATIONS = 2
VIEWER_TIMEOUT_S = 300.0
"""Bound for one viewer to answer, build its scene and send a render, from when it is watched (they start together)."""
EVAL_TIMEOUT_S = 300


@dataclass
class ToolRun:
    """A trained run and what its tools must report."""

    method: str
    config: Path
    """Its config.yml."""
    checkpoint: Path
    """Its one checkpoint."""
    psnr: float
    """PSNR (dB) of the trained model's render of the first held-out view, computed here."""
    num_train_views: int


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _tool(name: str) -> str:
    script = Path(sys.executable).parent / name
    assert script.is_file(), f"{script} not found: install the project with pip install -e . (nerfstudio's scripts)"
    return str(script)


def _env() -> dict[str, str]:
    # One torch thread per tool: several run at once on a 2-core machine.
    return {**os.environ, "OMP_NUM_THREADS": "1"}


def _eval_psnr(pipeline) -> float:
    """PSNR of the model's render of the first eval view against its image, as nerfstudio defines it on [0, 1]."""
    model = pipeline.model
    model.eval()
    dataset = pipeline.datamanager.eval_dataset
    with torch.no_grad():
        rgb = model.get_outputs_for_camera(dataset.cameras[0:1].to(model.device))["rgb"].float().cpu()
    image = dataset[0]["image"][..., :3].float()
    assert rgb.shape == image.shape
    return float(-10 * torch.log10(((rgb - image) ** 2).mean()))


def _finish(method: str, trainer, config_path: Path) -> ToolRun:
    (checkpoint,) = sorted((config_path.parent / "nerfstudio_models").glob("step-*.ckpt"))
    return ToolRun(
        method,
        config_path,
        checkpoint,
        _eval_psnr(trainer.pipeline),
        len(trainer.pipeline.datamanager.train_dataset),
    )


def _small(config, data: Path, output_dir: Path):
    """A TrainerConfig at ITERATIONS on the CPU, one checkpoint at the end, no evaluation, no viewer, with
    nerfstudio-data's default hold-out (the recipes train on every view; ns-eval here scores the one held out)."""
    config.data = data
    config.pipeline.datamanager.data = data
    config.pipeline.datamanager.dataparser.eval_mode = "fraction"
    config.output_dir = output_dir
    config.max_num_iterations = config.steps_per_save = ITERATIONS
    config.steps_per_eval_batch = config.steps_per_eval_image = config.steps_per_eval_all_images = 10**9
    config.machine.device_type = "cpu"
    config.mixed_precision = False
    config.vis = "tensorboard"
    config.logging.local_writer.enable = False
    return config


@pytest.fixture(scope="module")
def tool_runs(tmp_path_factory, offline_torch_home) -> dict[str, ToolRun]:
    from vqff_ns.configs.edit import vqff_edit_nerfacto
    from vqff_ns.lifting.datamanager import SemanticLiftingConfig
    from vqff_ns.lifting.editors import RecolourEditorConfig
    from vqff_ns.recipes.grounding import GroundingConfig, world_clip_trainer_config
    from vqff_ns.recipes.lifting import SplatRunConfig, splatfacto_run_config
    from vqff_ns.recipes.pipeline import TextSceneConfig, write_text_scene
    from vqff_ns.recipes.training import langsplat_trainer_config
    from vqff_ns.runs import train_in_process

    root = tmp_path_factory.mktemp("tool_runs")
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    runs = {}
    try:
        # 12 views: nerfstudio holds out 1 (ns-eval needs one; its LPIPS needs images of 48x64 or more).
        scene = write_text_scene(TextSceneConfig(num_frames=12, image_size=(48, 64)), root / "scene")
        naive = SemanticLiftingConfig(mode="naive", editor=RecolourEditorConfig())
        nerfacto_edit = copy.deepcopy(vqff_edit_nerfacto.config)
        nerfacto_edit.pipeline.datamanager.lifting = naive
        dm, model = nerfacto_edit.pipeline.datamanager, nerfacto_edit.pipeline.model
        dm.train_num_rays_per_batch = dm.eval_num_rays_per_batch = 256
        model.log2_hashmap_size, model.num_levels, model.max_res, model.eval_num_rays_per_chunk = 14, 8, 256, 4096
        configs = {
            "vqff-lerf-tiny": world_clip_trainer_config(
                scene, root / "lerf", GroundingConfig(num_frames=12, image_size=(48, 64), iterations=ITERATIONS)
            ),
            "vqff-langsplat": langsplat_trainer_config(scene, root / "langsplat", ITERATIONS, num_random=500),
            "vqff-edit-nerfacto": _small(nerfacto_edit, scene, root / "edit_nerfacto"),
            "vqff-edit-splatfacto": splatfacto_run_config(
                scene, root / "edit_splatfacto", SplatRunConfig(ITERATIONS), lifting=naive
            ),
        }
        for method, config in configs.items():
            _small(config, scene, config.output_dir)
            assert config.method_name == method
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                trainer, config_path = train_in_process(config, seed=0)
            runs[method] = _finish(method, trainer, config_path)
    finally:
        torch.set_num_threads(threads)
    return runs


METHODS = ("vqff-lerf-tiny", "vqff-langsplat", "vqff-edit-nerfacto", "vqff-edit-splatfacto")


def test_runs_hold_numpy_scalars_that_only_the_plugin_allows(tool_runs):
    """What made ``eval_setup`` fail: in a fresh process without the plugin every checkpoint needs numpy globals
    beyond torch's defaults and a plain ``torch.load`` refuses them; with the plugin's configs imported (as nerfstudio's
    plugin discovery does) the same weights-only load succeeds."""
    assert set(tool_runs) == set(METHODS)
    checkpoints = [str(run.checkpoint) for run in tool_runs.values()]
    bare = (
        "import json, sys, torch\n"
        f"paths = {checkpoints!r}\n"
        "print(json.dumps([torch.serialization.get_unsafe_globals_in_checkpoint(p) for p in paths]))\n"
        "torch.load(paths[0], map_location='cpu')\n"
    )
    out = subprocess.run([sys.executable, "-c", bare], capture_output=True, text=True, timeout=120, env=_env())
    needed = json.loads(out.stdout.splitlines()[0])
    assert all("numpy.core.multiarray.scalar" in names for names in needed), needed
    assert out.returncode != 0 and "Unsupported global" in out.stderr, out.stderr[-2000:]
    # This process imported vqff_ns.configs; registered again in case a test of this worker reset torch's list
    # (the registration itself is what the ns-eval and ns-viewer subprocesses below prove).
    register_checkpoint_safe_globals()
    for path in checkpoints:
        assert int(torch.load(path, map_location="cpu")["step"]) == ITERATIONS - 1


def _renamed_scalar_checkpoint(path: Path, module: str) -> Path:
    """A checkpoint of one numpy float64 whose pickle names the scalar constructor ``module.scalar`` (numpy 2 writes
    ``numpy._core.multiarray``, numpy 1 ``numpy.core.multiarray``): the file as the other numpy would write it."""
    torch.save({"lr": np.float64(0.25)}, path)
    with zipfile.ZipFile(path) as archive:
        entries = [(info.filename, archive.read(info.filename)) for info in archive.infolist()]
    with zipfile.ZipFile(path, "w", zipfile.ZIP_STORED) as archive:
        for name, data in entries:
            if name.endswith("/data.pkl"):
                data = re.sub(rb"cnumpy\.(_?core)\.multiarray\nscalar\n", f"c{module}\nscalar\n".encode(), data)
                assert f"c{module}\nscalar\n".encode() in data  # protocol 2: GLOBAL "module\nname\n"
            archive.writestr(name, data)
    return path


def test_allowed_globals_are_numpy_float64_scalars_only(tmp_path):
    register_checkpoint_safe_globals()  # as the plugin's import does (another test of this worker may reset torch's list)
    for module in ("numpy.core.multiarray", "numpy._core.multiarray"):
        path = _renamed_scalar_checkpoint(tmp_path / f"{module}.ckpt", module)
        assert torch.load(path) == {"lr": 0.25}  # weights-only: torch's default
    for other in (np.float32(1.0), np.zeros(3)):  # nerfstudio writes neither: still refused
        torch.save({"value": other}, tmp_path / "other.ckpt")
        with pytest.raises(pickle.UnpicklingError, match="Weights only load failed"):
            torch.load(tmp_path / "other.ckpt")
    register_checkpoint_safe_globals()  # again: idempotent
    assert torch.load(tmp_path / "numpy.core.multiarray.ckpt") == {"lr": 0.25}


def test_ns_eval_scores_every_method(tool_runs, tmp_path):
    procs = {}
    for method, run in tool_runs.items():
        output = tmp_path / f"{method}.json"
        args = [_tool("ns-eval"), "--load-config", str(run.config), "--output-path", str(output)]
        log = open(tmp_path / f"{method}.log", "w")  # noqa: SIM115 - closed below
        procs[method] = (subprocess.Popen(args, stdout=log, stderr=subprocess.STDOUT, env=_env()), log, output)
    failures = []
    for method, (proc, log, output) in procs.items():
        try:
            proc.wait(timeout=EVAL_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        log.close()
        text = (tmp_path / f"{method}.log").read_text()
        if proc.returncode != 0 or "Traceback" in text:
            failures.append(f"ns-eval of {method} exited {proc.returncode}:\n{text[-3000:]}")
            continue
        run = tool_runs[method]
        report = json.loads(output.read_text())
        assert report["method_name"] == method
        assert Path(report["checkpoint"]).resolve() == run.checkpoint.resolve()
        results = report["results"]
        assert {"psnr", "ssim", "lpips"} <= set(results), results
        assert all(math.isfinite(results[k]) for k in ("psnr", "ssim", "lpips")), results
        # The trained weights were loaded: the PSNR is the trained model's on the held-out view.
        assert results["psnr"] == pytest.approx(run.psnr, abs=1e-3), (method, results["psnr"], run.psnr)
    assert not failures, "\n\n".join(failures)


def _viser_messages(frame: bytes | str) -> list[dict]:
    import msgspec

    decoded = msgspec.msgpack.decode(frame.encode() if isinstance(frame, str) else frame)
    return decoded if isinstance(decoded, list) else [decoded]


def _watch_viewer(port: int, num_cameras: int, deadline: float) -> str | None:
    """Waits for the viewer on ``port``: HTTP, the training cameras' frustums, one render after a camera pose is sent.
    Returns None when all came, else what did not."""
    import msgspec
    from websockets.sync.client import connect

    while True:
        try:
            with urllib.request.urlopen(f"http://127.0.0.1:{port}/", timeout=5) as reply:
                page = reply.read().decode(errors="replace")
            break
        except OSError:
            if time.time() > deadline:
                return "its HTTP port never answered"
            time.sleep(1.0)
    if "<html" not in page.lower():
        return f"its HTTP port answered with no page: {page[:200]!r}"
    expected = {f"/cameras/camera_{i:05d}" for i in range(num_cameras)}
    with connect(f"ws://127.0.0.1:{port}", max_size=None, open_timeout=60) as ws:
        frustums: set[str] = set()
        while not expected <= frustums:
            try:
                frame = ws.recv(timeout=max(1.0, deadline - time.time()))
            except TimeoutError:
                return f"frustums of cameras {sorted(expected - frustums)[:3]}... never came"
            frustums |= {m.get("name") for m in _viser_messages(frame) if m.get("type") == "CameraFrustumMessage"}
        camera = {
            "type": "ViewerCameraMessage", "wxyz": (1.0, 0.0, 0.0, 0.0), "position": (0.0, 0.0, 3.0), "fov": 1.0,
            "aspect": 4 / 3, "look_at": (0.0, 0.0, 0.0), "up_direction": (0.0, 1.0, 0.0),
        }  # fmt: skip
        ws.send(msgspec.msgpack.encode(camera))
        while True:
            try:
                frame = ws.recv(timeout=max(1.0, deadline - time.time()))
            except TimeoutError:
                return "no rendered image came after a camera pose was sent"
            images = [m for m in _viser_messages(frame) if m.get("type") == "BackgroundImageMessage"]
            if images and len(images[0]["rgb_bytes"]) > 100:
                return None


def test_ns_viewer_opens_every_method(tool_runs, tmp_path):
    procs = {}
    for method, run in tool_runs.items():
        port = _free_port()
        args = [
            _tool("ns-viewer"), "--load-config", str(run.config), "--viewer.websocket-port", str(port),
            "--viewer.websocket-host", "127.0.0.1",
        ]  # fmt: skip
        log = open(tmp_path / f"{method}.log", "w")  # noqa: SIM115 - closed below
        procs[method] = (subprocess.Popen(args, stdout=log, stderr=subprocess.STDOUT, env=_env()), log, port)
    failures = []
    try:
        for method, (proc, _, port) in procs.items():  # each one's time runs from when it is watched
            problem = _watch_viewer(port, tool_runs[method].num_train_views, time.time() + VIEWER_TIMEOUT_S)
            if problem is None and proc.poll() is not None:
                problem = f"it exited ({proc.returncode})"
            if problem is not None:
                failures.append((method, problem))
    finally:
        for proc, log, _ in procs.values():
            proc.terminate()
            try:
                proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
            log.close()
    logs = {method: (tmp_path / f"{method}.log").read_text() for method in procs}
    failures += [(method, "a traceback") for method, text in logs.items() if "Traceback" in text]
    assert not failures, "\n\n".join(f"ns-viewer of {m}: {p}\n{logs[m][-3000:]}" for m, p in failures)
