"""`ns-vqff quantize` / `export` take the library's QuantizerConfig itself (no hand-typed copy to drift from it):
every field, at any depth, has a flag; the flags of the old CLI still parse to the config they gave; bad values are
still refused by the one error boundary."""

from __future__ import annotations

import dataclasses
import types
import typing
from pathlib import Path
from typing import Annotated, Any, Literal, get_args, get_origin, get_type_hints

import pytest
import tyro

from vqff_ns.errors import InputError
from vqff_ns.quantize.kmeans import KMeansConfig
from vqff_ns.quantize.stages import QuantizerConfig
from vqff_ns.quantize.superpixels import SuperpixelConfig
from vqff_ns.scripts.vqff import Commands, Export, Quantize, checked, default_device

REQUIRED = {
    "quantize": ["--images-dir", "i", "--features-dir", "f", "--output", "o.vqff"],
    "export": ["--load-config", "c.yml", "--output", "o.vqff"],
}


def parse(command: str, *flags: str):
    return tyro.cli(Commands, args=[command, *REQUIRED[command], *flags])


def quantizer_of(parsed):
    """The parsed command's QuantizerConfig (export: its ExportConfig's)."""
    return parsed.config.quantizer if isinstance(parsed, Export) else parsed.quantizer


def leaves(cls: type, path: tuple[str, ...] = ()):
    """(field path, flag, type, default) of every non-dataclass field of the config ``cls``, recursively."""
    hints = get_type_hints(cls, include_extras=True)
    default = cls()
    for f in dataclasses.fields(cls):
        hint = hints[f.name]
        if isinstance(hint, type) and dataclasses.is_dataclass(hint):
            yield from leaves(hint, (*path, f.name))
            continue
        names = [m.name for m in getattr(hint, "__metadata__", ()) if getattr(m, "name", None)]
        inner = get_args(hint)[0] if get_origin(hint) is Annotated else hint
        yield (*path, f.name), "--" + (names[0] if names else f.name.replace("_", "-")), inner, getattr(default, f.name)


def other_value(kind: Any, default: Any) -> tuple[list[str], Any]:
    """Flag arguments giving a value other than ``default`` for a field of type ``kind``, and that value."""
    options = [a for a in get_args(kind) if a is not type(None)]
    if get_origin(kind) is Literal:
        value = next(a for a in options if a != default)
        return [str(value)], value
    if get_origin(kind) in (typing.Union, types.UnionType):
        return other_value(options[0], default) if len(options) == 1 else pytest.fail(f"add a case for {kind}")
    if kind is bool:
        return [], not default
    if kind is int:
        return [str((default or 0) + 3)], (default or 0) + 3
    if kind is float:  # a None default (a value fitted at run time) is not 1.0 either
        return [repr((default or 1.0) + 0.25)], (default or 1.0) + 0.25
    if kind is str:
        return ["cuda:1"], "cuda:1"
    pytest.fail(f"no test value for a {kind} field: add one here")


def get(config: Any, path: tuple[str, ...]) -> Any:
    for name in path:
        config = getattr(config, name)
    return config


@pytest.mark.parametrize("command", ["quantize", "export"])
def test_every_quantizer_config_field_is_a_flag(command):
    fields = list(leaves(QuantizerConfig))
    assert {"tol", "max_block_elements"} <= {path[-1] for path, *_ in fields}  # the ones the old copy dropped
    flags, expected = [], {}
    for path, flag, kind, default in fields:
        args, value = other_value(kind, default)
        if isinstance(default, bool):
            flag = flag if value else "--no-" + flag[2:]
        flags += [flag, *args]
        expected[path] = value
    parsed = quantizer_of(parse(command, *flags))  # one parse, every flag: reachable and free of name clashes
    got = {path: get(parsed, path) for path in expected}
    assert got == expected


OLD_FLAGS = [
    *("--n-superpixels", "300", "--compactness", "7.5", "--alpha", "0.1", "--codebook-size", "12"),
    *("--batch-size", "4", "--local-quantizer", "patch", "--patch-size", "6", "--superpixel-backend", "skimage"),
    *("--kmeans-iters", "5", "--kmeans-init", "random", "--kmeans-backend", "torch", "--seed", "7", "--device", "cpu"),
]


@pytest.mark.parametrize("command", ["quantize", "export"])
def test_old_flags_give_the_config_they_gave(command):
    # What the removed QuantizeArgs.config() built from these flags (on the paper's settings, its defaults).
    before = QuantizerConfig(
        label_resolution="features",
        superpixels=SuperpixelConfig(300, 7.5, "skimage"),
        local_quantizer="patch",
        patch_size=6,
        alpha=0.1,
        codebook_size=12,
        batch_size=4,
        kmeans=KMeansConfig(max_iters=5, init="random", seed=7, backend="torch"),
        device="cpu",
    )
    from vqff_ns.scripts.vqff import parse_args, resolve_preset

    parsed = parse_args([command, *REQUIRED[command], "--preset", "paper", *OLD_FLAGS])
    config = checked(resolve_preset(parsed.preset, quantizer_of(parsed)))
    assert type(config) is QuantizerConfig and type(config.kmeans) is KMeansConfig
    assert config.to_dict() == before.to_dict()  # what the file records and the resume check compares
    # Without --preset the same flags start from the lossless defaults (labels at the image's resolution).
    lossless = checked(quantizer_of(parse(command, *OLD_FLAGS)))
    assert lossless.label_resolution == "image" and lossless.alpha == 0.1 and lossless.superpixels.compactness == 7.5
    # No flags: the library's defaults (the lossless preset), on CUDA when there is one.
    assert checked(quantizer_of(parse(command))) == QuantizerConfig(device=default_device())
    # The new spelling of the seed is the same field.
    assert checked(quantizer_of(parse(command, "--kmeans-seed", "7"))).kmeans.seed == 7


def test_bad_values_are_refused_after_parsing_by_the_config():
    parsed = quantizer_of(parse("quantize", "--alpha", "0"))  # the parser does not refuse it: main() does
    with pytest.raises(InputError, match=r"alpha \(--alpha\) must be in \(0, 1\]"):
        checked(parsed)
    with pytest.raises(InputError, match=r"--kmeans-iters"):
        checked(quantizer_of(parse("export", "--kmeans-iters", "-1")))


@pytest.mark.parametrize("command", [Quantize, Export])
def test_help_lists_each_flag_once(command, capsys):
    with pytest.raises(SystemExit) as e:
        tyro.cli(command, args=["--help"])
    assert e.value.code == 0
    text = capsys.readouterr().out
    for _, flag, _, _ in leaves(QuantizerConfig):
        assert text.count(flag + " ") + text.count(flag + ",") >= 1, flag
    assert text.count("--backend ") == 1  # the distributed backend; the quantizer's are --*-backend
    assert "--seed INT, --kmeans-seed INT" in text


def preset_parse(command: str, *flags: str):
    from vqff_ns.scripts.vqff import parse_args

    return parse_args([command, *REQUIRED[command], *flags])


@pytest.mark.parametrize("command", ["quantize", "export"])
def test_preset_sets_the_quantizer_defaults_and_flags_override_it(command):
    from vqff_ns.quantize.stages import QUANTIZER_PRESETS
    from vqff_ns.scripts.vqff import resolve_preset

    def resolved(parsed):
        return checked(resolve_preset(parsed.preset, quantizer_of(parsed)))

    device = default_device()
    lossless = dataclasses.replace(QUANTIZER_PRESETS["lossless"], device=device)
    paper = dataclasses.replace(QUANTIZER_PRESETS["paper"], device=device)
    assert resolved(preset_parse(command)) == QuantizerConfig(device=device) == lossless
    assert resolved(preset_parse(command, "--preset", "paper")) == paper
    assert resolved(preset_parse(command, "--preset=paper")) == paper
    assert paper.label_resolution == "features" and paper.alpha == 0.05 and paper.kmeans.init == "kmeans++"
    assert resolved(preset_parse(command, "--preset", "lossless")) == lossless
    assert resolved(preset_parse(command, "--preset=lossless")) == lossless
    # A flag after (or before) --preset changes that one value of the preset.
    for flags in (
        ["--preset", "lossless", "--n-superpixels", "4096"],
        ["--n-superpixels", "4096", "--preset", "lossless"],
    ):
        config = resolved(preset_parse(command, *flags))
        assert config.superpixels.n_superpixels == 4096
        assert config == dataclasses.replace(
            lossless, superpixels=dataclasses.replace(lossless.superpixels, n_superpixels=4096)
        )
    # Setting a value back to the paper's under --preset lossless keeps it (it is not mistaken for "unset").
    config = resolved(preset_parse(command, "--preset", "lossless", "--label-resolution", "features"))
    assert config.label_resolution == "features" and config.alpha == 0.025
    # ... and a lossless value under --preset paper.
    config = resolved(preset_parse(command, "--preset", "paper", "--label-resolution", "image"))
    assert config.label_resolution == "image" and config.alpha == 0.05
    with pytest.raises(SystemExit) as e:
        preset_parse(command, "--preset", "huge")
    assert e.value.code == 2


def test_preset_in_python_and_a_preset_that_was_not_applied():
    from vqff_ns.export.exporter import ExportConfig
    from vqff_ns.quantize.stages import QUANTIZER_PRESETS
    from vqff_ns.scripts.vqff import resolve_preset

    export = Export(ExportConfig(load_config="c.yml", output="o.vqff"), preset="paper")
    assert resolve_preset(export.preset, export.config.quantizer) == QUANTIZER_PRESETS["paper"]
    assert export.checked_config().quantizer == QUANTIZER_PRESETS["paper"]
    assert resolve_preset("lossless", QuantizerConfig()) == QUANTIZER_PRESETS["lossless"]
    custom = QuantizerConfig(alpha=0.2)
    with pytest.raises(InputError, match="were both given"):
        resolve_preset("paper", custom)
    assert resolve_preset("lossless", custom) is custom
    # Parsed without parse_args (tyro alone), --preset could not reach the quantizer's defaults: refused, not ignored.
    raw = tyro.cli(Commands, args=["export", *REQUIRED["export"], "--preset", "paper"])
    with pytest.raises(InputError, match="was not applied"):
        resolve_preset(raw.preset, quantizer_of(raw))


def test_export_takes_superpixels_from_the_dataset_image_when_labels_live_at_its_resolution():
    from vqff_ns.export.exporter import ExportConfig
    from vqff_ns.quantize.stages import QUANTIZER_PRESETS

    paths = {"load_config": "c.yml", "output": "o.vqff"}
    assert ExportConfig(**paths).superpixel_image == "dataset"
    assert ExportConfig(**paths, quantizer=QUANTIZER_PRESETS["paper"]).superpixel_image == "rendered"
    assert ExportConfig(**paths, quantizer=QUANTIZER_PRESETS["lossless"]).superpixel_image == "dataset"
    kept = ExportConfig(**paths, quantizer=QUANTIZER_PRESETS["lossless"], superpixel_image="rendered")
    assert kept.superpixel_image == "rendered"


def test_export_takes_the_export_config_itself(monkeypatch):
    """``ns-vqff export`` parses into the library's ExportConfig (no re-typed copy): the flags of the old copy give
    the config they gave, every ExportConfig field has a flag, and that config is what export() runs."""
    from vqff_ns.export import exporter
    from vqff_ns.scripts import vqff as vqff_script
    from vqff_ns.scripts.vqff import parse_args

    given = {}

    def capture(config, progress, distributed):
        given["config"] = config
        raise SystemExit(0)

    monkeypatch.setattr(vqff_script, "export", capture)  # the name Export._run calls
    flags = "--no-overlap-superpixels --superpixel-workers 3 --superpixel-image dataset --split eval --downscale 2"
    flags += " --scales 0.5 1.0 --feature-sets clip --output-name feat --resume --alpha 0.2"
    flags += " --eval-num-rays-per-chunk 4096"  # a field the copy left out
    command = parse_args(["export", *REQUIRED["export"], *flags.split()])
    with pytest.raises(SystemExit):
        command._run(types.SimpleNamespace(is_main=True), command.checked_config())
    config = given["config"]
    assert type(config) is exporter.ExportConfig and type(config.quantizer) is QuantizerConfig
    assert config.overlap_superpixels is False and config.superpixel_workers == 3
    assert config.superpixel_image == "dataset" and config.split == "eval" and config.downscale == 2.0
    assert config.scales == [0.5, 1.0] and config.feature_sets == ["clip"] and config.output_name == "feat"
    assert config.resume is True and config.quantizer.alpha == 0.2 and config.eval_num_rays_per_chunk == 4096
    assert str(config.load_config) == "c.yml" and str(config.output) == "o.vqff"
    # No flags: the library's ExportConfig defaults, the quantizer on CUDA when there is one.
    default = parse_args(["export", *REQUIRED["export"]]).checked_config()
    assert default == exporter.ExportConfig(
        load_config=Path("c.yml"), output=Path("o.vqff"), quantizer=QuantizerConfig(device=default_device())
    )
    # --preset paper: the paper's quantizer, whose labels (at the features) take the rendered RGB.
    paper = parse_args(["export", *REQUIRED["export"], "--preset", "paper"]).checked_config()
    assert paper.quantizer.label_resolution == "features" and paper.superpixel_image == "rendered"
    # A bad value is refused by ExportConfig itself, through the one error boundary.
    with pytest.raises(InputError, match="--superpixel-workers must be >= 1"):
        parse_args(["export", *REQUIRED["export"], "--superpixel-workers", "0"]).checked_config()


@pytest.mark.parametrize("command", ["quantize", "export"])
def test_help_shows_the_presets_values(command, capsys):
    """``--preset paper --help`` shows the paper's values as the flags' defaults (tyro's default instances on the
    preset), the lossless preset's without it."""
    from vqff_ns.scripts.vqff import parse_args

    def help_text(*flags: str) -> str:
        with pytest.raises(SystemExit) as e:
            parse_args([command, *flags, "--help"])
        assert e.value.code == 0
        return " ".join(capsys.readouterr().out.replace("│", " ").split())

    paper, lossless = help_text("--preset", "paper"), help_text()
    for text, preset, alpha, init in [(paper, "paper", 0.05, "kmeans++"), (lossless, "lossless", 0.025, "'kmeans||'")]:
        assert f"(default: {preset})" in text
        assert "--alpha FLOAT " in text and f"(default: {alpha})" in text.split("--alpha FLOAT", 1)[1][:400]
        assert f"(default: {init})" in text.split("--kmeans-init", 1)[1][:400]
