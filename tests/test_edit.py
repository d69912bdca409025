"""``omnimap edit``: recolour, remove, duplicate and move an object of a Gaussian map."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from omnimap_apps.edit import quaternion_of, yaw_rotation
from omnimap_core.gaussians.ply import read_gaussians_ply
from omnimap_core.interfaces import RenderCamera


def render(registry, map_dir, index: int):
    """The map's field rendered at mapped frame ``index`` (rgb [H, W, 3], and each pixel's instance)."""
    cameras = json.loads((map_dir / "trajectory.json").read_text())
    camera = RenderCamera.from_numpy(np.array(cameras["K"]), np.array(cameras["frames"][str(index)]), cameras["width"], cameras["height"])
    _, rasterizer = registry.build_default("rasterizer", "cpu_kernel")
    with torch.no_grad():
        out = rasterizer.render(read_gaussians_ply(map_dir / "gaussians.ply"), camera, torch.zeros(3))
    return out.rgb.numpy(), out.instance.numpy()


def best_view(registry, map_dir, instance: int) -> int:
    """The mapped frame in which the instance covers the most pixels."""
    frames = json.loads((map_dir / "trajectory.json").read_text())["frames"]
    return max((int(i) for i in frames), key=lambda i: int((render(registry, map_dir, i)[1] == instance).sum()))


def run_edit(omnimap_command, *args):
    code, out, err = omnimap_command("edit", *args)
    assert code == 0, err
    return json.loads(out)


def test_recolor_paints_the_object_and_nothing_else(gaussian_map, registry, tmp_path, omnimap_command):
    """Bug caught: the colour written into the SH coefficients without the 0.5 offset or the C0
    factor (the rendered object then has another colour), view-dependent terms left, other
    objects' Gaussians recoloured."""
    result = run_edit(omnimap_command, f"map={gaussian_map}", "object=cabinet", "op=recolor", "color=[0.9,0.1,0.2]", f"out={tmp_path / 'red'}")
    view = best_view(registry, gaussian_map, result["instance"])
    before, ids = render(registry, gaussian_map, view)
    after, _ = render(registry, tmp_path / "red", view)
    mine = ids == result["instance"]
    assert mine.sum() > 100
    opaque = mine & (before.sum(axis=2) > 0.05)
    assert np.abs(after[opaque] - [0.9, 0.1, 0.2]).mean() < 0.05
    others = (ids != result["instance"]) & (ids > 0)
    assert np.abs(after[others] - before[others]).max(axis=1).mean() < 0.01


def test_remove_changes_the_renders_only_where_the_object_was(gaussian_map, registry, tmp_path, omnimap_command):
    """Bug caught: Gaussians of other objects removed (renders change away from the object), the
    object's own left (its instance still rendered), its codebook entry kept (a query finds it)."""
    result = run_edit(omnimap_command, f"map={gaussian_map}", "object=box", "op=remove", f"out={tmp_path / 'gone'}")
    for index in (best_view(registry, gaussian_map, result["instance"]), 5, 15, 25):
        before, ids = render(registry, gaussian_map, index)
        after, after_ids = render(registry, tmp_path / "gone", index)
        assert not (after_ids == result["instance"]).any()
        changed = np.abs(after - before).max(axis=2) > 1e-4
        if not (ids == result["instance"]).any():
            assert not changed.any()
            continue
        region = torch.nn.functional.max_pool2d(torch.from_numpy((ids == result["instance"]).astype(np.float32))[None, None],
                                                9, stride=1, padding=4)[0, 0].numpy() > 0  # the object's pixels and their splats' reach
        assert changed[~region].sum() <= 0.001 * changed.size, index
    from omnimap_apps.query import load_instance_map

    assert result["instance"] not in load_instance_map(tmp_path / "gone").instance_ids.tolist()


def test_remove_shows_what_was_behind_the_object(gaussian_map, registry, tmp_path, omnimap_command):
    """Where the removed ball hid surface that other frames saw, the edited map renders that surface:
    at the mapped frame that sees the ball best, the GT scene without the ball gives what is behind;
    its pixels some frame saw are covered (alpha >= 0.5 on >= 95 %; measured 100 %) and match it
    (mean abs error < 0.12; measured 0.06, against 0.03 elsewhere in the view). Bug caught (checked):
    the object hidden by painting its Gaussians black instead of deleting them (a black hole where
    it stood). Not caught: other objects' Gaussians within ``distance`` taken with it (what they
    cover near the ball, no frame saw)."""
    from omnimap_apps.objects import SavedMap, match_ground_truth
    from omnimap_plugins.datasets.synthetic import SyntheticConfig, SyntheticSource
    from omnimap_plugins.datasets.synthetic.scene import SceneRenderer

    result = run_edit(omnimap_command, f"map={gaussian_map}", "object=ball", "op=remove", "distance=0.3", f"out={tmp_path / 'gone'}")
    source = SyntheticSource(SyntheticConfig(width=160, height=120, focal=130.0, num_frames=30, novel_views=2))
    gt = {obj.instance: g for obj, g, _ in match_ground_truth(SavedMap(gaussian_map), source.ground_truth())}[result["instance"]]
    frames = json.loads((gaussian_map / "trajectory.json").read_text())["frames"]
    index = max(frames, key=lambda i: int((source.renderer.render(source.K, np.array(frames[i]), 160, 120)["instance"] == gt).sum()))
    T = np.array(frames[index])
    hidden = source.renderer.render(source.K, T, 160, 120)["instance"] == gt
    behind = SceneRenderer([o for o in source.renderer.objects if o.instance_id != gt]).render(source.K, T, 160, 120)
    seen_behind = hidden & source._observed_pixels(behind["depth"], T, source._delivered_depths())
    assert seen_behind.sum() > 100
    cameras = json.loads((gaussian_map / "trajectory.json").read_text())
    _, rasterizer = registry.build_default("rasterizer", "cpu_kernel")
    with torch.no_grad():
        after = rasterizer.render(read_gaussians_ply(tmp_path / "gone" / "gaussians.ply"),
                                  RenderCamera.from_numpy(np.array(cameras["K"]), T, 160, 120), torch.zeros(3))
    assert (after.alpha.numpy()[seen_behind] >= 0.5).mean() >= 0.95
    assert np.abs(after.rgb.numpy()[seen_behind] - behind["rgb"][seen_behind]).mean() < 0.12


def test_duplicate_and_move_transform_the_gaussians_exactly_and_compose(gaussian_map, tmp_path, omnimap_command):
    """Bug caught: the copy's centres turned about the origin instead of the object's centre, its
    orientations not turned with it, the copy not registered as an instance (the query then
    finds one box), an edit of an edited map losing the first edit."""
    original = read_gaussians_ply(gaussian_map / "gaussians.ply")
    first = run_edit(omnimap_command, f"map={gaussian_map}", "object=ball", "op=duplicate", "offset=[0.5,-0.3,0.0]", "yaw_deg=30",
                     f"out={tmp_path / 'two'}")
    copy = read_gaussians_ply(tmp_path / "two" / "gaussians.ply")
    new = copy.instance_ids == first["new_instance"]
    source = original.instance_ids == first["instance"]
    assert int(new.sum()) >= int(source.sum()) > 0 and len(copy) == len(original) + int(new.sum())
    rotation, centre = np.array(first["rotation"]), np.array(first["centre"])
    np.testing.assert_allclose(centre, original.means[selected(gaussian_map, original, first)].double().mean(dim=0).numpy(), atol=1e-6)
    chosen = selected(gaussian_map, original, first)
    assert int(new.sum()) == int(chosen.sum())
    chosen_means = original.means[chosen].double().numpy()
    expected = (chosen_means - centre) @ rotation.T + centre + [0.5, -0.3, 0.0]
    np.testing.assert_allclose(copy.means[new].double().numpy(), expected, atol=1e-5)
    angle = np.arccos(np.clip(rotation[0, 0], -1, 1))
    assert np.degrees(angle) == pytest.approx(30.0, abs=1e-6)
    q = torch.from_numpy(quaternion_of(rotation))
    from omnimap_apps.edit import quaternion_multiply

    turned = quaternion_multiply(q[None].double(), original.quats[chosen].double())
    np.testing.assert_allclose(copy.quats[new].double().numpy(), turned.numpy(), atol=1e-6)
    from omnimap_apps.objects import SavedMap

    saved = SavedMap(tmp_path / "two")
    balls = [i for i, caps in zip(saved.instances.instance_ids.tolist(), saved.instances.captions) if "ball" in caps]
    assert first["new_instance"] in balls and first["instance"] in balls
    second = run_edit(omnimap_command, f"map={tmp_path / 'two'}", "object=box", "op=move", "offset=[0,0.4,0]", f"out={tmp_path / 'three'}")
    log = json.loads((tmp_path / "three" / "edit.json").read_text())
    assert [e["op"] for e in log["edits"]] == ["duplicate", "move"]
    moved = read_gaussians_ply(tmp_path / "three" / "gaussians.ply")
    assert len(moved) == len(copy) and second["gaussians"] > 0


def selected(map_dir, splats, result) -> torch.Tensor:
    """The Gaussians of ``splats`` the edit ``result`` took, recomputed from the source map."""
    from omnimap_apps.edit import select_gaussians
    from omnimap_apps.objects import SavedMap

    voxels = SavedMap(map_dir).by_instance(result["instance"], surface=False).voxels
    return select_gaussians(splats, result["instance"], voxels, result["distance_m"])


def test_yaw_rotation_is_a_rotation_about_up():
    up = np.array([0.0, 0.0, 1.0])
    r = yaw_rotation(up, 90.0)
    np.testing.assert_allclose(r @ [1, 0, 0], [0, 1, 0], atol=1e-12)
    np.testing.assert_allclose(r @ up, up, atol=1e-12)
    for angle in (0.0, 45.0, 179.0, 180.0, -120.0):
        r = yaw_rotation(up, angle)
        w, x, y, z = quaternion_of(r)
        rebuilt = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])
        np.testing.assert_allclose(rebuilt, r, atol=1e-12)


def test_edit_never_touches_its_source_and_edited_maps_are_not_measured(gaussian_map, tmp_path, omnimap_command):
    """Bug caught: an output inside the source map (the source then holds a copy of itself), the
    source's files rewritten, geometry commands reading an edited map's stale mesh."""
    import hashlib

    digest = lambda: {p.relative_to(gaussian_map): hashlib.sha256(p.read_bytes()).hexdigest()
                      for p in sorted(gaussian_map.rglob("*")) if p.is_file()}
    before = digest()
    code, _, err = omnimap_command("edit", f"map={gaussian_map}", "object=box", "op=remove", f"out={gaussian_map / 'inside'}")
    assert code == 1 and "outside the map being edited" in err
    run_edit(omnimap_command, f"map={gaussian_map}", "object=box", "op=move", "offset=[0.1,0,0]", f"out={tmp_path / 'moved'}")
    assert digest() == before
    code, _, err = omnimap_command("measure", f"map={tmp_path / 'moved'}", "object=box")
    assert code == 1 and "is an edited map" in err
