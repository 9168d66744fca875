"""Defaults that fit any capture (issue 26): every default of ``ns-vqff quantize`` and ``query`` runs on captures from
64x64 to 1440x1080; a default that cannot fit (the superpixel count) gives way to the label maps, said once and
recorded in the file; a value given that cannot work is refused as before. (``export``'s defaults on a trained
96x128 capture: tests/test_export.py.)"""

from __future__ import annotations

import json

import numpy as np
import pytest
from PIL import Image

from vqff_ns.quantize.config import QUANTIZER_PRESETS, QuantizerConfig
from vqff_ns.quantize.superpixels import DEFAULT_SUPERPIXELS, MIN_PIXELS_PER_SUPERPIXEL, SuperpixelConfig
from vqff_ns.scripts.vqff import parse_args, run
from vqff_ns.vqff import VQFeatureField

FEATURE_DIM = 4
FRAMES = 2
EMBEDDINGS = np.eye(3, FEATURE_DIM, dtype=np.float32)


def write_capture(root, height: int, width: int, downscale: int = 4):
    """FRAMES images of height x width (three colour blocks, one moving) with [1, h, w, FEATURE_DIM] feature maps at
    1/downscale (each block its own unit embedding); returns (images_dir, features_dir)."""
    images, features = root / "images", root / "features"
    images.mkdir(parents=True)
    features.mkdir()
    h, w = max(1, height // downscale), max(1, width // downscale)
    rng = np.random.default_rng(height * width)
    colours = np.array([[200, 40, 40], [40, 200, 40], [40, 40, 200]], np.uint8)
    for i in range(FRAMES):
        regions = np.zeros((height, width), np.int64)
        regions[:, width // 3 + i * width // 16 :] = 1
        regions[height // 2 :, : width // 4] = 2
        image = colours[regions] + rng.integers(0, 10, (height, width, 3), dtype=np.uint8)
        Image.fromarray(image).save(images / f"frame_{i:03d}.png")
        small = regions[(np.arange(h) * height) // h][:, (np.arange(w) * width) // w]
        np.save(features / f"frame_{i:03d}.npy", EMBEDDINGS[small][None])
    return images, features


def cli(*args) -> int:
    return run(parse_args([str(a) for a in args]))


# 64x64 up to 1440x1080 (W x H): the capture sizes issue 26 names, with a LERF-like and a phone-like one between.
SIZES = [(64, 64), (96, 128), (480, 640), (1080, 1440)]


@pytest.mark.parametrize(("height", "width"), SIZES, ids=[f"{w}x{h}" for h, w in SIZES])
def test_quantize_and_query_defaults_run_on_any_capture(height, width, tmp_path, capsys):
    images, features = write_capture(tmp_path / "capture", height, width)
    out = tmp_path / "default.vqff"
    assert cli("quantize", "--images-dir", images, "--features-dir", features, "--output", out, "--device", "cpu") == 0
    vqff = VQFeatureField.load(out)
    pixels = height * width  # the default (lossless) labels live at the image's resolution
    assert vqff.image_size == (height, width)
    used = vqff.metadata["quantization"]["superpixels"]["n_superpixels"]
    assert used == min(DEFAULT_SUPERPIXELS["image"], pixels // MIN_PIXELS_PER_SUPERPIXEL["image"])
    assert ("adapted_defaults" in vqff.metadata) == (pixels // 4 < DEFAULT_SUPERPIXELS["image"])
    # The paper preset: labels at the 1/4 feature maps, its 1024 capped to their pixels where they are fewer.
    paper = tmp_path / "paper.vqff"
    capsys.readouterr()
    assert (
        cli("quantize", "--images-dir", images, "--features-dir", features, "--output", paper, "--preset", "paper") == 0
    )
    said = " ".join(capsys.readouterr().out.split())
    vqff_paper = VQFeatureField.load(paper)
    h, w = height // 4, width // 4
    assert vqff_paper.image_size == (h, w)
    expected = min(1024, h * w)
    assert vqff_paper.metadata["quantization"]["superpixels"]["n_superpixels"] == expected
    assert vqff_paper.superpixel_counts.shape[1] <= h * w  # SLIC makes about, not exactly, the count asked
    if h * w < 1024:
        record = {"asked": None, "default": 1024, "used": h * w, "label_size": [h, w]}
        assert vqff_paper.metadata["adapted_defaults"] == {"n_superpixels": record}
        note = f"note: the default 1024 superpixels are too many for the {h * w} pixels of the {h}x{w} label maps"
        assert said.count(note) == 1, said  # once for the run, not per frame
    else:
        assert "adapted_defaults" not in vqff_paper.metadata and "note:" not in said
    # query with its defaults (threshold, feature set, overlays from the recorded images) on both files; features of
    # no encoder need their negatives given.
    np.save(tmp_path / "q.npy", EMBEDDINGS[1])
    np.save(tmp_path / "neg.npy", EMBEDDINGS[[0, 2]])
    for name, file in (("default", out), ("paper", paper)):
        masks = tmp_path / f"masks_{name}"
        query = ["--vqff", file, "--output-dir", masks, "--embedding", tmp_path / "q.npy"]
        assert cli("query", *query, "--negatives", tmp_path / "neg.npy") == 0
        summary = json.loads((masks / "summary.json").read_text())
        assert summary, name
        mask = np.asarray(Image.open(masks / "frame_000.png"))
        assert mask.shape == VQFeatureField.load(file).image_size
        assert mask.any() and not mask.all()  # the green block, not everything


@pytest.mark.parametrize(
    ("flags", "message"),
    [
        (["--n-superpixels", "5000"], "--n-superpixels 5000 is more than the 4096 pixels of the 64x64 label maps"),
        (
            ["--preset", "paper", "--n-superpixels", "1024"],
            "--n-superpixels 1024 is more than the 256 pixels of the 16x16 label maps",
        ),
        (
            ["--local-quantizer", "patch", "--patch-size", "17"],
            "--patch-size 17 is larger than the 16x16 feature maps",
        ),
    ],
)
def test_a_value_given_that_cannot_work_is_still_refused(flags, message, tmp_path, capsys):
    images, features = write_capture(tmp_path / "capture", 64, 64)
    out = tmp_path / "x.vqff"
    assert cli("quantize", "--images-dir", images, "--features-dir", features, "--output", out, *flags) == 2
    said = " ".join(capsys.readouterr().out.split())
    assert said.count("error:") == 1 and message in said, said
    assert not out.exists() and not (tmp_path / "x.vqff.parts").exists()


def test_fitted_resolves_defaults_and_keeps_given_values():
    lossless, paper = QUANTIZER_PRESETS["lossless"], QUANTIZER_PRESETS["paper"]
    assert lossless == QuantizerConfig()  # the library's defaults are the CLI's
    used, adapted = lossless.fitted(48, 64, (12, 16))  # image-resolution labels: at least 4 pixels per superpixel
    assert (used.superpixels.n_superpixels, used.superpixels.compactness) == (768, 20.0)
    assert adapted == {"n_superpixels": {"asked": None, "default": 2048, "used": 768, "label_size": [48, 64]}}
    used, adapted = paper.fitted(120, 160, (120, 160))
    assert (used.superpixels.n_superpixels, used.superpixels.compactness, adapted) == (1024, 5.0, {})
    # The patch grid lives on the feature maps: the features' default count even with label_resolution 'image'.
    patch, _ = QuantizerConfig(local_quantizer="patch").fitted(120, 160, (120, 160))
    assert patch.superpixels.n_superpixels == 1024
    given = QuantizerConfig(superpixels=SuperpixelConfig(300, 7.5, split_fraction=0.25))
    used, adapted = given.fitted(24, 32, (24, 32))
    assert used == given and adapted == {}
    with pytest.raises(ValueError, match="--n-superpixels 300 is more than the 256 pixels of the 16x16"):
        given.fitted(16, 16, (16, 16))
    # The paper preset records what it always did on maps its count fits (its files are byte-identical).
    assert paper.fitted(120, 160, (120, 160))[0].to_dict()["superpixels"] == {
        "n_superpixels": 1024,
        "compactness": 5.0,
        "backend": "skimage",
    }
