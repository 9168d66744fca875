import numpy as np
import pytest
import torch

from vqff_ns import VQFeatureField
from vqff_ns.data.precomputed import PrecomputedFeatures
from vqff_ns.eval.masks import mask_iou
from vqff_ns.eval.metrics import dense_query
from vqff_ns.quantize.quantizer import FeatureSetInfo, FrameSource, QuantizerConfig, quantize_frames
from vqff_ns.quantize.runner import default_superpixel_workers
from vqff_ns.quantize.stages import quantize_batch
from vqff_ns.quantize.superpixels import SuperpixelConfig, patch_size_for_segments
from vqff_ns.query.masks import QueryEngine

CONFIG = QuantizerConfig(superpixels=SuperpixelConfig(1024, backend="skimage"), batch_size=4)


def quantize_scene(scene_dir, out, config=CONFIG, **kwargs):
    source = PrecomputedFeatures(scene_dir / "images", scene_dir / "features", set_name="gt")
    info = {"gt": FeatureSetInfo(scales=[float(v) for v in range(source.num_scales)])}
    return quantize_frames(source.frame, len(source), info, config, out, progress=False, **kwargs), source


def test_synthetic_scene_masks_match_ground_truth(synthetic_dir, tmp_path):
    scene_dir, scene = synthetic_dir
    vqff, source = quantize_scene(scene_dir, tmp_path / "scene.vqff")
    assert vqff.num_frames == scene.num_frames and vqff.frame_names == scene.frame_names
    engine = QueryEngine(vqff)
    ious, dense_ious = [], []
    for name in scene.object_names:
        k = scene.instance_names.index(name)
        negatives = np.delete(scene.embeddings, k, axis=0)  # every other instance of the scene
        result = engine.query(scene.embeddings[k], negatives, threshold=0.5)
        for i in range(vqff.num_frames):
            gt = scene.instance_ids_at_feature_resolution(i) == k
            if gt.sum() < 20:
                continue
            ious.append(mask_iou(result.mask(i), gt))
            _, _, rel = dense_query(source.features(i), scene.embeddings[k], negatives)
            dense_ious.append(mask_iou(rel > 0.5, gt))
    # With every other instance as a negative the uncompressed maps give the instances exactly; the VQ-FF loses
    # only what superpixel boundaries and the shared codebook cost.
    assert np.mean(dense_ious) > 0.97
    assert np.mean(ious) > 0.8


def test_fidelity_of_decoded_maps(synthetic_dir, tmp_path):
    scene_dir, scene = synthetic_dir
    vqff, source = quantize_scene(scene_dir, tmp_path / "scene.vqff")
    # The maps carry iid noise; a perfect denoised reconstruction has cosine ~1/sqrt(1 + D sigma^2) to them.
    ceiling = 1.0 / np.sqrt(1.0 + scene.embeddings.shape[1] * scene.config.noise_std**2)
    cosines = []
    for i in (0, 5, 11):
        original = source.features(i)
        original /= np.linalg.norm(original, axis=-1, keepdims=True)
        cosines.append([(vqff.decode(i, m) * original[m]).sum(-1).mean() for m in range(vqff.num_scales)])
    # Blended (large) scales vary inside a superpixel, so they lose a little more than sharp ones.
    assert np.min(cosines) > ceiling - 0.09
    assert np.mean(cosines) > ceiling - 0.05


def test_patch_baseline_runs_at_equal_codebook_size(synthetic_dir, tmp_path):
    scene_dir, _ = synthetic_dir
    sp, _ = quantize_scene(scene_dir, tmp_path / "sp.vqff")
    # SLIC returns fewer segments than asked: match the patch grid to the superpixels actually made.
    mean_segments = float((sp.superpixel_counts > 0).sum(axis=1).mean())
    patch_size = patch_size_for_segments(*sp.image_size, int(mean_segments))
    patch, _ = quantize_scene(
        scene_dir,
        tmp_path / "patch.vqff",
        QuantizerConfig(batch_size=4, local_quantizer="patch", patch_size=patch_size),
    )
    ratio = patch.default_set.codebook_size / sp.default_set.codebook_size
    assert 0.7 < ratio < 1.4


class Interrupt(Exception):
    pass


def test_resume_gives_the_same_file(synthetic_dir, tmp_path):
    scene_dir, _ = synthetic_dir
    full_path = tmp_path / "full.vqff"
    quantize_scene(scene_dir, full_path)

    source = PrecomputedFeatures(scene_dir / "images", scene_dir / "features", set_name="gt")
    info = {"gt": FeatureSetInfo(scales=[float(v) for v in range(source.num_scales)])}
    calls = []

    def crashing(i):
        calls.append(i)
        if i == 9:
            raise Interrupt("simulated crash in batch 2")
        return source.frame(i)

    out = tmp_path / "resumed.vqff"
    with pytest.raises(Interrupt):
        quantize_frames(crashing, len(source), info, CONFIG, out, progress=False)
    assert not out.exists()  # no partial output file
    assert (tmp_path / "resumed.vqff.parts" / "batch_00001.safetensors").exists()
    calls.clear()
    quantize_frames(
        lambda i: (calls.append(i), source.frame(i))[1], len(source), info, CONFIG, out, progress=False, resume=True
    )
    assert min(calls) == 8  # finished batches 0 and 1 were not recomputed
    assert out.read_bytes() == full_path.read_bytes()
    assert not (tmp_path / "resumed.vqff.parts").exists()


def test_superpixels_ahead_on_threads_give_the_same_file(synthetic_dir, tmp_path):
    scene_dir, _ = synthetic_dir
    inline_path = tmp_path / "inline.vqff"
    quantize_scene(scene_dir, inline_path)  # a bound method: a source offering nothing ahead, superpixels inline

    source = PrecomputedFeatures(scene_dir / "images", scene_dir / "features", set_name="gt")
    info = {"gt": FeatureSetInfo(scales=[float(v) for v in range(source.num_scales)])}
    events = []

    class Recording(FrameSource):
        def __init__(self, size=None):
            self.size = size

        def superpixel_input(self, i):
            events.append(("ahead", i))
            image, size = source.superpixel_input(i)
            return image, self.size or size

        def __call__(self, i):
            events.append(("frame", i))
            return source(i)

    ahead_path = tmp_path / "ahead.vqff"
    quantize_frames(Recording(), len(source), info, CONFIG, ahead_path, progress=False, superpixel_workers=3)
    assert ahead_path.read_bytes() == inline_path.read_bytes()
    # Each batch of 4 asks for its superpixel images before rendering its first frame.
    assert events[:5] == [("ahead", 0), ("ahead", 1), ("ahead", 2), ("ahead", 3), ("frame", 0)]
    assert sorted(i for kind, i in events if kind == "ahead") == list(range(len(source)))

    # A source that guesses the feature-map size wrong still gives the same file (recomputed at the right size).
    wrong_path = tmp_path / "wrong.vqff"
    with pytest.warns(UserWarning, match=r"superpixels computed ahead are \(7, 9\).*recomputing"):
        quantize_frames(Recording((7, 9)), len(source), info, CONFIG, wrong_path, progress=False, superpixel_workers=2)
    assert wrong_path.read_bytes() == inline_path.read_bytes()
    with pytest.raises(ValueError, match="superpixel_workers must be >= 1"):
        quantize_frames(source, len(source), info, CONFIG, tmp_path / "x.vqff", progress=False, superpixel_workers=0)
    assert not (tmp_path / "x.vqff.parts").exists()  # refused before anything was written


def _gt_source(scene_dir):
    source = PrecomputedFeatures(scene_dir / "images", scene_dir / "features", set_name="gt")
    return source, {"gt": FeatureSetInfo(scales=[float(v) for v in range(source.num_scales)])}


@pytest.mark.parametrize("split", [0.0, None], ids=["unsplit", "default-split"])
def test_superpixels_ahead_at_the_image_resolution_give_the_same_file(split, synthetic_dir, tmp_path, monkeypatch):
    """Labels finer than the feature maps (the 'lossless' preset): the worker threads compute the labels and their
    feature-pixel weights ahead; the file equals the inline one byte for byte. Where the superpixels are split (the
    default at f = 2) the weights are computed once, in the local stage, for the split labels."""
    import dataclasses
    import threading
    import warnings

    import torch.nn.functional as F

    from vqff_ns.quantize import stages
    from vqff_ns.quantize.stages import FrameInput

    scene_dir, _ = synthetic_dir
    source, info = _gt_source(scene_dir)
    sp = dataclasses.replace(CONFIG.superpixels, split_fraction=split)
    config = dataclasses.replace(CONFIG, superpixels=sp, label_resolution="image", alpha=0.1)
    half = (source.height // 2, source.width // 2)

    def coarse(i):  # the features at 1/2 of the image's resolution, the image at its own
        frame = source.frame(i)
        features = {
            k: F.avg_pool2d(v.permute(0, 3, 1, 2), 2).permute(0, 2, 3, 1).contiguous()
            for k, v in frame.features.items()
        }
        return FrameInput(frame.name, frame.image, features, frame.camera_to_world)

    class Ahead(FrameSource):
        def superpixel_input(self, i):
            return source.superpixel_input(i)[0], half

        def __call__(self, i):
            return coarse(i)

    inline_path, ahead_path = tmp_path / "inline.vqff", tmp_path / "ahead.vqff"
    quantize_frames(coarse, len(source), info, config, inline_path, progress=False)
    threads = []
    weights = stages.superpixel_feature_weights

    def recording_weights(*args, **kwargs):
        threads.append(threading.current_thread().name)
        return weights(*args, **kwargs)

    monkeypatch.setattr(stages, "superpixel_feature_weights", recording_weights)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no "recomputing them in the main thread": the ahead labels were used
        quantize_frames(Ahead(), len(source), info, config, ahead_path, progress=False, superpixel_workers=2)
    assert ahead_path.read_bytes() == inline_path.read_bytes()
    # Once per frame: on the superpixel threads (none recomputed in the main thread), or after the split.
    thread = "MainThread" if split is None else "superpixels"
    assert len(threads) == len(source) and all(name.startswith(thread) for name in threads), threads
    vqff = VQFeatureField.load(ahead_path)
    assert vqff.image_size == (source.height, source.width) and vqff.feature_map_size == half
    recorded = vqff.metadata["quantization"]["superpixels"]
    assert recorded.get("split_fraction", 0.0) == (0.5 if split is None else 0.0)


class _OrderRecorder(FrameSource):
    """Records renders, superpixel partitions (with their thread) and local stages of a quantization. A partition
    of a frame that is not its batch's last waits until the next frame has been rendered, so that "the superpixels
    run while the next frame renders" is observable without timing."""

    def __init__(self, source, monkeypatch, offer_ahead: bool):
        import threading

        from vqff_ns.quantize import runner, stages

        self.source, self.events, self.index_of = source, [], {}
        self.offer_ahead = offer_ahead
        self.rendered = [threading.Event() for _ in range(len(source))]
        partition, local = stages.frame_partition, runner.local_stage

        def slow_partition(image, size, config, guide=None):
            self.events.append(("superpixels", threading.current_thread().name))
            i = self.index_of[id(image)]
            if (i + 1) % CONFIG.batch_size and not offer_ahead:  # still running when the next frame is rendered
                assert self.rendered[i + 1].wait(timeout=30)
            return partition(image, size, config, guide)

        def recording_local(frame, *args, **kwargs):
            self.events.append(("local", frame.name))
            return local(frame, *args, **kwargs)

        monkeypatch.setattr(stages, "frame_partition", slow_partition)
        monkeypatch.setattr(runner, "local_stage", recording_local)

    def superpixel_input(self, i):
        if not self.offer_ahead:
            return None
        image, size = self.source.superpixel_input(i)
        self.index_of[id(image)] = i
        return image, size

    def __call__(self, i):
        self.events.append(("frame", self.source.images[i].stem))
        frame = self.source.frame(i)
        self.index_of[id(frame.image)] = i
        self.rendered[i].set()
        return frame

    def steps(self):
        return [e for e in self.events if e[0] != "superpixels"]

    def partition_threads(self):
        return [thread for kind, thread in self.events if kind == "superpixels"]


def test_superpixels_of_a_frame_overlap_the_next_frames_render(synthetic_dir, tmp_path, monkeypatch):
    """A source that gives the superpixel image with the features (vqff-lerf's one-pass render): with
    overlap_superpixels a frame's superpixels run on a worker thread while the next frame renders, and its local
    stage follows that render; the file is the same byte for byte."""
    scene_dir, _ = synthetic_dir
    source, info = _gt_source(scene_dir)
    inline_path, overlap_path = tmp_path / "inline.vqff", tmp_path / "overlap.vqff"
    quantize_frames(source.frame, len(source), info, CONFIG, inline_path, progress=False, superpixel_workers=2)

    recorder = _OrderRecorder(source, monkeypatch, offer_ahead=False)
    quantize_frames(
        recorder,
        len(source),
        info,
        CONFIG,
        overlap_path,
        progress=False,
        superpixel_workers=2,
        overlap_superpixels=True,
    )
    assert overlap_path.read_bytes() == inline_path.read_bytes()
    # Every frame's superpixels once, on the worker threads (none recomputed in the main thread).
    threads = recorder.partition_threads()
    assert len(threads) == len(source) and all(t.startswith("superpixels") for t in threads), threads
    names = [source.images[i].stem for i in range(len(source))]
    # Batch of 4: frame 0 renders, frame 1 renders, then frame 0's local stage, ...; the batch's last frame at once.
    assert recorder.steps()[:8] == [
        ("frame", names[0]),
        ("frame", names[1]),
        ("local", names[0]),
        ("frame", names[2]),
        ("local", names[1]),
        ("frame", names[3]),
        ("local", names[2]),
        ("local", names[3]),
    ]


def test_overlap_holds_back_no_frame_whose_superpixels_came_ahead(synthetic_dir, tmp_path, monkeypatch):
    """A source offering its superpixel images ahead keeps one frame's maps at a time under overlap_superpixels:
    each render is followed by its local stage."""
    scene_dir, _ = synthetic_dir
    source, info = _gt_source(scene_dir)
    recorder = _OrderRecorder(source, monkeypatch, offer_ahead=True)
    out = tmp_path / "ahead.vqff"
    quantize_frames(
        recorder, len(source), info, CONFIG, out, progress=False, superpixel_workers=2, overlap_superpixels=True
    )
    names = [source.images[i].stem for i in range(len(source))]
    assert recorder.steps() == [step for name in names for step in (("frame", name), ("local", name))]
    threads = recorder.partition_threads()
    assert len(threads) == len(source) and all(t.startswith("superpixels") for t in threads), threads


def test_a_render_error_frees_the_frame_held_for_overlap(synthetic_dir, tmp_path, monkeypatch):
    import gc
    import weakref

    from vqff_ns.quantize import runner

    local, quantized = runner.local_stage, []

    def recording_local(frame, *args, **kwargs):
        quantized.append(frame.name)
        return local(frame, *args, **kwargs)

    monkeypatch.setattr(runner, "local_stage", recording_local)
    scene_dir, _ = synthetic_dir
    source, info = _gt_source(scene_dir)
    held = []

    class RenderError(Exception):
        pass

    def render(i):
        if i == 2:
            raise RenderError("out of memory")
        frame = source.frame(i)
        held.append(weakref.ref(frame.features["gt"]))
        return frame

    with pytest.raises(RenderError) as error:
        quantize_frames(
            render,
            len(source),
            info,
            CONFIG,
            tmp_path / "x.vqff",
            progress=False,
            superpixel_workers=2,
            overlap_superpixels=True,
        )
    gc.collect()
    # Frame 1 was held for its local stage (only frame 0's ran) when frame 2 failed: the error and its traceback
    # keep neither frame's maps.
    assert quantized == [source.images[0].stem] and len(held) == 2
    assert error.value is not None and all(ref() is None for ref in held)


def test_resume_refuses_a_different_job(synthetic_dir, tmp_path):
    scene_dir, _ = synthetic_dir
    source = PrecomputedFeatures(scene_dir / "images", scene_dir / "features", set_name="gt")
    info = {"gt": FeatureSetInfo(scales=[float(v) for v in range(source.num_scales)])}

    def crashing(i):
        if i == 5:
            raise Interrupt()
        return source.frame(i)

    out = tmp_path / "job.vqff"
    with pytest.raises(Interrupt):
        quantize_frames(crashing, len(source), info, CONFIG, out, progress=False)
    other = QuantizerConfig(superpixels=SuperpixelConfig(256), batch_size=4)
    with pytest.raises(ValueError, match="different job"):
        quantize_frames(source.frame, len(source), info, other, out, progress=False, resume=True)


def test_batch_input_errors(blocky_frame):
    from vqff_ns.quantize.quantizer import FrameInput

    image, _, _, feats = blocky_frame
    a = FrameInput("a", image, {"clip": torch.from_numpy(feats)})
    b = FrameInput("b", image, {"clip": torch.from_numpy(feats[:, :20])})
    with pytest.raises(ValueError, match="share one resolution"):
        quantize_batch([a, b], CONFIG)
    c = FrameInput("c", image, {"dino": torch.from_numpy(feats)})
    with pytest.raises(ValueError, match="feature sets"):
        quantize_batch([a, c], CONFIG)
    with pytest.raises(ValueError, match="at least one frame"):
        quantize_batch([], CONFIG)


def test_precomputed_source_errors(synthetic_dir, tmp_path):
    scene_dir, _ = synthetic_dir
    feats = tmp_path / "features"
    feats.mkdir()
    with pytest.raises(ValueError, match="do not match"):
        PrecomputedFeatures(scene_dir / "images", feats)
    for p in (scene_dir / "features").glob("*.npy"):
        np.save(feats / p.name, np.zeros((3, 4), np.float32))
    with pytest.raises(ValueError, match=r"\[M, H, W, D\]"):
        PrecomputedFeatures(scene_dir / "images", feats)
    with pytest.raises(FileNotFoundError, match="images directory"):
        PrecomputedFeatures(tmp_path / "nope", feats)


def test_loaded_file_queries_like_the_built_one(synthetic_dir, tmp_path):
    scene_dir, scene = synthetic_dir
    vqff, _ = quantize_scene(scene_dir, tmp_path / "scene.vqff")
    loaded = VQFeatureField.load(tmp_path / "scene.vqff")
    a = QueryEngine(vqff).query(scene.embeddings[2], scene.embeddings[:2])
    b = QueryEngine(loaded).query(scene.embeddings[2], scene.embeddings[:2])
    np.testing.assert_array_equal(a.mask_area, b.mask_area)


def test_zero_features_get_a_zero_code_not_a_real_one(blocky_frame, tmp_path):
    """Pixels a field renders as zero (no weight along the ray) keep no direction: their superpixels get an all-zero
    code (relevancy 0.5 for any query, as the zero pixels score), never a real feature's code, and seed no centre."""
    from vqff_ns.quantize.quantizer import FrameInput
    from vqff_ns.query.relevancy import relevancy

    image, regions, emb, features = blocky_frame
    features = features.copy()
    features[:, :, :20] = 0.0  # a band of region 0 with nothing rendered, at both scales
    frames = [FrameInput(f"f{i}", image, {"clip": torch.from_numpy(features)}) for i in range(3)]
    config = QuantizerConfig(superpixels=SuperpixelConfig(64, backend="skimage"), codebook_size=4, batch_size=3)
    vqff = quantize_frames(
        lambda i: frames[i], 3, {"clip": FeatureSetInfo([0.0, 1.0])}, config, tmp_path / "z.vqff", progress=False
    )
    assert vqff.default_set.codebook_size == 2 * (4 + 1)  # K centres plus the zero code, per scale
    decoded = vqff.decode(0, 0)
    zero_px = np.abs(decoded).max(axis=-1) == 0
    # Only superpixels wholly inside the band decode to zero; the rest decode to their region's embedding.
    assert zero_px[:, :20].mean() > 0.5 and not zero_px[:, 20:].any()
    assert (decoded[:30, 24:32] @ emb[0]).min() > 0.9 and (decoded[:30, 40:] @ emb[1]).min() > 0.9
    # The query: zero superpixels score what a zero vector scores (0.5: cosine 0 with every text), masks skip them.
    result = QueryEngine(VQFeatureField.load(tmp_path / "z.vqff")).query(emb[0], emb[1:], threshold=0.6)
    zero_score = float(relevancy(torch.zeros(1, 16), torch.from_numpy(emb[0]), torch.from_numpy(emb[1:]))[0])
    assert zero_score == pytest.approx(0.5)
    assert np.allclose(result.relevancy_map(0)[zero_px], zero_score, atol=1e-3)
    gt = (regions == 0) & ~zero_px
    assert mask_iou(result.mask(0), gt) > 0.8


@pytest.mark.parametrize(
    ("cores", "processes", "expected"), [(1, 1, 1), (2, 1, 2), (16, 1, 16), (64, 1, 16), (16, 8, 2)]
)
def test_default_superpixel_workers_is_the_process_share_of_the_cores_up_to_16(monkeypatch, cores, processes, expected):
    monkeypatch.setattr("os.sched_getaffinity", lambda _: set(range(cores)), raising=False)
    assert default_superpixel_workers(processes) == expected
