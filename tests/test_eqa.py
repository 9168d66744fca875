"""Relevant-frame selection for EQA (vqff_ns.eqa): the paper's selection rule, keyword extraction, outputs, batch.

The scene: the synthetic room with text-encoder embeddings (tiny CLIP, random weights, as in the demo), quantized
once per module. Its cameras use a 25 degree field of view instead of 60 so that every object leaves the view for
part of the orbit (with 60 degrees every object is in every frame, and no selection could beat uniform striding).

Two settings differ from the paper's, both because of the test encoder and the tiny frames:
- relevancy threshold 0.85 instead of 0.5: random-weight CLIP puts every short text close to every other, so
  background reaches ~0.8 against the canonical negatives (``vqff_ns.recipes.demo.RANDOM_WEIGHTS_THRESHOLD``);
- min_area 2% instead of 10%: objects in a 72x96 frame cover 1-26% of it (at 10% only 3-10 frames per object pass,
  and two objects never reach it); 2% = 138 pixels still rejects the stray superpixels of a wrong object.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
import socket
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import tyro
from PIL import Image

from vqff_ns.devices import torch_threads
from vqff_ns.eqa.config import OutputConfig, SelectionConfig
from vqff_ns.eqa.keywords import (
    PAPER_KEYWORD_PROMPT,
    ChatEndpointError,
    ChatKeywordExtractorConfig,
    RuleKeywordExtractor,
    clean_keyword_reply,
)
from vqff_ns.eqa.selection import select_frames, select_relevant_frames, uniform_indices

THRESHOLD = 0.85  # random-weight CLIP (module docstring)
MIN_AREA = 0.02  # tiny frames (module docstring)
VISIBLE_PIXELS = 20  # ground truth: the object covers at least this many pixels at feature resolution
QUESTIONS = {  # question -> the object it is about (and the CLIP query the rules must extract)
    "Where is the cat?": "cat",
    "Is the coffee cup empty?": "coffee cup",
    "What is the astronaut made of?": "astronaut",
    "What colour is the rocket?": "rocket",
    "How many coins are there?": "coins",
}


# ---------------------------------------------------------------------- the scene, quantized once
@pytest.fixture(scope="module")
def eqa_scene(tmp_path_factory):
    # One torch thread: on a shared 2-core machine the thread pool's spinning makes k-means 5-10x slower.
    with torch_threads(1):
        return _build_scene(tmp_path_factory.mktemp("eqa"))


def _build_scene(root: Path) -> SimpleNamespace:
    import torch

    from vqff_ns.data.precomputed import PrecomputedFeatures
    from vqff_ns.encoders import OpenCLIPEncoderConfig
    from vqff_ns.quantize.quantizer import FeatureSetInfo, QuantizerConfig, quantize_frames
    from vqff_ns.quantize.superpixels import SuperpixelConfig
    from vqff_ns.synthetic import SyntheticScene, SyntheticSceneConfig

    encoder = OpenCLIPEncoderConfig(model_name="vqff-tiny-clip", pretrained=None).setup(device="cpu")
    config = SyntheticSceneConfig(
        num_frames=24, image_height=72, image_width=96, num_scales=3, feature_dim=encoder.dim, fov_degrees=25.0
    )
    names = SyntheticScene(config).instance_names
    with torch.no_grad():
        text = encoder.encode_text(names).float().cpu().numpy()
    scene = SyntheticScene(config, embeddings=dict(zip(names, text, strict=True)))
    scene_dir = scene.write(root / "scene", write_features=True)
    source = PrecomputedFeatures(scene_dir / "images", scene_dir / "features", set_name="clip")
    vqff_path = root / "scene.vqff"
    quantize_frames(
        source.frame,
        len(source),
        {"clip": FeatureSetInfo(scales=[float(s) for s in scene.scales], encoder=encoder.spec())},
        QuantizerConfig(superpixels=SuperpixelConfig(n_superpixels=512)),
        vqff_path,
        metadata={"images_dir": str((scene_dir / "images").resolve())},
        progress=False,
    )
    ids = np.stack([scene.instance_ids_at_feature_resolution(i) for i in range(scene.num_frames)])
    visible = {name: (ids == scene.instance_names.index(name)).sum(axis=(1, 2)) for name in scene.object_names}
    # From here on only the .vqff (and the images, for copies) exist: nothing can render or read features.
    shutil.rmtree(scene_dir / "features")
    return SimpleNamespace(vqff_path=vqff_path, scene_dir=scene_dir, scene=scene, visible=visible)


@pytest.fixture(scope="module")
def vqff(eqa_scene):
    from vqff_ns.vqff import VQFeatureField

    return VQFeatureField.load(eqa_scene.vqff_path)


# ---------------------------------------------------------------------- selection on the synthetic scene
def test_questions_about_each_object_select_frames_where_it_is_visible(eqa_scene, vqff):
    n = vqff.num_frames
    report = {}
    for question, name in QUESTIONS.items():
        result = select_relevant_frames(vqff, question, config=SelectionConfig(threshold=THRESHOLD, min_area=MIN_AREA))
        assert result.keywords == name
        visible = eqa_scene.visible[name] >= VISIBLE_PIXELS
        assert not visible.all()  # the scene is built so: each object leaves the view
        chosen = np.asarray(result.indices)
        precision = float(visible[chosen].mean())
        # Frames where the object is large are found (recall on frames where it covers >= 2x min_area).
        large = np.flatnonzero(eqa_scene.visible[name] >= 2 * MIN_AREA * vqff.labels[0].size)
        recall = float(np.isin(large, chosen).mean())
        report[name] = (precision, len(chosen), recall)
        assert not result.selection.fallback
        assert precision >= 0.9, (name, chosen, eqa_scene.visible[name])
        assert recall >= 0.8, (name, large, chosen)
        assert len(chosen) < result.selection.baseline_count == min(50, n)  # fewer than the uniform baseline
        assert list(chosen) == sorted(chosen)  # time order for the VLM
    mean_precision = np.mean([p for p, _, _ in report.values()])
    reduction = len(QUESTIONS) * min(50, n) / sum(k for _, k, _ in report.values())
    print(
        f"\nEQA selection on the synthetic scene: {report}; mean precision {mean_precision:.3f}, {reduction:.2f}x fewer"
    )
    assert mean_precision >= 0.95
    assert reduction > 1.3


def test_max_frames_cap_takes_half_from_the_largest_masks(eqa_scene, vqff):
    result = select_relevant_frames(
        vqff, "Where is the cat?", config=SelectionConfig(max_frames=6, threshold=THRESHOLD, min_area=MIN_AREA)
    )
    s = result.selection
    assert s.num_selected == 6 and len(s.relevant) > 6
    assert s.groups.count("top") == 3 and s.groups.count("bottom") == 3
    top = [i for i, g in zip(s.indices, s.groups, strict=True) if g == "top"]
    bottom = [i for i, g in zip(s.indices, s.groups, strict=True) if g == "bottom"]
    assert min(result.area_fraction[top]) >= max(result.area_fraction[bottom])
    assert (eqa_scene.visible["cat"][list(s.indices)] >= VISIBLE_PIXELS).all()


def test_uniform_fallback_when_nothing_is_relevant(vqff):
    result = select_relevant_frames(
        vqff, "Is the microwave door closed?", config=SelectionConfig(threshold=THRESHOLD, min_area=MIN_AREA)
    )
    assert result.keywords == "microwave door"  # embedded as one text
    assert result.selection.fallback and result.selection.relevant == ()
    assert list(result.indices) == list(range(24)) and set(result.selection.groups) == {"uniform"}
    few = select_relevant_frames(
        vqff, "Is the microwave door closed?", config=SelectionConfig(max_frames=5, threshold=THRESHOLD)
    )
    assert list(few.indices) == [0, 6, 12, 17, 23]
    # A question that is only filler gives no query at all: the baseline, without querying.
    empty = select_relevant_frames(vqff, "What is this?", config=SelectionConfig(max_frames=5))
    assert empty.keywords == "" and empty.query is None and list(empty.indices) == [0, 6, 12, 17, 23]


def test_explicit_keywords_and_engine_reuse(eqa_scene, vqff):
    from vqff_ns.query.masks import QueryEngine

    engine = QueryEngine(vqff)
    a = select_relevant_frames(
        vqff,
        "Anything about it?",
        keywords="rocket",
        engine=engine,
        config=SelectionConfig(threshold=THRESHOLD, min_area=MIN_AREA),
    )
    b = select_relevant_frames(
        vqff,
        "What colour is the rocket?",
        engine=engine,
        config=SelectionConfig(threshold=THRESHOLD, min_area=MIN_AREA),
    )
    assert a.keywords == "rocket" and a.indices == b.indices  # deterministic
    from_path = select_relevant_frames(
        eqa_scene.vqff_path, "Where is the rocket?", config=SelectionConfig(threshold=THRESHOLD, min_area=MIN_AREA)
    )
    assert from_path.indices == a.indices
    other = QueryEngine(type(vqff).load(eqa_scene.vqff_path))
    with pytest.raises(ValueError, match="different VQ-FF"):
        select_relevant_frames(vqff, "cat?", keywords="cat", engine=other)


def test_whole_scene_selection_runs_from_the_vqff_alone(eqa_scene, tmp_path, monkeypatch):
    """Features were deleted by the fixture; here every render/decode/feature path is also made to fail."""
    from vqff_ns.data.precomputed import PrecomputedFeatures
    from vqff_ns.eqa.openeqa import EQABatchConfig, run_eqa_batch
    from vqff_ns.query import masks
    from vqff_ns.synthetic import SyntheticScene
    from vqff_ns.vqff import VQFeatureField

    def forbidden(*args, **kwargs):
        raise AssertionError("frame selection must not render, decode or read feature maps")

    for owner, name in [
        (SyntheticScene, "render_frame"),
        (SyntheticScene, "_features"),
        (PrecomputedFeatures, "features"),
        (VQFeatureField, "decode"),
        (masks, "dense_relevancy"),
    ]:
        monkeypatch.setattr(owner, name, forbidden)
    assert not (eqa_scene.scene_dir / "features").exists()
    only = tmp_path / "vqffs" / "synthetic-v0"
    only.mkdir(parents=True)
    shutil.copy(eqa_scene.vqff_path, only / "room.vqff")
    questions = [
        {"question_id": f"q{k}", "question": q, "episode_history": "synthetic-v0/room"} for k, q in enumerate(QUESTIONS)
    ]
    (tmp_path / "questions.json").write_text(json.dumps(questions))
    config = EQABatchConfig(
        vqff_dir=tmp_path / "vqffs",
        selection=SelectionConfig(threshold=THRESHOLD, min_area=MIN_AREA),
        output=OutputConfig(frames="none", contact_sheet=False),
    )
    report = run_eqa_batch(tmp_path / "questions.json", tmp_path / "out", config)
    assert [r["keywords"] for r in report.records] == list(QUESTIONS.values())
    assert all(r["mode"] == "relevant" for r in report.records)
    assert report.mean_frame_reduction > 1.3
    # Its time (codebook scores, no pixels): benchmarks/timing_benchmark.py eqa.


# ---------------------------------------------------------------------- the pure selection rule
def test_select_frames_hand_computed():
    area = [0.5, 0.0, 0.2, 0.3, 0.05, 0.9, 0.15, 0.12]
    s = select_frames(area, max_frames=4, min_area=0.10)
    # relevant by area: 5 (.9), 0 (.5), 3 (.3) | 2 (.2), 6 (.15), 7 (.12); 1 and 4 are below 10%.
    assert s.relevant == (5, 0, 3, 2, 6, 7)
    # top half in time order [0, 3, 5] -> 2 strided: 0, 5; bottom [2, 6, 7] -> 2, 7.
    assert s.indices == (0, 2, 5, 7) and s.groups == ("top", "bottom", "top", "bottom")
    assert not s.fallback and s.baseline_count == 4 and s.frame_reduction == 1.0
    # Under the cap every relevant frame is taken; an odd count gives the top half the middle frame.
    s = select_frames(area, max_frames=50, min_area=0.10)
    assert s.indices == (0, 2, 3, 5, 6, 7)
    assert dict(zip(s.indices, s.groups, strict=True)) == {
        5: "top",
        0: "top",
        3: "top",
        2: "bottom",
        6: "bottom",
        7: "bottom",
    }
    s = select_frames([0.4, 0.3, 0.2, 0.1, 0.6], max_frames=50, min_area=0.10)
    assert dict(zip(s.indices, s.groups, strict=True)) == {4: "top", 0: "top", 1: "top", 2: "bottom", 3: "bottom"}
    assert s.frame_reduction == 1.0  # 5 frames, all relevant: as many as the baseline


def test_select_frames_samples_uniformly_within_each_half():
    area = np.r_[np.linspace(0.9, 0.5, 10), np.linspace(0.4, 0.2, 10)]  # frames 0-9 are the top half
    assert select_frames(area, max_frames=4).indices == (0, 9, 10, 19)
    s = select_frames(area, max_frames=5)  # odd cap: 3 from the top (0, 4.5 -> 5, 9), 2 from the bottom
    assert s.indices == (0, 5, 9, 10, 19) and s.groups == ("top",) * 3 + ("bottom",) * 2
    # Halves are by area, sampling is by time: interleaved areas give interleaved halves.
    area = np.where(np.arange(20) % 2 == 0, 0.8, 0.3)
    s = select_frames(area, max_frames=4)
    assert s.indices == (0, 1, 18, 19) and s.groups == ("top", "bottom", "top", "bottom")


def test_select_frames_cap_ties_and_boundaries():
    s = select_frames(np.linspace(1.0, 0.11, 100), max_frames=50)
    assert s.num_selected == 50 and s.groups.count("top") == 25 and s.groups.count("bottom") == 25
    s = select_frames(np.full(20, 0.5), max_frames=7)
    assert s.num_selected == 7 and s.groups.count("top") == 4  # ties: by frame index -> top half = frames 0-9
    assert s.indices == (0, 3, 6, 9, 10, 15, 19)
    # Equal areas: the higher score ranks first.
    s = select_frames([0.5, 0.5, 0.5, 0.5], scores=[0.1, 0.9, 0.2, 0.8], max_frames=50)
    assert s.relevant == (1, 3, 2, 0) and dict(zip(s.indices, s.groups, strict=True))[3] == "top"
    # A mask of exactly min_area counts; an empty mask never does, even with min_area 0.
    assert select_frames([0.1, 0.0999, 0.0], min_area=0.1).relevant == (0,)
    assert select_frames([0.0, 0.2, 0.0], min_area=0.0).relevant == (1,)
    assert select_frames([0.3, 0.2], max_frames=1).indices == (0,)
    assert select_frames([0.2, 0.3], max_frames=1).indices == (1,)


def test_select_frames_fallback_and_validation():
    s = select_frames(np.full(30, 0.05), max_frames=4)
    assert s.fallback and s.indices == tuple(uniform_indices(30, 4)) == (0, 10, 19, 29)
    assert s.groups == ("uniform",) * 4 and s.frame_reduction == 1.0
    assert select_frames(np.zeros(3), max_frames=50).indices == (0, 1, 2)
    for kwargs, message in [
        ({"area_fraction": np.zeros((2, 3))}, "one value per frame"),
        ({"area_fraction": [0.1, 0.2], "scores": [0.1]}, "scores must be"),
        ({"area_fraction": [0.1], "max_frames": 0}, "positive integer"),
        ({"area_fraction": [0.1], "min_area": 10.0}, "fraction of the frame"),
        ({"area_fraction": [np.nan]}, "finite"),
    ]:
        with pytest.raises(ValueError, match=message):
            select_frames(**kwargs)


def test_uniform_indices_match_openeqa_striding():
    assert uniform_indices(10, 4) == [0, 3, 6, 9]
    assert uniform_indices(3, 5) == [0, 1, 2] and uniform_indices(5, 1) == [0] and uniform_indices(0, 3) == []
    for n, k in [(300, 50), (120, 50), (51, 50), (1000, 7)]:
        ours = uniform_indices(n, k)
        assert len(set(ours)) == k and ours == sorted(ours) and ours[0] == 0 and ours[-1] == n - 1
        openeqa = np.round(np.linspace(0, n - 1, k)).astype(int)  # their baseline; differs only at .5 ties
        assert np.abs(np.asarray(ours) - openeqa).max() <= 1


# ---------------------------------------------------------------------- keywords
@pytest.mark.parametrize(
    "question, query",
    [
        ("Is the microwave door closed?", "microwave door"),
        ("What color is the staircase railing?", "staircase railing"),  # the paper's example
        (
            "What is in between the two picture frames on the blue wall in the living room?",
            "picture frames blue wall living room",
        ),
        ("What is on the table next to the sofa?", "table sofa"),  # both objects, no relation
        ("What is the white object on the wall above the TV?", "white object wall tv"),  # documented difference
        ("Where did I leave my keys?", "keys"),
        ("Is there a red book on the shelf?", "red book shelf"),
        ("What is hanging on the bedroom's door?", "bedroom door"),
        ("Is the stove turned off?", "stove"),
        ("What is this?", ""),
        *QUESTIONS.items(),
    ],
)
def test_rule_keyword_extractor(question, query):
    assert RuleKeywordExtractor().extract(question) == query


def test_rule_keyword_extractor_word_lists():
    assert RuleKeywordExtractor(extra_stop_words=["house"]).extract("What is in front of the house?") == ""
    assert RuleKeywordExtractor(keep_words=["top"]).extract("What is on the top shelf?") == "top shelf"
    with pytest.raises(ValueError, match="string"):
        RuleKeywordExtractor().extract(None)


class _FakeChat:
    """An OpenAI-compatible endpoint on 127.0.0.1: replies from a queue, records requests, stops by itself."""

    def __init__(self, lifetime_s: float = 60.0):
        self.replies: list[tuple[int, bytes, float]] = []
        self.requests: list[dict] = []
        fake = self

        class Handler(BaseHTTPRequestHandler):
            def do_POST(self):
                body = self.rfile.read(int(self.headers["Content-Length"]))
                fake.requests.append({"path": self.path, "headers": dict(self.headers), "json": json.loads(body)})
                status, reply, delay = fake.replies.pop(0) if fake.replies else (500, b"no reply queued", 0.0)
                time.sleep(delay)
                try:
                    self.send_response(status)
                    self.send_header("Content-Type", "application/json")
                    self.send_header("Content-Length", str(len(reply)))
                    self.end_headers()
                    self.wfile.write(reply)
                except (BrokenPipeError, ConnectionResetError):  # the client gave up (timeout test)
                    pass

            def log_message(self, *args):
                pass

        self.server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.server.daemon_threads = True
        self.url = f"http://127.0.0.1:{self.server.server_address[1]}/v1"
        self.thread = threading.Thread(target=self.server.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True)
        self.watchdog = threading.Timer(lifetime_s, self.server.shutdown)  # bounded even if a test hangs
        self.watchdog.daemon = True

    def reply(self, content=None, status=200, raw=None, delay=0.0):
        body = (
            raw
            if raw is not None
            else json.dumps({"choices": [{"message": {"role": "assistant", "content": content}}]}).encode()
        )
        self.replies.append((status, body, delay))

    def __enter__(self):
        self.thread.start()
        self.watchdog.start()
        return self

    def __exit__(self, *exc):
        self.watchdog.cancel()
        self.server.shutdown()
        self.server.server_close()
        self.thread.join(timeout=5)


@pytest.fixture
def fake_chat():
    with _FakeChat() as fake:
        yield fake


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_chat_keyword_extractor_against_a_local_server(fake_chat, monkeypatch):
    monkeypatch.setenv("VQFF_TEST_KEY", "sk-test")
    extractor = ChatKeywordExtractorConfig(
        base_url=fake_chat.url, model="tiny-llm", api_key_env="VQFF_TEST_KEY", timeout_s=5
    ).setup()
    fake_chat.reply("A: microwave door.\n")
    assert extractor.extract("Is the microwave door closed?") == "microwave door"
    request = fake_chat.requests[-1]
    assert request["path"] == "/v1/chat/completions"
    assert request["headers"]["Authorization"] == "Bearer sk-test"
    assert request["json"]["model"] == "tiny-llm" and request["json"]["temperature"] == 0.0
    prompt = request["json"]["messages"][0]["content"]
    assert prompt == PAPER_KEYWORD_PROMPT.replace("{question}", "Is the microwave door closed?")
    assert "A: staircase railing" in prompt and prompt.endswith("Q: Is the microwave door closed?\nA:")
    # Content parts (some servers) and no key set: no Authorization header.
    monkeypatch.delenv("VQFF_TEST_KEY")
    fake_chat.reply([{"type": "text", "text": "staircase railing"}])
    assert extractor.extract("What color is the staircase railing?") == "staircase railing"
    assert "Authorization" not in fake_chat.requests[-1]["headers"]


def test_chat_keyword_extractor_errors(fake_chat, tmp_path):
    extractor = ChatKeywordExtractorConfig(base_url=fake_chat.url, timeout_s=5).setup()
    fake_chat.reply(raw=b"<html>not an API</html>")
    with pytest.raises(ChatEndpointError, match="did not reply with an OpenAI chat completion"):
        extractor.extract("Where is the cat?")
    fake_chat.reply(raw=json.dumps({"choices": []}).encode())
    with pytest.raises(ChatEndpointError, match=r"choices\[0\]"):
        extractor.extract("Where is the cat?")
    fake_chat.reply("   \n")
    with pytest.raises(ChatEndpointError, match="without a query"):
        extractor.extract("Where is the cat?")
    fake_chat.reply(status=401, raw=b'{"error": "bad key"}')
    with pytest.raises(ChatEndpointError, match="HTTP 401.*API key"):
        extractor.extract("Where is the cat?")
    # Too slow: the timeout, not a hang.
    slow = ChatKeywordExtractorConfig(base_url=fake_chat.url, timeout_s=0.3).setup()
    fake_chat.reply("cat", delay=1.5)
    with pytest.raises(ChatEndpointError, match="could not reach"):  # the reply would have come after 1.5 s
        slow.extract("Where is the cat?")
    # Nothing listening.
    dead = ChatKeywordExtractorConfig(base_url=f"http://127.0.0.1:{_free_port()}/v1", timeout_s=2).setup()
    with pytest.raises(ChatEndpointError, match="could not reach the chat endpoint .* check the base URL"):
        dead.extract("Where is the cat?")
    # Configuration mistakes.
    with pytest.raises(ValueError, match="http"):
        ChatKeywordExtractorConfig(base_url="localhost:8000").setup()
    (tmp_path / "bad.txt").write_text("no placeholder here")
    with pytest.raises(ValueError, match="placeholder"):
        ChatKeywordExtractorConfig(prompt_template=tmp_path / "bad.txt").setup()
    with pytest.raises(FileNotFoundError):
        ChatKeywordExtractorConfig(prompt_template=tmp_path / "missing.txt").setup()
    (tmp_path / "mine.txt").write_text("Objects only, JSON {braces} are fine.\nQ: {question}\nA:")
    mine = ChatKeywordExtractorConfig(base_url=fake_chat.url, prompt_template=tmp_path / "mine.txt").setup()
    fake_chat.reply("`cat`")
    assert mine.extract("Where is the cat?") == "cat"
    assert fake_chat.requests[-1]["json"]["messages"][0]["content"].startswith("Objects only, JSON {braces}")


def test_clean_keyword_reply():
    assert clean_keyword_reply('\n  Query: "white object TV".\nExplanation: ...') == "white object TV"
    assert clean_keyword_reply("**coffee cup**") == "coffee cup"
    assert clean_keyword_reply("") == ""


def test_chat_extractor_drives_the_selection(fake_chat, vqff, eqa_scene):
    extractor = ChatKeywordExtractorConfig(base_url=fake_chat.url, timeout_s=5).setup()
    fake_chat.reply("rocket")
    result = select_relevant_frames(
        vqff,
        "What colour is it, the tall thing?",
        extractor=extractor,
        config=SelectionConfig(threshold=THRESHOLD, min_area=MIN_AREA),
    )
    assert result.keywords == "rocket"
    assert (eqa_scene.visible["rocket"][list(result.indices)] >= VISIBLE_PIXELS).mean() >= 0.9


# ---------------------------------------------------------------------- CLI and outputs
def _cli(command_type, *args):
    from vqff_ns.scripts.vqff import run

    return run(tyro.cli(command_type, args=[str(a) for a in args]))


def test_select_frames_cli_writes_json_frames_and_contact_sheet(eqa_scene, tmp_path, capsys):
    from vqff_ns.eqa.cli import SelectFrames

    out = tmp_path / "sel"
    assert (
        _cli(
            SelectFrames,
            "--vqff",
            eqa_scene.vqff_path,
            "--question",
            "Where is the cat?",
            "--output-dir",
            out,
            "--threshold",
            THRESHOLD,
            "--min-area",
            MIN_AREA,
            "--max-frames",
            8,
        )
        == 0
    )
    assert "select-frames" in capsys.readouterr().out
    record = json.loads((out / "selection.json").read_text())
    assert record["keywords"] == "cat" and record["mode"] == "relevant" and record["num_selected"] == 8
    assert len(record["all_frames"]) == 24 and record["uniform_baseline"] == 8
    files = sorted((out / "frames").iterdir())
    assert [f.name for f in files] == [s["file"].split("/")[-1] for s in record["selected"]]
    for entry in record["selected"]:
        assert {"rank", "name", "group", "area_fraction", "mask_area", "max_relevancy"} <= set(entry)
        assert entry["area_fraction"] >= MIN_AREA and entry["group"] in ("top", "bottom")
        source = eqa_scene.scene_dir / "images" / f"{entry['name']}.png"
        assert (out / entry["file"]).read_bytes() == source.read_bytes()
    assert [s["index"] for s in record["selected"]] == sorted(s["index"] for s in record["selected"])
    sheet = np.asarray(Image.open(out / "contact_sheet.png"))
    assert sheet.ndim == 3 and sheet.shape[1] > 6 * 192  # 6 columns of 192-pixel tiles

    # Re-running into the folder replaces the previous frames; symlinks point at the originals.
    assert (
        _cli(
            SelectFrames,
            "--vqff",
            eqa_scene.vqff_path,
            "--question",
            "What colour is the rocket?",
            "--output-dir",
            out,
            "--threshold",
            THRESHOLD,
            "--min-area",
            MIN_AREA,
            "--max-frames",
            4,
            "--frames",
            "symlink",
            "--no-contact-sheet",
        )
        == 0
    )
    record = json.loads((out / "selection.json").read_text())
    links = sorted((out / "frames").iterdir())
    assert len(links) == 4 and all(p.is_symlink() for p in links) and record["keywords"] == "rocket"
    assert record["contact_sheet"] is None

    # --frames none with a moved images folder: the JSON and a masks-only contact sheet still come out.
    assert (
        _cli(
            SelectFrames,
            "--vqff",
            eqa_scene.vqff_path,
            "--question",
            "Anything?",
            "--keywords",
            "coffee cup",
            "--output-dir",
            tmp_path / "none",
            "--threshold",
            THRESHOLD,
            "--min-area",
            MIN_AREA,
            "--frames",
            "none",
            "--images-dir",
            tmp_path / "nowhere",
        )
        == 0
    )
    assert not (tmp_path / "none" / "frames").exists() and (tmp_path / "none" / "contact_sheet.png").is_file()
    assert json.loads((tmp_path / "none" / "selection.json").read_text())["keywords"] == "coffee cup"


def test_select_frames_cli_errors_are_clean(eqa_scene, tmp_path, capsys):
    from vqff_ns.eqa.cli import SelectFrames

    assert _cli(SelectFrames, "--vqff", tmp_path / "missing.vqff", "--question", "q?", "--output-dir", tmp_path) == 2
    assert "not found" in capsys.readouterr().out
    assert (
        _cli(
            SelectFrames,
            "--vqff",
            eqa_scene.vqff_path,
            "--question",
            "Where is the cat?",
            "--output-dir",
            tmp_path / "x",
            "--images-dir",
            tmp_path / "nowhere",
            "--threshold",
            THRESHOLD,
        )
        == 2
    )
    assert "--images-dir" in capsys.readouterr().out
    assert (
        _cli(
            SelectFrames,
            "--vqff",
            eqa_scene.vqff_path,
            "--question",
            "Where is the cat?",
            "--output-dir",
            tmp_path / "y",
            "--keyword-extractor",
            "chat",
            "--chat.base-url",
            f"http://127.0.0.1:{_free_port()}/v1",
            "--chat.timeout-s",
            2,
        )
        == 2
    )
    assert "could not reach" in capsys.readouterr().out
    assert (
        _cli(SelectFrames, "--vqff", eqa_scene.vqff_path, "--question", "q?", "--output-dir", tmp_path, "--min-area", 5)
        == 2
    )
    assert "fraction" in capsys.readouterr().out
    assert (
        _cli(
            SelectFrames, "--vqff", eqa_scene.vqff_path, "--question", "q?", "--output-dir", tmp_path, "--max-frames", 0
        )
        == 2
    )
    out = capsys.readouterr().out
    assert "max_frames must be a positive integer, got 0" in out and len(out.strip().splitlines()) == 1, out


def _flags(cls: type, prefix: str = "") -> list[str]:
    """The flag of every leaf field of the config ``cls``: nested configs named "" add no prefix (tyro.conf.arg)."""
    import typing

    hints = typing.get_type_hints(cls, include_extras=True)
    flags = []
    for f in dataclasses.fields(cls):
        hint = hints[f.name]
        names = [m.name for m in getattr(hint, "__metadata__", ()) if getattr(m, "name", None) is not None]
        inner = typing.get_args(hint)[0] if typing.get_origin(hint) is typing.Annotated else hint
        name = names[0] if names else f.name.replace("_", "-")
        if dataclasses.is_dataclass(inner):
            flags += _flags(inner, prefix + (name + "." if name else ""))
        else:
            flags.append("--" + prefix + name)
    return flags


def test_cli_help_lists_every_field_of_the_library_configs(capsys):
    import ast
    import inspect

    from vqff_ns.eqa import cli
    from vqff_ns.eqa.keywords import KeywordExtractorConfig
    from vqff_ns.eqa.openeqa import EQABatchConfig, OpenAIChatVLMConfig

    select = _flags(cli.SelectFrames)
    batch = _flags(cli.EQABatch)
    # The flags users typed before the CLI took the library's configs (spelled out, not derived).
    assert {"--question", "--keywords", "--max-frames", "--min-area", "--threshold", "--chat.base-url"} <= set(select)
    assert {"--frames", "--contact-sheet", "--keyword-extractor", "--images-dir", "--device"} <= set(select)
    assert {"--questions", "--vqff-pattern", "--images-pattern", "--skip-missing", "--vlm.model", "--answer"} <= set(
        batch
    )
    assert {"--max-frames", "--frames", "--chat.model", "--vqff-dir", "--frames-dir"} <= set(batch)
    for command, flags in [(cli.SelectFrames, select), (cli.EQABatch, batch)]:
        with pytest.raises(SystemExit) as exit_info:
            tyro.cli(command, args=["--help"])
        assert exit_info.value.code == 0
        text = capsys.readouterr().out
        missing = [flag for flag in flags if flag + " " not in text and flag + "," not in text]
        assert not missing, f"{command.__name__} --help does not list {missing}"
    # Every field of every config the CLI takes has a docstring on the line below it (tyro's --help text).
    for dataclass_type in (
        cli.SelectFrames,
        cli.EQABatch,
        EQABatchConfig,
        SelectionConfig,
        OutputConfig,
        KeywordExtractorConfig,
        ChatKeywordExtractorConfig,
        OpenAIChatVLMConfig,
    ):
        body = ast.parse(inspect.getsource(dataclass_type)).body[0].body
        for k, node in enumerate(body):
            if isinstance(node, ast.AnnAssign):
                following = body[k + 1] if k + 1 < len(body) else None
                documented = isinstance(following, ast.Expr) and isinstance(following.value, ast.Constant)
                assert documented, f"{dataclass_type.__name__}.{node.target.id} has no docstring"


def test_openeqa_batch_runner(eqa_scene, tmp_path, fake_chat):
    from vqff_ns.eqa.cli import EQABatch
    from vqff_ns.eqa.openeqa import EQABatchConfig, OpenAIChatVLMConfig, load_openeqa_questions, run_eqa_batch

    (tmp_path / "vqffs" / "synthetic-v0").mkdir(parents=True)
    shutil.copy(eqa_scene.vqff_path, tmp_path / "vqffs" / "synthetic-v0" / "000-room.vqff")
    questions = [
        {
            "question_id": "a/1",
            "question": "Where is the cat?",
            "answer": "on the floor",
            "category": "object localization",
            "episode_history": "synthetic-v0/000-room",
        },
        {"question_id": "a-2", "question": "What colour is the rocket?", "episode_history": "synthetic-v0/000-room"},
        {"question_id": "a-3", "question": "Is the microwave door closed?", "episode_history": "synthetic-v0/000-room"},
        {"question_id": "b-1", "question": "Where is the cat?", "episode_history": "synthetic-v0/001-elsewhere"},
    ]
    qfile = tmp_path / "open-eqa-tiny.json"
    qfile.write_text(json.dumps(questions))
    assert [q.question_id for q in load_openeqa_questions(qfile)] == ["a/1", "a-2", "a-3", "b-1"]

    class RecordingVLM:
        def __init__(self):
            self.calls = []

        def answer(self, question, frames):
            self.calls.append((question, list(frames)))
            return f"{len(frames)} frames"

    vlm = RecordingVLM()
    out = tmp_path / "out"
    selection = SelectionConfig(threshold=THRESHOLD, min_area=MIN_AREA, max_frames=10)
    config = EQABatchConfig(vqff_dir=tmp_path / "vqffs", selection=selection, output=OutputConfig(frames="copy"))
    with pytest.raises(FileNotFoundError, match="001-elsewhere.*--skip-missing"):
        run_eqa_batch(qfile, out, config)
    config = dataclasses.replace(config, skip_missing=True, output=OutputConfig(frames="symlink"))
    report = run_eqa_batch(qfile, out, config, vlm=vlm)
    assert [r["question_id"] for r in report.records] == ["a/1", "a-2", "a-3"]
    assert report.skipped[0]["question_id"] == "b-1" and "001-elsewhere" in report.skipped[0]["reason"]
    index = json.loads((out / "selections.json").read_text())
    assert index["num_questions"] == 4 and index["num_processed"] == 3
    cat, rocket, microwave = index["questions"]
    assert (
        cat["folder"] == "a_1"
        and (out / "a_1" / "selection.json").is_file()
        and (out / "a_1" / "contact_sheet.png").is_file()
    )
    assert cat["keywords"] == "cat" and rocket["keywords"] == "rocket" and microwave["mode"] == "uniform_fallback"
    assert microwave["num_selected"] == 10 and cat["num_selected"] <= 10
    for record in index["questions"]:
        assert len(record["frames"]) == record["num_selected"] and all((out / f).exists() for f in record["frames"])
    # The VLM got each question's frames in order; answers are in OpenEQA's prediction format.
    assert [c[0] for c in vlm.calls] == [q["question"] for q in questions[:3]]
    assert [p.name for p in vlm.calls[0][1]] == [Path(f).name for f in cat["frames"]]
    answers = json.loads((out / "answers.json").read_text())
    assert answers == [
        {"question_id": r["question_id"], "answer": f"{r['num_selected']} frames"} for r in index["questions"]
    ]

    # The OpenAI-compatible VLM client, against the fake server: the prompt, then one image part per frame.
    client = OpenAIChatVLMConfig(base_url=fake_chat.url, image_size=32, timeout_s=5).setup()
    fake_chat.reply("On the floor.")
    frames = [out / f for f in cat["frames"][:3]]
    assert client.answer("Where is the cat?", frames) == "On the floor."
    content = fake_chat.requests[-1]["json"]["messages"][0]["content"]
    assert "Where is the cat?" in content[0]["text"] and len(content) == 4
    assert all(part["image_url"]["url"].startswith("data:image/jpeg;base64,") for part in content[1:])

    # The CLI: an images pattern instead of the recorded folder, {episode_name} in the vqff pattern.
    flat = tmp_path / "flat"
    flat.mkdir()
    shutil.copy(eqa_scene.vqff_path, flat / "000-room.vqff")
    frames_root = tmp_path / "frames" / "synthetic-v0"
    frames_root.mkdir(parents=True)
    shutil.copytree(eqa_scene.scene_dir / "images", frames_root / "000-room")
    (tmp_path / "two.json").write_text(json.dumps(questions[:2]))
    assert (
        _cli(
            EQABatch,
            "--questions",
            tmp_path / "two.json",
            "--output-dir",
            tmp_path / "cli",
            "--vqff-dir",
            flat,
            "--vqff-pattern",
            "{vqff_dir}/{episode_name}.vqff",
            "--frames-dir",
            tmp_path / "frames",
            "--images-pattern",
            "{frames_dir}/{episode}",
            "--frames",
            "copy",
            "--threshold",
            THRESHOLD,
            "--min-area",
            MIN_AREA,
        )
        == 0
    )
    index = json.loads((tmp_path / "cli" / "selections.json").read_text())
    assert [r["keywords"] for r in index["questions"]] == ["cat", "rocket"]
    assert all(not (tmp_path / "cli" / f).is_symlink() for f in index["questions"][0]["frames"])


def test_openeqa_file_and_pattern_errors(tmp_path):
    from vqff_ns.eqa.openeqa import load_openeqa_questions, output_folder_name, resolve_episode_path

    with pytest.raises(FileNotFoundError):
        load_openeqa_questions(tmp_path / "missing.json")
    bad = tmp_path / "bad.json"
    for content, message in [
        ("{not json", "not valid JSON"),
        ('{"question": "q"}', "JSON list"),
        ('[{"question": "q", "question_id": "1"}]', "entry 0 has no .*episode_history"),
        (
            '[{"question": "q", "question_id": "1", "episode_history": "e"}, {"question": "r", "question_id": "1", "episode_history": "e"}]',
            "same question_id",
        ),
    ]:
        bad.write_text(content)
        with pytest.raises(ValueError, match=message):
            load_openeqa_questions(bad)
    assert resolve_episode_path("{vqff_dir}/{episode}.vqff", "hm3d-v0/000-hm3d-X", vqff_dir=Path("/d")) == Path(
        "/d/hm3d-v0/000-hm3d-X.vqff"
    )
    assert resolve_episode_path("{episode_name}.vqff", "hm3d-v0/000-hm3d-X/") == Path("000-hm3d-X.vqff")
    with pytest.raises(ValueError, match="--vqff-dir"):
        resolve_episode_path("{vqff_dir}/{episode}.vqff", "e")
    with pytest.raises(ValueError, match="unknown placeholders"):
        resolve_episode_path("{scene}/x.vqff", "e")
    assert output_folder_name("../etc") == "_.._etc" and output_folder_name("a b/c") == "a_b_c"


def test_the_cli_defaults_are_the_librarys():
    """The commands hold the library's configs: parsed without flags they equal the configs built in Python, whose
    defaults are the paper's (spelled out here); the flags of the commands before they took them still parse."""
    import inspect

    from vqff_ns.eqa.cli import EQABatch, SelectFrames
    from vqff_ns.eqa.keywords import KeywordExtractorConfig
    from vqff_ns.eqa.openeqa import EQABatchConfig, run_eqa_batch

    select = tyro.cli(SelectFrames, args=["--vqff", "a.vqff", "--question", "q?", "--output-dir", "o"])
    assert select.selection == SelectionConfig() == SelectionConfig(50, 0.10, None, None, "cpu")
    assert select.output == OutputConfig() == OutputConfig(frames="copy", contact_sheet=True)
    assert select.extractor == KeywordExtractorConfig() and select.extractor.keyword_extractor == "rules"
    batch = tyro.cli(EQABatch, args=["--questions", "q.json", "--output-dir", "o"])
    assert batch.config == EQABatchConfig()
    assert batch.config.output == OutputConfig(frames="symlink", contact_sheet=True)  # the batch links its frames
    assert batch.config.selection == SelectionConfig() and batch.config.vqff_pattern == "{vqff_dir}/{episode}.vqff"
    # The library functions default to the same objects.
    assert inspect.signature(select_relevant_frames).parameters["config"].default == SelectionConfig()
    assert inspect.signature(run_eqa_batch).parameters["config"].default is None  # None: EQABatchConfig()
    # Old spellings: --contact-sheets / --no-contact-sheets of eqa-batch, the flat selection flags.
    flags = ["--no-contact-sheets", "--max-frames", "7", "--min-area", "0.2", "--frames", "copy", "--device", "cuda"]
    batch = tyro.cli(EQABatch, args=["--questions", "q.json", "--output-dir", "o", *flags, "--vlm.model", "m"])
    assert batch.config.output == OutputConfig(frames="copy", contact_sheet=False) and batch.config.vlm.model == "m"
    assert batch.config.selection == SelectionConfig(max_frames=7, min_area=0.2, device="cuda")


def test_eqa_entry_modules_are_cheap_to_import():
    import subprocess
    import sys

    code = "import sys, vqff_ns.eqa, vqff_ns.eqa.cli; print(sorted(m for m in ('torch', 'numpy', 'PIL') if m in sys.modules))"
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0 and proc.stdout.strip() == "[]", proc.stderr


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (("--question", ""), "the question is empty"),
        (("--question", "   "), "the question is empty"),
        (("--question", "What is it?"), "nothing to look for in the question 'What is it?'"),
        (("--question", "Where is the cat?", "--keywords", " "), "--keywords is empty"),
    ],
)
def test_select_frames_refuses_questions_with_nothing_to_look_for(eqa_scene, tmp_path, capsys, args, message):
    """The CLI does not silently fall back to uniform frames for an empty or stop-word question."""
    from vqff_ns.eqa.cli import SelectFrames

    assert _cli(SelectFrames, "--vqff", eqa_scene.vqff_path, "--output-dir", tmp_path / "out", *args) == 2
    out = capsys.readouterr().out
    assert message in out and "Traceback" not in out
    assert not (tmp_path / "out").exists()


def test_select_relevant_frames_refuses_an_empty_question(vqff):
    from vqff_ns.errors import InputError

    with pytest.raises(InputError, match="the question is empty"):
        select_relevant_frames(vqff, "  ")
    # Keywords given: the question is only recorded.
    assert select_relevant_frames(vqff, "", keywords="cat", config=SelectionConfig(max_frames=5)).keywords == "cat"


def test_selection_uses_the_files_recorded_threshold(vqff):
    """Without a threshold, the selection thresholds at the one the file records (0.85 for random CLIP weights)."""
    from vqff_ns.query.relevancy import DEFAULT_THRESHOLD

    recorded = vqff.metadata.get("query_threshold")
    result = select_relevant_frames(vqff, "Where is the cat?", config=SelectionConfig(max_frames=5))
    assert result.threshold == (recorded if recorded is not None else DEFAULT_THRESHOLD)
    vqff.metadata["query_threshold"] = 0.6
    try:
        assert select_relevant_frames(vqff, "Where is the cat?", config=SelectionConfig(max_frames=5)).threshold == 0.6
        assert (
            select_relevant_frames(
                vqff, "Where is the cat?", config=SelectionConfig(max_frames=5, threshold=0.7)
            ).threshold
            == 0.7
        )
    finally:
        if recorded is None:
            vqff.metadata.pop("query_threshold")
        else:
            vqff.metadata["query_threshold"] = recorded
