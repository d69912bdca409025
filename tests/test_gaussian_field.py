"""The Gaussian field's state: splat PLY format, keyframe rule, instance labels, voxel initialisation."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch

from omnimap_core.interfaces.errors import StageInputError
from omnimap_core.gaussians.keyframes import KeyframeSelector
from omnimap_core.gaussians.labels import gaussian_instance_labels
from omnimap_core.gaussians.ply import read_gaussians_ply, write_gaussians_ply
from omnimap_core.interfaces import Gaussians
from omnimap_core.io import write_ply_vertices


def random_gaussians(n: int, degree: int, seed: int = 0) -> Gaussians:
    g = torch.Generator().manual_seed(seed)
    return Gaussians(
        means=torch.randn(n, 3, generator=g), quats=torch.randn(n, 4, generator=g),
        log_scales=torch.randn(n, 3, generator=g) - 4, opacity_logits=torch.randn(n, generator=g),
        sh=torch.randn(n, (degree + 1) ** 2, 3, generator=g), instance_ids=torch.randint(0, 9, (n,), generator=g),
    )


@pytest.mark.parametrize("degree", [0, 1, 3])
def test_gaussians_ply_round_trip_is_exact(tmp_path, degree):
    field = random_gaussians(50, degree)
    write_gaussians_ply(tmp_path / "gaussians.ply", field)
    back = read_gaussians_ply(tmp_path / "gaussians.ply")
    for name in ("means", "quats", "log_scales", "opacity_logits", "sh", "instance_ids"):
        assert torch.equal(getattr(back, name), getattr(field, name)), name
    assert back.sh_degree == degree


def test_gaussians_ply_uses_the_standard_3dgs_layout(tmp_path):
    field = random_gaussians(4, 1)
    write_gaussians_ply(tmp_path / "g.ply", field)
    header = (tmp_path / "g.ply").read_bytes().split(b"end_header\n")[0].decode().splitlines()
    properties = [line.split()[2] for line in header if line.startswith("property")]
    expected = ["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2", *(f"f_rest_{i}" for i in range(9)),
                "opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3", "instance"]
    assert properties == expected
    assert "format binary_little_endian 1.0" in header and "property float x" in header and "property int instance" in header
    # f_rest is channel-major, as the Inria code writes it: f_rest_{c*3 + k-1} = coefficient k of channel c
    raw = np.frombuffer((tmp_path / "g.ply").read_bytes().split(b"end_header\n")[1], dtype=np.dtype(
        [(name, "<i4" if name == "instance" else "<f4") for name in expected]))
    assert raw["f_rest_4"][2] == field.sh[2, 2, 1].item()  # channel 1 (green), coefficient 2


def test_a_standard_ply_without_instance_loads(tmp_path):
    n = 3
    props = {k: np.full(n, v, np.float32) for k, v in [("x", 1.0), ("y", 2.0), ("z", 3.0), ("nx", 0.0), ("ny", 0.0), ("nz", 0.0),
                                                       ("f_dc_0", 0.1), ("f_dc_1", 0.2), ("f_dc_2", 0.3), ("opacity", -1.0),
                                                       ("scale_0", -3.0), ("scale_1", -3.0), ("scale_2", -4.0),
                                                       ("rot_0", 1.0), ("rot_1", 0.0), ("rot_2", 0.0), ("rot_3", 0.0)]}
    write_ply_vertices(tmp_path / "std.ply", props)
    field = read_gaussians_ply(tmp_path / "std.ply")
    assert field.sh_degree == 0 and torch.equal(field.instance_ids, torch.zeros(n, dtype=torch.long))
    assert torch.allclose(field.sh[:, 0], torch.tensor([0.1, 0.2, 0.3]))
    assert torch.equal(field.log_scales[0], torch.tensor([-3.0, -3.0, -4.0]))


@pytest.mark.parametrize("form", [{"text": True}, {"byte_order": ">"}])
def test_ascii_and_big_endian_splat_files_read_as_the_same_field(tmp_path, form):
    """Bug caught: a reader that takes every file as binary little-endian (other tools write
    ASCII or big-endian PLYs): values come back as garbage or the file is refused."""
    import plyfile

    field = random_gaussians(12, 1)
    write_gaussians_ply(tmp_path / "little.ply", field)
    table = plyfile.PlyData.read(str(tmp_path / "little.ply"))["vertex"].data
    plyfile.PlyData([plyfile.PlyElement.describe(table, "vertex")], **form).write(str(tmp_path / "other.ply"))
    assert (tmp_path / "other.ply").read_bytes() != (tmp_path / "little.ply").read_bytes()
    back = read_gaussians_ply(tmp_path / "other.ply")
    for name in ("means", "quats", "log_scales", "opacity_logits", "sh", "instance_ids"):
        torch.testing.assert_close(getattr(back, name), getattr(field, name), rtol=1e-6, atol=0)


def test_bad_splat_files_fail_with_the_reason(tmp_path):
    (tmp_path / "text.ply").write_text("ply\nformat ascii 1.0\nelement face 0\nproperty float x\nend_header\n")
    with pytest.raises(StageInputError, match="no 'vertex' element"):
        read_gaussians_ply(tmp_path / "text.ply")
    write_ply_vertices(tmp_path / "points.ply", {"x": np.zeros(2, np.float32), "y": np.zeros(2, np.float32), "z": np.zeros(2, np.float32)})
    with pytest.raises(StageInputError, match="missing properties"):
        read_gaussians_ply(tmp_path / "points.ply")
    write_gaussians_ply(tmp_path / "cut.ply", random_gaussians(10, 0))
    data = (tmp_path / "cut.ply").read_bytes()
    (tmp_path / "cut.ply").write_bytes(data[:-7])
    with pytest.raises(StageInputError, match="truncated"):
        read_gaussians_ply(tmp_path / "cut.ply")
    with pytest.raises(StageInputError, match="not found"):
        read_gaussians_ply(tmp_path / "absent.ply")


def keys(*rows):
    return torch.tensor(rows, dtype=torch.long).reshape(-1, 3)


def test_keyframes_follow_the_unregistered_ratio_and_the_gaps():
    selector = KeyframeSelector(threshold=0.25, max_gap=3, min_gap=0)
    a = [(i, 0, 0) for i in range(8)]
    assert selector.observe(0, keys(*a)).reason == "first"
    # 1 unregistered of 9 (< 0.25): not a keyframe; the new voxel stays unregistered
    d = selector.observe(1, keys(*a, (100, 0, 0)))
    assert not d.is_keyframe and d.unregistered_ratio == pytest.approx(1 / 9)
    # 3 unregistered of 11 = 0.27 >= 0.25: keyframe, and they become registered
    d = selector.observe(2, keys(*a, (100, 0, 0), (101, 0, 0), (102, 0, 0)))
    assert d.is_keyframe and d.reason == "unregistered" and d.unregistered_ratio == pytest.approx(3 / 11)
    assert selector.observe(3, keys(*a, (100, 0, 0))).unregistered_ratio == 0.0
    assert not selector.observe(4, keys(*a)).is_keyframe
    assert selector.observe(5, keys(*a)).reason == "max_gap"  # 3 frames since frame 2
    assert selector.keyframes == [0, 2, 5]
    # duplicate keys count once
    assert selector.observe(6, keys((7, 7, 7), (7, 7, 7), (0, 0, 0))).unregistered_ratio == pytest.approx(0.5)


def test_keyframe_min_gap_holds_back_a_divergent_view():
    selector = KeyframeSelector(threshold=0.05, max_gap=10, min_gap=2)
    selector.observe(0, keys((0, 0, 0)))
    assert not selector.observe(1, keys((1, 0, 0))).is_keyframe  # all new, but only 1 frame later
    assert selector.observe(2, keys((1, 0, 0))).reason == "unregistered"


def test_instance_labels_follow_the_source_voxel_then_the_nearest_labelled_voxel():
    voxel = 0.03
    labelled = np.array([[0, 0, 0], [10, 0, 0]], dtype=np.int64)
    ids = np.array([4, 9], dtype=np.int64)
    source = np.array([[0, 0, 0], [0, 0, 0], [0, 0, 0], [5, 5, 5]], dtype=np.int64)
    means = np.array([
        [0.01, 0.0, 0.0],    # still at its source voxel (within half a voxel): 4
        [0.29, 0.0, 0.0],    # moved next to voxel (10, 0, 0) at 0.30 m: nearest within 5 cm -> 9
        [0.15, 0.0, 0.0],    # moved, nothing within 5 cm -> 0
        [0.15, 0.15, 0.15],  # unlabelled source and stayed -> 0
    ])
    assert gaussian_instance_labels(means, source, voxel, labelled, ids).tolist() == [4, 9, 0, 0]


def seeding_run(frames, registry, seed_scan):
    """Integrate ``frames`` and seed Gaussians (no optimisation); yields after every frame."""
    from omnimap_plugins.gaussians.incremental import IncrementalGaussians, IncrementalGaussiansConfig
    from omnimap_plugins.volumetric.open3d_tsdf import Open3DTSDF, Open3DTSDFConfig

    volume = Open3DTSDF(Open3DTSDFConfig(voxel_size=0.05))
    optimizer = IncrementalGaussians(IncrementalGaussiansConfig(warmup_iters=0, frame_iters=0, device="cpu", init_scale_first=0.2,
                                                                init_scale=0.2, seed_scan_at_keyframes=seed_scan))  # the paper's 0.2
    optimizer.bind(registry.get("rasterizer", "torch").spec.factory(registry.get("rasterizer", "torch").spec.config()),
                   registry.get("camera", "identity").spec.factory(None))
    for frame in frames:
        update = volume.integrate(frame)
        optimizer.step(frame, update, volume)
        yield frame, volume, optimizer, update


def noisy(frames, std=0.01, seed=0):
    """The frames with depth noise (std in metres): first-sight sdf values scatter around the band."""
    rng = np.random.default_rng(seed)
    return [dataclasses.replace(f, depth=np.where(f.depth > 0, f.depth + rng.normal(0, std, f.depth.shape), 0).astype(np.float32))
            for f in frames]


def test_voxel_initialisation_places_gaussians_at_surface_voxels_with_their_colour(tiny_frames, registry):
    from omnimap_plugins.gaussians.incremental import SH_C0

    _, frames = tiny_frames
    for _, volume, optimizer, update in seeding_run(frames[:3], registry, seed_scan=False):
        field, keys = optimizer.gaussians(), optimizer.source_voxel_keys()
        assert len(field) == len(keys) and len(np.unique(keys, axis=0)) == len(keys)
        # every voxel this frame first observed on the surface holds one
        values = volume.lookup_values(update.new_voxel_keys)
        first_sight = update.new_voxel_keys[np.abs(values.sdf) <= 0.025]
        assert len(first_sight) and {tuple(k) for k in first_sight} <= {tuple(k) for k in keys}
    assert len(field) > 500
    # colours: the voxel's fused colour when the Gaussian was made (the last frame's Gaussians
    # are appended last and no frame has fused into their voxels since)
    assert np.allclose((0.5 + SH_C0 * field.sh[-len(first_sight):, 0]).numpy(), volume.lookup_values(keys[-len(first_sight):]).color, atol=1e-5)
    # positions at the voxel lattice points, paper's scale and opacity, identity rotation
    assert np.allclose(field.means.numpy(), keys * 0.05, atol=1e-6)
    assert torch.allclose(field.log_scales, torch.full_like(field.log_scales, math.log(0.2 * 0.05)))
    assert torch.allclose(torch.sigmoid(field.opacity_logits), torch.full((len(field),), 0.5))
    assert torch.equal(field.quats, torch.tensor([1.0, 0, 0, 0]).expand(len(field), 4))
    assert optimizer.keyframe_indices()[0] == 0


def test_a_voxel_whose_fused_sdf_enters_the_band_later_gets_its_gaussian_then(tiny_frames, registry):
    """With noisy depth many surface voxels are first seen outside the band. The bug it catches:
    first-sight-only insertion (those voxels never get a Gaussian). With the keyframe scan, after
    every keyframe each surface voxel of the map holds exactly one Gaussian."""
    _, frames = tiny_frames
    first_seen_outside, keyframes_checked = set(), 0
    for frame, volume, optimizer, update in seeding_run(noisy(frames), registry, seed_scan=True):
        values = volume.lookup_values(update.new_voxel_keys)
        first_seen_outside |= {tuple(k) for k in update.new_voxel_keys[values.found & (np.abs(values.sdf) > 0.025)]}
        keys = {tuple(k) for k in optimizer.source_voxel_keys()}
        assert len(keys) == len(optimizer.source_voxel_keys())  # one Gaussian a voxel
        if optimizer.keyframe_indices()[-1] == frame.index:
            assert {tuple(k) for k in volume.surface_voxel_keys(0.025, min_weight=1e-6)} <= keys
            keyframes_checked += 1
    assert keyframes_checked >= 2
    assert len(keys & first_seen_outside) > 50  # the scenario exercises the later entries


def test_without_the_keyframe_scan_the_frames_depth_points_still_seed_late_entries(tiny_frames, registry):
    """The per-frame check alone (the voxels of the frame's depth points) covers >= 95 % of the
    surface voxels with noisy depth; first-sight-only insertion covers far fewer. The bug it
    catches: the frame's observed voxels left out of the candidates."""
    _, frames = tiny_frames
    for _, volume, optimizer, _ in seeding_run(noisy(frames), registry, seed_scan=False):
        pass
    surface = {tuple(k) for k in volume.surface_voxel_keys(0.025, min_weight=1e-6)}
    keys = {tuple(k) for k in optimizer.source_voxel_keys()}
    assert len(surface & keys) >= 0.95 * len(surface)


@pytest.mark.parametrize("degree", [0, 2])
def test_fixing_the_exposure_gauge_scales_every_colour_by_the_factor(degree):
    """Bug caught: only the DC term scaled (view-dependent colour then changes hue), or the DC
    term scaled without the 0.5 offset of the SH colour (rgb = 0.5 + SH·coefficients), so the
    raw render is not the factor times the old one and the modelled training images change."""
    from omnimap_core.gaussians.projection import sh_to_rgb
    from omnimap_plugins.gaussians.incremental import IncrementalGaussians, IncrementalGaussiansConfig

    class Gain:
        def normalise_exposure(self):
            return 1.3

    optimizer = IncrementalGaussians(IncrementalGaussiansConfig(sh_degree=degree, device="cpu"))
    generator = torch.Generator().manual_seed(0)
    rest = (degree + 1) ** 2 - 1
    optimizer.params["sh_dc"] = torch.nn.Parameter(0.3 * torch.randn(50, 1, 3, generator=generator))
    optimizer.params["sh_rest"] = torch.nn.Parameter(0.05 * torch.randn(50, rest, 3, generator=generator))
    optimizer.camera = Gain()
    directions = torch.nn.functional.normalize(torch.randn(50, 3, generator=generator), dim=1)
    sh = lambda: torch.cat([optimizer.params["sh_dc"], optimizer.params["sh_rest"]], dim=1).detach()
    before = sh_to_rgb(sh(), directions)
    assert (before > 0).all()  # away from the clamp, where scaling is exact
    optimizer._fix_exposure_gauge()
    torch.testing.assert_close(sh_to_rgb(sh(), directions), 1.3 * before, rtol=1e-6, atol=1e-6)
