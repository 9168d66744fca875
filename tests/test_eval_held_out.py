"""`ns-vqff eval --protocol ...` warns when a labelled frame was held out of the run's training (nerfstudio's
parsers hold out every 8th image / 10% by default; the peers score training views)."""

import json
from types import SimpleNamespace

import numpy as np
import torch

from vqff_ns.eval import sources
from vqff_ns.eval.sources import held_out_warnings, training_frame_names

torch.set_num_threads(1)


def _pipeline(names):
    outputs = SimpleNamespace(image_filenames=[f"/data/images/{n}.jpg" for n in names])
    return SimpleNamespace(datamanager=SimpleNamespace(train_dataparser_outputs=outputs))


def test_held_out_warnings_by_protocol():
    trained = training_frame_names(_pipeline(["frame_00000", "frame_00002"]))
    assert trained == {"frame_00000", "frame_00002"} and training_frame_names(SimpleNamespace()) is None
    lines = held_out_warnings({"lerf-ovs": ["frame_00000", "frame_00001"], "3d-ovs": ["frame_00002"]}, trained)
    assert len(lines) == 1 and lines[0].startswith("lerf-ovs: 1 of the 2") and "--eval-mode all" in lines[0]
    lines = held_out_warnings({"lerf-mask": ["frame_00002", "frame_00003"]}, trained)  # its views are novel
    assert len(lines) == 1 and "trained on 1 of the 2 test views" in lines[0]
    assert held_out_warnings({"lerf-ovs": ["frame_00001"]}, None) == []


def test_run_peers_warns_for_a_run_that_held_a_labelled_frame_out(tmp_path, monkeypatch, capsys):
    """The --load-config wiring, with the run replaced by the precomputed maps and a pipeline that trained on frames
    0 and 2 only (as nerfstudio-data's 90% would leave out some): labelled frames 1 and 3 are reported."""
    from test_eval_scenes import _scene

    from vqff_ns.eval import cli
    from vqff_ns.eval.cli import run_peers
    from vqff_ns.eval.config import EvalConfig, LERFOVSConfig
    from vqff_ns.vqff import VQFeatureField

    scene = _scene(tmp_path, 0)
    np.savez(tmp_path / "phrases.npz", **dict(zip(scene.instance_names, scene.embeddings, strict=True)))
    np.save(tmp_path / "neg.npy", scene.embeddings.mean(0, keepdims=True))
    (tmp_path / "config.yml").write_text("unused")

    def fake_rendered(vqff, load_config, output_dir):
        return sources.precomputed_source(vqff, tmp_path / "scene" / "features", None, None), _pipeline(
            ["frame_00000", "frame_00002"]
        )

    monkeypatch.setattr(cli, "rendered_source", fake_rendered)  # where run_peers looks it up
    sub = LERFOVSConfig(label_dir=tmp_path / "label", kernel=3, majority_radius=1)
    sub.embeddings, sub.negatives = tmp_path / "phrases.npz", tmp_path / "neg.npy"
    config = EvalConfig(
        output_dir=tmp_path / "eval", protocol="lerf-ovs", vqff=tmp_path / "scene.vqff", load_config=tmp_path / "config.yml",
        lerf_ovs=sub,
    )  # fmt: skip
    assert VQFeatureField.load(tmp_path / "scene.vqff").num_frames == 4
    report = run_peers(config, progress=False)
    assert len(report["warnings"]) == 1 and "2 of the 2 labelled frames were held out" in report["warnings"][0]
    assert "warning:" in capsys.readouterr().out
    assert "**Warning**: lerf-ovs: 2 of the 2" in (tmp_path / "eval" / "peers_report.md").read_text()
    assert json.loads((tmp_path / "eval" / "peers_report.json").read_text())["warnings"] == report["warnings"]
