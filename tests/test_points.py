"""The depth set and ``ns-vqff points`` against geometry, not the model (issue 27, items 1-3).

The synthetic world's objects are known solids (``synthetic.raycast``: placement, shape, size), so the points a
prompt gives are checked against them: inside the object (precision), covering the surface the cameras saw (recall,
that surface cast by the scene's own ray caster), the centroid near the true one. Depth comes from the scene's
ground truth through ``quantize --depth-dir`` (z-depth, converted to along-ray by the code under test).
"""

import json
import shutil

import numpy as np
import pytest
import torch
from world_geometry import solid_distance

from vqff_ns import VQFeatureField
from vqff_ns.data.ply import read_ply
from vqff_ns.errors import InputError
from vqff_ns.query.masks import QueryEngine
from vqff_ns.query.points import backproject, relevancy_points, to_capture_frame, unit_rays
from vqff_ns.scripts.vqff import parse_args, run
from vqff_ns.synthetic.raycast import OBJECT_CATALOG, camera_rays, hit_points, place_objects
from vqff_ns.vqff import DEPTH_RELATIVE_ERROR, FORMAT_VERSION, DepthSet, VQFFFormatError

SKIPPED = ("frame_00003", "frame_00007")  # no depth file; a depth map of NaN only


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """A 12-view room with random embeddings, features at half the images' resolution, quantized with the ground
    truth's depth (less two views) and the cameras of its transforms.json."""
    from vqff_ns.recipes.pipeline import write_synthetic_dataset

    root = tmp_path_factory.mktemp("points_world")
    config = dict(num_frames=12, image_height=96, image_width=128, num_scales=2, feature_downscale=2)
    scene, folder, _ = write_synthetic_dataset(root / "scene", config, embeddings="random", seed_points_stride=None)
    depths = root / "depths"
    shutil.copytree(folder / "depths", depths)
    (depths / f"{SKIPPED[0]}.npy").unlink()
    np.save(depths / f"{SKIPPED[1]}.npy", np.full((96, 128), np.nan, dtype=np.float32))
    out = root / "scene.vqff"
    args = ["quantize", "--images-dir", str(folder / "images"), "--features-dir", str(folder / "features")]
    args += ["--output", str(out), "--depth-dir", str(depths), "--cameras", str(folder / "transforms.json")]
    # The paper preset: labels at the features' 48x64, so the depth maps (96x128) are finer than the labels.
    assert (
        run(parse_args([*args, "--preset", "paper", "--n-superpixels", "256", "--batch-size", "6", "--device", "cpu"]))
        == 0
    )
    return scene, folder, out


def _seen_surface(scene, name):
    """The object's surface points seen by the views that have depth, cast by the scene's own ray caster."""
    out = []
    for i in range(scene.num_frames):
        if scene.frame_names[i] in SKIPPED:
            continue
        frame = scene.render_frame(i)
        o, d = camera_rays(scene.camera_to_world(i), scene.intrinsics())  # t = z-depth for these directions
        mask = (frame.instance_ids == scene.instance_names.index(name)).reshape(-1)
        out.append(hit_points(o[mask], frame.depth.reshape(-1)[mask].astype(np.float64), d[mask]))
    return np.concatenate(out)


def _query(vqff, scene, name=None, vector=None):
    """The query of an instance (its embedding against every other instance's) or of a vector (against all)."""
    if name is not None:
        k = scene.instance_names.index(name)
        return QueryEngine(vqff).query(scene.embeddings[k], np.delete(scene.embeddings, k, axis=0), threshold=0.8)
    return QueryEngine(vqff).query(vector, scene.embeddings, threshold=0.8)


def test_depth_set_is_stored_compressed_within_its_error_bound(world):
    scene, folder, path = world
    vqff = VQFeatureField.load(path)
    header = json.loads(path.read_bytes()[8 : 8 + int.from_bytes(path.read_bytes()[:8], "little")])
    meta = json.loads(header["__metadata__"]["vqff"])
    assert meta["version"] == 3 and meta["depth"]["size"] == [96, 128] and vqff.image_size == (48, 64)
    depth = vqff.depth
    assert [depth.has_depth(i) for i in range(12)] == [n not in SKIPPED for n in scene.frame_names]
    k = json.loads((folder / "transforms.json").read_text())
    np.testing.assert_allclose(depth.intrinsics[0], [k["fl_x"], k["fl_y"], k["cx"], k["cy"]], rtol=1e-6)
    np.testing.assert_allclose(vqff.camera_to_worlds[5], scene.camera_to_world(5), atol=1e-6)
    # Stored: along-ray distance = z-depth times the pixel's ray length at z = 1 (here from the synthetic's rays).
    _, d = camera_rays(scene.camera_to_world(0), scene.intrinsics())
    ray = scene.render_frame(0).depth.reshape(-1) * np.linalg.norm(d, axis=1)
    stored = depth.maps[0].astype(np.float64).reshape(-1)
    assert np.abs(stored / ray - 1).max() <= DEPTH_RELATIVE_ERROR * 1.01
    report = vqff.memory_report()["depth"]
    assert report["views_with_depth"] == 10 and report["bytes_per_frame"] < 96 * 128 * 2 / 4  # deflated
    assert report["bytes"] == path.stat().st_size - _without_depth_size(vqff, path.parent)


def _without_depth_size(vqff, folder):
    """Bytes of the same file without its depth set, less the header's depth entry (so the difference is the
    depth tensors and their header entries)."""
    import dataclasses

    bare = dataclasses.replace(vqff, depth=None)
    out = bare.save(folder / "bare.vqff")
    full, without = (out.with_name("scene.vqff").read_bytes(), out.read_bytes())
    header = int.from_bytes(full[:8], "little") - int.from_bytes(without[:8], "little")
    return len(without) + header


def test_a_file_without_depth_stays_version_2_and_a_corrupt_depth_stream_is_refused(world, tmp_path):
    import dataclasses

    _, _, path = world
    vqff = VQFeatureField.load(path)
    bare = dataclasses.replace(vqff, depth=None).save(tmp_path / "bare.vqff")
    meta = json.loads(
        json.loads(bare.read_bytes()[8 : 8 + int.from_bytes(bare.read_bytes()[:8], "little")])["__metadata__"]["vqff"]
    )
    assert meta["version"] == FORMAT_VERSION == 2 and "depth" not in meta
    assert VQFeatureField.load(bare).depth is None
    with pytest.raises(VQFFFormatError, match="needs the views' poses"):
        dataclasses.replace(vqff, camera_to_worlds=None)
    with pytest.raises(VQFFFormatError, match=r"depth maps must be float \[N=12"):
        DepthSet(vqff.depth.maps[:3], vqff.depth.intrinsics[:3]).validate(12)
    data = bytearray(path.read_bytes())
    from safetensors import safe_open

    with safe_open(path, framework="np") as f:
        blob = f.get_tensor("depth/zlib")
    start = bytes(data).index(blob[:64].tobytes())
    data[start + 10 : start + 20] = b"\0" * 10
    (tmp_path / "bad.vqff").write_bytes(bytes(data))
    with pytest.raises(VQFFFormatError, match="depth map of view 0"):
        VQFeatureField.load(tmp_path / "bad.vqff")


def test_back_projection_uses_nerfstudio_rays_and_undoes_the_dataparser_transform():
    from nerfstudio.cameras.cameras import Cameras
    from nerfstudio.data.dataparsers.base_dataparser import DataparserOutputs

    rng = np.random.default_rng(0)
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    c2w = np.eye(4)
    c2w[:3, :3], c2w[:3, 3] = q * np.sign(np.linalg.det(q)), rng.normal(size=3)
    k = np.array([30.0, 32.0, 11.5, 8.0])
    camera = Cameras(
        camera_to_worlds=torch.tensor(c2w[None, :3], dtype=torch.float32),
        fx=float(k[0]), fy=float(k[1]), cx=float(k[2]), cy=float(k[3]), width=24, height=18,
    )  # fmt: skip
    rays = camera.generate_rays(camera_indices=0, keep_shape=True)
    np.testing.assert_allclose(unit_rays(k, (18, 24)) @ c2w[:3, :3].T, rays.directions.numpy(), atol=1e-5)
    depth = rng.uniform(0.5, 3.0, size=(18, 24))
    expected = rays.origins.numpy() + rays.directions.numpy() * depth[..., None]
    np.testing.assert_allclose(backproject(depth, k, c2w), expected, atol=1e-5)
    # nerfstudio's own inverse of its dataparser transform, applied to pose centres, is to_capture_frame's.
    transform = np.eye(4)[:3]
    transform[:, :3], transform[:, 3] = c2w[:3, :3].T, rng.normal(size=3)
    scale = 0.37
    centres = rng.normal(size=(5, 3))
    poses = np.tile(np.eye(4), (5, 1, 1))
    poses[:, :3, 3] = scale * (centres @ transform[:, :3].T + transform[:, 3])
    outputs = DataparserOutputs(
        image_filenames=[], cameras=camera, dataparser_transform=torch.tensor(transform, dtype=torch.float32),
        dataparser_scale=scale,
    )  # fmt: skip
    original = outputs.transform_poses_to_original_space(torch.tensor(poses[:, :3], dtype=torch.float32), "opengl")
    np.testing.assert_allclose(to_capture_frame(poses[:, :3, 3], transform, scale), original[:, :3, 3], atol=1e-5)
    np.testing.assert_allclose(original[:, :3, 3], centres, atol=1e-5)


@pytest.mark.parametrize("name", ["cat", "coffee cup", "astronaut", "rocket", "coins"])
def test_thresholded_points_lie_in_the_object_and_cover_what_the_cameras_saw(world, name):
    from scipy.spatial import cKDTree

    scene, _, path = world
    vqff = VQFeatureField.load(path)
    with pytest.warns(UserWarning, match=r"2 of 12 views have no finite depth or pose and were skipped: frame_00003"):
        points = relevancy_points(vqff, _query(vqff, scene, name), 0.8, min_views=2)
    assert points.skipped_views == list(SKIPPED) and points.voxel_size > 0
    cfg = scene.config
    obj = next(
        o for o in place_objects(OBJECT_CATALOG[: cfg.num_objects], cfg.layout_radius, cfg.seed) if o.spec.name == name
    )
    kept = points.kept.astype(np.float64)
    voxel = points.voxel_size
    precision = (solid_distance(obj, kept) <= 0.5 * voxel).mean()
    surface = _seen_surface(scene, name)
    recall = (cKDTree(kept).query(surface)[0] <= 1.5 * voxel).mean()
    centre = np.array([obj.x, obj.y, obj.spec.height / 2])
    assert precision >= 0.95, (name, precision)
    assert recall >= 0.9, (name, recall)
    # Within a third of the object's size of its true centre (the points are the seen surface, not the solid).
    size = max(obj.footprint_radius, obj.spec.height / 2)
    assert np.linalg.norm(points.centroid() - centre) <= size / 3, (name, points.centroid(), centre)
    low, high = points.box()
    assert (low >= centre - [obj.footprint_radius, obj.footprint_radius, obj.spec.height / 2] - voxel).all()
    assert (high <= centre + [obj.footprint_radius, obj.footprint_radius, obj.spec.height / 2] + voxel).all()


def test_absent_prompts_give_no_points(world):
    scene, _, path = world
    vqff = VQFeatureField.load(path)
    absent = np.random.default_rng(5).normal(size=scene.feature_dim).astype(np.float32)
    with pytest.warns(UserWarning, match="skipped"):
        points = relevancy_points(vqff, _query(vqff, scene, vector=absent), 0.8)
    assert not points.keep.any() and points.box() is None and points.centroid() is None
    assert len(points.xyz) > 1000  # the scene itself was fused


def test_points_refuses_a_file_without_depth_and_bad_settings(world, tmp_path):
    import dataclasses

    scene, _, path = world
    vqff = VQFeatureField.load(path)
    result = _query(vqff, scene, "cat")
    bare = dataclasses.replace(vqff, depth=None)
    with pytest.raises(InputError, match="no depth set.*--no-depth.*--depth-dir"):
        relevancy_points(bare, result, 0.8)
    with pytest.raises(InputError, match="--min-views must be >= 1"):
        relevancy_points(vqff, result, 0.8, min_views=0)
    with pytest.raises(InputError, match="larger --voxel-size"):
        relevancy_points(vqff, result, 0.8, voxel_size=1e-9)


def test_cli_writes_the_ply_and_prints_the_box(world, tmp_path, capsys):
    scene, folder, path = world
    np.save(tmp_path / "cat.npy", scene.embeddings[scene.instance_names.index("cat")])
    np.save(tmp_path / "neg.npy", np.delete(scene.embeddings, scene.instance_names.index("cat"), axis=0))
    out = tmp_path / "cat.ply"
    args = ["points", "--vqff", str(path), "--embedding", str(tmp_path / "cat.npy"), "--negatives"]
    args += [str(tmp_path / "neg.npy"), "--output", str(out), "--threshold", "0.8", "--json"]
    assert run(parse_args(args)) == 0
    summary = json.loads(capsys.readouterr().out)
    cloud = read_ply(out)
    assert len(cloud.xyz) == summary["points"] > 20 and cloud.rgb is not None
    np.testing.assert_allclose(cloud.xyz.mean(axis=0), summary["centroid"], atol=1e-4)
    np.testing.assert_allclose(cloud.xyz.min(axis=0), summary["box_min"], atol=1e-6)
    assert summary["skipped_views"] == list(SKIPPED)
    # An existing output is refused; --all-points writes every voxel.
    assert run(parse_args(args)) == 2
    assert "exists: pass --overwrite" in capsys.readouterr().out
    assert run(parse_args([*args, "--overwrite", "--all-points"])) == 0
    assert json.loads(capsys.readouterr().out)["voxels"] == len(read_ply(out).xyz)
    # The info line of the depth set.
    assert run(parse_args(["info", str(path)])) == 0
    assert "depth set: 10/12 views of 96x128" in capsys.readouterr().out


def test_quantize_depth_flags_are_checked(world, tmp_path, capsys):
    _, folder, _ = world
    base = ["quantize", "--images-dir", str(folder / "images"), "--features-dir", str(folder / "features")]
    base += ["--output", str(tmp_path / "x.vqff"), "--device", "cpu"]
    assert run(parse_args([*base, "--depth-dir", str(folder / "depths")])) == 2
    assert "--depth-dir needs the cameras" in capsys.readouterr().out
    (tmp_path / "t.json").write_text(json.dumps({"camera_model": "OPENCV_FISHEYE", "frames": [{"file_path": "a"}]}))
    args = [*base, "--depth-dir", str(folder / "depths"), "--cameras", str(tmp_path / "t.json")]
    assert run(parse_args(args)) == 2
    assert "not a pinhole camera" in capsys.readouterr().out
    squashed = tmp_path / "squashed"
    shutil.copytree(folder / "depths", squashed)
    np.save(squashed / "frame_00000.npy", np.ones((96, 96), dtype=np.float32))
    args = [*base, "--depth-dir", str(squashed), "--cameras", str(folder / "transforms.json")]
    assert run(parse_args(args)) == 2
    assert "a 96x96 depth map does not have the aspect ratio of its 96x128 camera" in capsys.readouterr().out
    assert not (tmp_path / "x.vqff").exists() and not (tmp_path / "x.vqff.parts").exists()


def test_fusion_rule_on_two_hand_made_views():
    """Two views from one pose, two pixels each: per voxel the mean over views of each view's mean relevancy, the
    views and the agreeing views, and the exact back-projected position (answers worked out by hand)."""
    from vqff_ns.query.masks import QueryResult
    from vqff_ns.vqff import FeatureSet

    labels = np.array([[[0, 1]], [[0, 1]]], dtype=np.uint16)  # [N=2, H=1, W=2]
    fs = FeatureSet("f", np.eye(2, dtype=np.float16), np.array([0, 2]), np.zeros((2, 1, 2), np.uint8), [0.0])
    depth = DepthSet(np.full((2, 1, 2), 2.0, np.float16), np.tile(np.float32([1, 1, 1, 0.5]), (2, 1)))
    vqff = VQFeatureField(
        labels, np.ones((2, 2), np.int32), {"f": fs}, ["a", "b"], np.tile(np.eye(4), (2, 1, 1)), depth=depth
    )
    rel = np.array([[0.9, 0.2], [0.7, 0.95]], dtype=np.float32)
    result = QueryResult(
        ["a", "b"], [0.0], 0.75, rel.max(1)[:, None], np.zeros(2, int), rel.max(1), np.zeros(2, int), rel, labels
    )
    points = relevancy_points(vqff, result, 0.75, min_views=1, voxel_size=0.1)
    order = np.argsort(points.xyz[:, 0])  # left pixel first
    left = 2 * np.array([-0.5, 0.0, -1.0]) / np.sqrt(1.25)
    np.testing.assert_allclose(points.xyz[order], [left, left * [-1, 1, 1]], atol=1e-6)
    np.testing.assert_allclose(points.relevancy[order], [0.8, 0.575], atol=1e-6)
    assert points.views.tolist() == [2, 2] and points.agreeing_views[order].tolist() == [1, 1]
    assert points.keep[order].tolist() == [True, False] and points.samples == 4
    assert not relevancy_points(vqff, result, 0.75, min_views=2, voxel_size=0.1).keep.any()
