"""Every reader of user files answers a corrupt file with a clear OmniMapError or a correct result,
never another exception: seeded random mutations (byte flips, truncation, insertions, deleted
and repeated ranges, swapped text tokens) of valid files, MUTATIONS per reader."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from omnimap_core.interfaces.errors import OmniMapError
from omnimap_core.gaussians.ply import read_gaussians_ply, write_gaussians_ply
from omnimap_core.interfaces.rasterizer import Gaussians
from omnimap_core.io import write_npz
from omnimap_apps.query import load_instance_map
from omnimap_apps.render import load_camera, read_poses

MUTATIONS = 500
TOKENS = [b"nan", b"inf", b"-1", b"0", b"1e308", b"", b" ", b"\n", b"[", b"}", b"\xff\xfe", b"ply", b"end_header",
          b"element vertex 99999999", b"property double x", b"null", b'"', b"-9223372036854775809"]


def mutate(data: bytes, rng: np.random.Generator) -> bytes:
    data = bytearray(data)
    for _ in range(int(rng.integers(1, 4))):
        kind = rng.integers(6)
        at = int(rng.integers(len(data) + 1))
        if kind == 0 and data:  # flip bytes
            for i in rng.integers(len(data), size=int(rng.integers(1, 8))):
                data[i] = int(rng.integers(256))
        elif kind == 1:  # truncate
            data = data[:at]
        elif kind == 2:  # insert a token
            data[at:at] = TOKENS[int(rng.integers(len(TOKENS)))]
        elif kind == 3:  # delete a range
            del data[at:at + int(rng.integers(1, 64))]
        elif kind == 4:  # repeat a range
            data[at:at] = data[at:at + int(rng.integers(1, 64))]
        else:  # replace a number-looking run by a token
            data[at:at + int(rng.integers(1, 6))] = TOKENS[int(rng.integers(len(TOKENS)))]
    return bytes(data)


def fuzz(path, read, seed: int, valid: bytes | None = None) -> dict:
    """Mutate ``path`` MUTATIONS times and call ``read()``; returns the outcome counts."""
    valid = path.read_bytes() if valid is None else valid
    rng = np.random.default_rng(seed)
    outcomes = {"ok": 0, "refused": 0}
    for i in range(MUTATIONS):
        mutated = mutate(valid, rng)
        path.write_bytes(mutated)
        try:
            read()
            outcomes["ok"] += 1
        except OmniMapError:
            outcomes["refused"] += 1
        except Exception as exc:  # noqa: BLE001 - the point of the test
            raise AssertionError(f"mutation {i} (seed {seed}) raised {type(exc).__name__}: {exc}; input {mutated[:200]!r}") from exc
    return outcomes


def test_splat_ply_reader(tmp_path):
    n = 40
    rng = np.random.default_rng(0)
    gaussians = Gaussians(means=torch.tensor(rng.normal(size=(n, 3)), dtype=torch.float32),
                          quats=torch.tensor([[1.0, 0, 0, 0]]).repeat(n, 1), log_scales=torch.full((n, 3), -3.0),
                          opacity_logits=torch.zeros(n), sh=torch.zeros((n, 4, 3)), instance_ids=torch.arange(n))
    path = write_gaussians_ply(tmp_path / "gaussians.ply", gaussians)
    outcomes = fuzz(path, lambda: read_gaussians_ply(path), seed=1)
    assert outcomes["refused"] > MUTATIONS // 2  # most mutations break a binary file


def test_mesh_reader(tmp_path):
    import trimesh

    from omnimap_core.io import read_mesh

    mesh = trimesh.creation.box(extents=(1, 2, 3))
    path = tmp_path / "mesh.ply"
    mesh.export(path, file_type="ply")
    fuzz(path, lambda: read_mesh(path), seed=2)


@pytest.mark.parametrize("layout", ["traj", "tum"])
def test_pose_file_reader(tmp_path, layout):
    if layout == "traj":
        text = "".join(" ".join(f"{v:.6g}" for v in np.eye(4).ravel()) + "\n" for _ in range(5))
        path = tmp_path / "traj.txt"
    else:
        text = "# timestamp tx ty tz qx qy qz qw\n" + "".join(f"{i}.5 0 0 {i} 0 0 0 1\n" for i in range(5))
        path = tmp_path / "poses.txt"
    path.write_text(text)
    outcomes = fuzz(path, lambda: read_poses(path), seed=3)
    assert outcomes["ok"] > 0 and outcomes["refused"] > 0


def test_trajectory_reader(tmp_path):
    path = tmp_path / "trajectory.json"
    path.write_text(json.dumps({"width": 64, "height": 48, "K": [[50.0, 0, 31.5], [0, 50.0, 23.5], [0, 0, 1]],
                                "frames": {"0": np.eye(4).tolist()}, "keyframes": [0]}))
    fuzz(path, lambda: load_camera(tmp_path), seed=4)


@pytest.fixture
def instance_map_dir(tmp_path):
    """A minimal instance map as `omnimap run` writes it (two instances, four voxels)."""
    keys = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [5, 5, 5]], np.int64)
    write_npz(tmp_path / "instances.npz", {
        "voxel_keys": keys, "voxel_centers": keys * 0.05, "slot_ids": np.array([[1, -1], [1, 2], [2, -1], [2, 1]]),
        "slot_counts": np.array([[3, 0], [2, 1], [4, 0], [1, 1]]), "overflow_counts": np.zeros(4, np.int64),
        "voxel_size": np.float64(0.05), "exported_instance_ids": np.array([1, 2])})
    write_npz(tmp_path / "codebook.npz", {
        "instance_ids": np.array([1, 2]), "embeddings": np.eye(2, 8, dtype=np.float32), "weights": np.ones(2),
        "observations": np.array([3, 4]), "captions": np.array([json.dumps({"chair": 3}), json.dumps({"table": 4})])})
    (tmp_path / "config.yaml").write_text("encoder:\n  name: none\n")
    return tmp_path


@pytest.mark.parametrize("name", ["instances.npz", "codebook.npz", "config.yaml"])
def test_instance_map_reader(instance_map_dir, name):
    load_instance_map(instance_map_dir)  # the valid map reads
    fuzz(instance_map_dir / name, lambda: load_instance_map(instance_map_dir), seed=5)


@pytest.mark.parametrize("name", ["state.json", "mapper.npz", "volume.npz", "config.yaml"])
def test_saved_map_state_reader(compose_config, registry, tiny_frames, tmp_path, name):
    """Mapper.restore of a mutated state/ file: a StateError (an OmniMapError) or a restored map."""
    from omnimap_core.mapper import Mapper

    cfg = compose_config(["experiment=tiny", "volumetric=torch_tsdf", "volumetric.initial_blocks=16"])
    mapper = Mapper(cfg, registry)
    for frame in tiny_frames[1][:2]:
        mapper.integrate(frame)
    mapper.save(tmp_path)
    outcomes = fuzz(tmp_path / "state" / name, lambda: Mapper(cfg, registry).restore(tmp_path), seed=6)
    assert outcomes["refused"] > 0


DATASET_FILES = [("sevenscenes", "camera-intrinsics.txt"), ("sevenscenes", "frame-000000.pose.txt"),
                 ("sevenscenes", "frame-000000.depth.png"), ("sevenscenes", "frame-000001.color.png"),
                 ("scannet", "intrinsic/intrinsic_depth.txt"), ("scannet", "color/0.jpg"), ("scannet", "labels.tsv"),
                 ("scannet", "instance-filt/1.png"), ("tum", "rgb.txt"), ("tum", "depth.txt"), ("tum", "groundtruth.txt"),
                 ("replica", "traj.txt")]


@pytest.mark.parametrize("layout, name", DATASET_FILES)
def test_dataset_layout_readers(tmp_path, tiny_frames, layout, name):
    """A dataset source built on a layout with one mutated file, and every frame read."""
    from omnimap_plugins.datasets.replica import ReplicaConfig, ReplicaSource
    from omnimap_plugins.datasets.scannet import ScanNetConfig, ScanNetSource
    from omnimap_plugins.datasets.sevenscenes import SevenScenesConfig, SevenScenesSource
    from omnimap_plugins.datasets.tum import TUMConfig, TUMSource

    from .test_datasets import write_replica, write_scannet, write_sevenscenes, write_tum

    writers = {"sevenscenes": (write_sevenscenes, lambda root: SevenScenesSource(SevenScenesConfig(root=root, color_intrinsics=None))),
               "scannet": (write_scannet, lambda root: ScanNetSource(ScanNetConfig(root=root))),
               "tum": (write_tum, lambda root: TUMSource(TUMConfig(root=root, preset="fr1"))),
               "replica": (write_replica, lambda root: ReplicaSource(ReplicaConfig(root=root)))}
    write, source = writers[layout]
    root = write(tmp_path / layout, tiny_frames[1][:2])
    outcomes = fuzz(root / name, lambda: list(source(str(root))), seed=7)
    assert outcomes["ok"] + outcomes["refused"] == MUTATIONS
