"""Loading a trained nerfstudio run: the one door to ``eval_setup`` (export, eval, lifting, demo, benchmarks).

:func:`load_run` does what nerfstudio's ``eval_setup`` does (read ``config.yml``, build the pipeline in eval mode,
load the latest checkpoint), with three differences:

- paths are resolved against the run, not the working directory: ``ns-train`` records ``output_dir`` and ``--data``
  as typed (``outputs``, ``data/scene``: relative to the directory ns-train ran in), so a raw ``eval_setup`` finds
  the run only from that directory. Here the checkpoints are those next to ``config.yml``, and each relative path
  of the pipeline config is looked up from the directory the run was trained in (derived from where ``config.yml``
  lies), then the current directory, then the folders above its output directory: a run loads from any directory
  and after its folder (or the project holding it and its data) moved;
- every failure a user can fix is a :class:`~vqff_ns.errors.RunLoadError` that says what to do (missing or broken
  config, a YAML that is no nerfstudio config, a method whose plugin is not installed, no checkpoint, a checkpoint
  that does not fit), instead of an ``AssertionError``, a bare ``KeyError`` or ``sys.exit(1)``; a run trained with
  tiny-cuda-nn on a machine without it is a :class:`~vqff_ns.errors.DeviceError`;
- the device is passed in (default: CUDA when available, as ``eval_setup``), and checkpoints are read with torch's
  safe unpickler (:func:`vqff_ns.models.checkpoints.register_checkpoint_safe_globals`).

nerfstudio is imported only when a run is loaded. Layer 5 (see ``docs/architecture.md``).
"""

from __future__ import annotations

import dataclasses
import random
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch

from vqff_ns.devices import torch_threads
from vqff_ns.errors import DeviceError, RunLoadError
from vqff_ns.models.checkpoints import register_checkpoint_safe_globals

TestMode = Literal["test", "val", "inference"]
"""As ``eval_setup``: 'val' loads train/val datasets, 'test' train/test, 'inference' no images (enough to render)."""

_STEP_FILE = re.compile(r"^step-(\d+)\.ckpt$")
_CONFIG_HINT = "pass the config.yml of an ns-train run (outputs/<experiment>/<method>/<timestamp>/config.yml)"
_MAX_CAUSE_CHARS = 300


@dataclass
class LoadedRun:
    """A trained run, loaded: what export, eval, lifting and the viewer need of it."""

    config: Any
    """The run's nerfstudio ``TrainerConfig``, its paths resolved (absolute) as they were found."""
    pipeline: Any
    """The pipeline in eval mode with the checkpoint's weights, on the requested device."""
    checkpoint: Path
    """The checkpoint file loaded (the latest ``step-*.ckpt`` of the run)."""
    step: int
    """Its training step."""
    config_path: Path
    """The run's ``config.yml`` (absolute)."""

    @property
    def model(self):
        """The pipeline's model (eval mode)."""
        return self.pipeline.model


def load_run(
    config_path: str | Path,
    *,
    test_mode: TestMode = "inference",
    device: str | torch.device | None = None,
    eval_num_rays_per_chunk: int | None = None,
    expect_model: type | tuple[type, ...] | None = None,
) -> LoadedRun:
    """Loads the trained run of ``config_path`` (its ``config.yml``) with its latest checkpoint.

    Args:
        config_path: the run's ``config.yml`` (or the run folder holding it).
        test_mode: which datasets the datamanager loads (:data:`TestMode`); "inference" loads no images.
        device: where the pipeline lives; None: CUDA when available (the current CUDA device), else the CPU.
        eval_num_rays_per_chunk: rays per rendering chunk; None keeps the trained config's.
        expect_model: model config class(es) the run must train (e.g. ``VQFFLerfModelConfig``); None: any.

    Raises:
        RunLoadError: no config file, a broken or foreign YAML, an unregistered method, a run of another model than
            ``expect_model``, a missing dataset, no checkpoint, or a checkpoint that does not fit the config.
        DeviceError: the checkpoint holds tiny-cuda-nn weights and this device or machine cannot run them.
    """
    config_path = _config_file(config_path)
    config = read_run_config(config_path)
    if expect_model is not None and not isinstance(config.pipeline.model, expect_model):
        names = expect_model if isinstance(expect_model, tuple) else (expect_model,)
        raise RunLoadError(
            f"{config_path} trains {type(config.pipeline.model).__name__} (method {config.method_name!r}), not "
            f"{' or '.join(t.__name__ for t in names)}; pass the config.yml of a run of that model"
        )
    checkpoint, step = find_checkpoint(config_path)
    state = read_checkpoint(checkpoint)
    device = torch.device(device if device is not None else ("cuda" if torch.cuda.is_available() else "cpu"))
    _check_implementation(config, config_path, state, checkpoint, device)
    _check_dataset(config, config_path)

    from nerfstudio.configs.method_configs import all_methods

    from vqff_ns.data.dataparser import as_vqff_dataparser

    # As eval_setup: the registered method's datamanager class (configs of older versions may name another).
    config.pipeline.datamanager._target = all_methods[config.method_name].pipeline.datamanager._target
    # Runs trained with nerfstudio's own nerfstudio-data read their seed points with open3d, which a fresh machine
    # cannot import: the same settings through our dataparser (same outputs, no open3d).
    if hasattr(config.pipeline.datamanager, "dataparser"):
        config.pipeline.datamanager.dataparser = as_vqff_dataparser(config.pipeline.datamanager.dataparser)
    if eval_num_rays_per_chunk:
        config.pipeline.model.eval_num_rays_per_chunk = eval_num_rays_per_chunk
    config.load_dir = checkpoint.parent
    config.load_step = step
    pipeline = config.pipeline.setup(device=device, test_mode=test_mode)
    pipeline.eval()
    # nerfstudio loads non-strictly: weights missing from the checkpoint would silently stay at their random init.
    saved = {k.removeprefix("module.").removeprefix("_model.").removeprefix("module.") for k in state["pipeline"]}
    missing = [k for k in pipeline.model.state_dict() if k not in saved]
    if missing:
        raise RunLoadError(
            f"checkpoint {checkpoint} lacks {len(missing)} weights of the {type(pipeline.model).__name__} that "
            f"{config_path} builds (e.g. {missing[0]}); the config was edited after training or the run is of "
            "another version of its plugin"
        )
    try:
        pipeline.load_pipeline(state["pipeline"], int(state["step"]))
    except (RuntimeError, KeyError) as err:  # load_state_dict: missing / unexpected keys, shape mismatches
        raise RunLoadError(
            f"checkpoint {checkpoint} does not fit the {type(pipeline.model).__name__} that {config_path} builds "
            f"({_short(err)}); the config was edited after training or the run is of another version of its plugin"
        ) from None
    return LoadedRun(
        config=config, pipeline=pipeline, checkpoint=checkpoint, step=step, config_path=config_path.resolve()
    )


def read_run_config(config_path: str | Path):
    """The nerfstudio ``TrainerConfig`` of a run's ``config.yml``, its paths resolved against the run (see the module
    docstring); builds nothing.

    Raises:
        RunLoadError: no such file, not YAML, not a nerfstudio training config, or a method (or plugin) that is not
            installed.
    """
    import yaml
    from nerfstudio.engine.trainer import TrainerConfig

    config_path = _config_file(config_path)
    if not config_path.is_file():
        what = "is a folder without a config.yml" if config_path.is_dir() else "not found"
        raise RunLoadError(f"config file {config_path} {what}; {_CONFIG_HINT}")
    try:
        text = config_path.read_text()
    except (OSError, UnicodeDecodeError) as err:
        raise RunLoadError(f"cannot read config file {config_path} ({_short(err)}); {_CONFIG_HINT}") from None
    try:
        config = yaml.load(text, Loader=yaml.Loader)  # nerfstudio's configs are python-tagged YAML
    except yaml.constructor.ConstructorError as err:
        module = _missing_module(err)
        if module is not None:
            raise RunLoadError(
                f"{config_path} needs module {module!r}, which is not installed: install the nerfstudio plugin that "
                f"trained the run (for vqff methods: pip install -e . in the vqff_ns repository)"
            ) from None
        raise RunLoadError(f"{config_path} is not a nerfstudio config ({_short(err)}); {_CONFIG_HINT}") from None
    except yaml.YAMLError as err:
        raise RunLoadError(f"{config_path} is not valid YAML ({_short(err)}); {_CONFIG_HINT}") from None
    except Exception as err:  # objects of an installed plugin whose classes changed raise anything on construction
        raise RunLoadError(f"{config_path} could not be read as a config ({_short(err)}); {_CONFIG_HINT}") from None
    if not isinstance(config, TrainerConfig):
        raise RunLoadError(
            f"{config_path} is not a nerfstudio training config (it holds a {type(config).__name__}); {_CONFIG_HINT}"
        )
    from nerfstudio.configs.method_configs import all_methods

    if config.method_name not in all_methods:
        raise RunLoadError(
            f"method {config.method_name!r} of {config_path} is not registered with nerfstudio: install the plugin "
            "that provides it (vqff methods: pip install -e . in the vqff_ns repository; check with ns-train --help)"
        )
    _resolve_paths(config, config_path)
    return config


def find_checkpoint(path: str | Path) -> tuple[Path, int]:
    """The checkpoint ``path`` names and its step: the file itself, or the latest ``step-*.ckpt`` of a run's
    ``nerfstudio_models/`` folder (given as the folder, the run folder or the run's ``config.yml``).

    Raises:
        RunLoadError: nothing there, or no checkpoint in the folder.
    """
    path = Path(path).expanduser()
    if not path.exists():
        raise RunLoadError(
            f"checkpoint not found: {path}; pass the trained run's config.yml, its folder or a step-*.ckpt file"
        )
    if path.is_file() and path.suffix == ".ckpt":
        match = _STEP_FILE.match(path.name)
        return path, int(match.group(1)) if match else 0
    if path.is_file():  # config.yml: checkpoints live beside it
        path = path.parent
    folder = path / "nerfstudio_models" if (path / "nerfstudio_models").is_dir() else path
    steps = sorted((int(m.group(1)), p) for p in folder.iterdir() if p.is_file() and (m := _STEP_FILE.match(p.name)))
    if not steps:
        raise RunLoadError(
            f"no checkpoint file (step-*.ckpt) in {folder}; the run saves one every --steps-per-save iterations "
            "and at its end: let it finish (or pass the config.yml of a run that did)"
        )
    return steps[-1][1], steps[-1][0]


def read_checkpoint(path: Path) -> dict[str, Any]:
    """A nerfstudio checkpoint's content (``{"pipeline": state dict, "step": int, ...}``), read on the CPU with
    torch's safe unpickler.

    Raises:
        RunLoadError: a file that torch cannot read, or one that is not a nerfstudio checkpoint.
    """

    # Registered for the process, as the plugin's import does (a safe_globals context here would, on exit, drop a
    # registration the plugin made inside it: nerfstudio can discover the plugin while a run loads).
    register_checkpoint_safe_globals()
    try:
        loaded = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # torch raises UnpicklingError, RuntimeError, EOFError for foreign files
        raise RunLoadError(f"{path} is not a readable nerfstudio checkpoint ({_short(err)})") from None
    if not isinstance(loaded, dict) or "pipeline" not in loaded or "step" not in loaded:
        raise RunLoadError(f"{path} is not a nerfstudio checkpoint (no 'pipeline' and 'step' entries)")
    return loaded


# ----------------------------------------------------------------------------------------------------------------------


def _config_file(path: str | Path) -> Path:
    """``path``, or the ``config.yml`` in it when it is a run folder."""
    path = Path(path).expanduser()
    return path / "config.yml" if path.is_dir() and (path / "config.yml").is_file() else path


def _missing_module(err: Exception) -> str | None:
    match = re.search(r"cannot find module '([^']+)'", str(err))
    if match:
        return match.group(1)
    match = re.search(r"tag:yaml.org,2002:python/\w+:([\w.]+)", str(err))
    return match.group(1).rsplit(".", 1)[0] if match else None


def _run_root(config, config_path: Path) -> tuple[Path | None, Path | None]:
    """(output_dir, training directory) of a run as its ``config.yml`` lies now; None where unknown.

    ``config.yml`` sits in ``output_dir/experiment/method/timestamp``; the training directory is what a relative
    recorded ``output_dir`` (``outputs``) was relative to.
    """
    run_dir = config_path.resolve().parent
    names = (str(config.experiment_name), str(config.method_name), str(config.timestamp))
    if (run_dir.parent.parent.name, run_dir.parent.name, run_dir.name) != names:
        return None, None
    output_dir = run_dir.parents[2]
    recorded = Path(config.output_dir)
    if recorded.is_absolute() or ".." in recorded.parts:
        return output_dir, None
    parts = recorded.parts
    if parts and output_dir.parts[-len(parts) :] != parts:
        return output_dir, None
    return output_dir, Path(*output_dir.parts[: len(output_dir.parts) - len(parts)])


def _resolve_paths(config, config_path: Path) -> None:
    """Makes the run's paths absolute where they are found (see the module docstring)."""
    output_dir, trained_in = _run_root(config, config_path)
    if output_dir is not None:
        config.output_dir = output_dir
    # Not the folders inside output_dir: nerfstudio names the experiment folder after the data folder by default.
    above = [output_dir.parent, *output_dir.parent.parents] if output_dir is not None else []
    bases = list(dict.fromkeys(b for b in (trained_in, Path.cwd(), *above) if b is not None))
    default_base = trained_in if trained_in is not None else Path.cwd()

    def resolve(path: Path) -> Path:
        path = Path(path).expanduser()
        if path.is_absolute():
            return path
        for base in bases:
            if (base / path).exists():
                return (base / path).resolve()
        return default_base / path

    if config.data is not None:
        config.data = resolve(config.data)
    _resolve_dataclass(config.pipeline, resolve, set())


def _resolve_dataclass(obj, resolve, seen: set[int]) -> None:
    """Resolves every Path field of a (nested) config dataclass; a dataparser's own paths stay relative to its data."""
    from nerfstudio.data.dataparsers.base_dataparser import DataParserConfig

    if id(obj) in seen:
        return
    seen.add(id(obj))
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name, None)
        if isinstance(value, Path):
            setattr(obj, f.name, resolve(value))
        elif isinstance(value, DataParserConfig):
            # colmap_path, images_path, ... of a dataparser are relative to its data folder.
            if getattr(value, "data", None) is not None and str(value.data) not in ("", "."):
                value.data = resolve(value.data)
        elif dataclasses.is_dataclass(value) and not isinstance(value, type):
            _resolve_dataclass(value, resolve, seen)


def _check_dataset(config, config_path: Path) -> None:
    """nerfstudio's datamanager reads the dataset's cameras even for inference: its folder must exist."""
    datamanager = config.pipeline.datamanager
    data = getattr(datamanager, "data", None)
    if data is None:
        parser = getattr(datamanager, "dataparser", None)
        data = getattr(parser, "data", None)
    if data is None or Path(data).exists():
        return
    raise RunLoadError(
        f"the dataset of run {config_path} is not at {data}: put it back there, or edit the data: entries of the "
        "config.yml to where it is now"
    )


def _check_implementation(
    config, config_path: Path, state: dict[str, Any], checkpoint: Path, device: torch.device
) -> None:
    """tiny-cuda-nn weights need tiny-cuda-nn on CUDA; a torch-trained run is built with torch modules again."""
    from nerfstudio.utils.external import TCNN_EXISTS

    # tiny-cuda-nn modules hold all their weights in one flat parameter named "params"; torch modules never do.
    tcnn_keys = [k for k in state["pipeline"] if k.rsplit(".", 1)[-1] == "params"]
    model = config.pipeline.model
    if not tcnn_keys:
        if getattr(model, "implementation", None) in ("tcnn", "auto"):
            model.implementation = "torch"  # same weights layout as training, whatever this machine has
        return
    if device.type != "cuda" or not TCNN_EXISTS:
        missing = "no CUDA device is used" if device.type != "cuda" else "tiny-cuda-nn (tinycudann) is not installed"
        raise DeviceError(
            f"run {config_path} was trained with tiny-cuda-nn (implementation: tcnn; {checkpoint.name} "
            f"holds e.g. {tcnn_keys[0]}), which needs CUDA and tinycudann, but {missing} here. Load it on a CUDA "
            "machine with tiny-cuda-nn, or retrain with --pipeline.model.implementation torch to use it on a CPU"
        )


def _short(err: BaseException) -> str:
    text = " ".join(f"{type(err).__name__}: {err}".split())
    return text if len(text) <= _MAX_CAUSE_CHARS else text[:_MAX_CAUSE_CHARS] + " ..."


def train_in_process(config, num_threads: int | None = None, seed: int | None = None):
    """Trains a nerfstudio ``TrainerConfig`` in this process as ``ns-train`` does (timestamp, ``config.yml``,
    ``Trainer.setup``, ``train``); returns ``(trainer, path of config.yml)``.

    ``seed``: Python's, numpy's and torch's generators seeded first, as ``ns-train`` does (None: the caller's RNG
    state; nerfstudio's data managers draw from all three, so a seeded run does not depend on what ran before it in
    the process); ``num_threads``: torch CPU threads during training (restored after). nerfstudio's writer module
    keeps process-global event writers and appends one set per ``Trainer.setup`` without ever removing them, so in
    one process a second training would also log into the first one's folder (and fail once that folder is gone):
    they are closed and forgotten after training (:func:`reset_event_writers`).
    """
    config.set_timestamp()
    config.save_config()
    if seed is not None:
        random.seed(seed)
        np.random.seed(seed)
        torch.manual_seed(seed)
    try:
        with torch_threads(num_threads):
            trainer = config.setup(local_rank=0, world_size=1)
            trainer.setup()
            trainer.train()
    finally:
        reset_event_writers()
    return trainer, config.get_base_dir() / "config.yml"


def reset_event_writers() -> None:
    """Closes nerfstudio's global event writers (tensorboard files flushed) and empties its writer state."""
    from nerfstudio.utils import writer

    for event_writer in writer.EVENT_WRITERS:
        tb = getattr(event_writer, "tb_writer", None)
        if tb is not None:
            tb.close()
    writer.EVENT_WRITERS.clear()
    writer.EVENT_STORAGE.clear()
    writer.GLOBAL_BUFFER.clear()
