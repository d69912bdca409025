"""The keyframe buffer's memory bound: the newest views in memory up to the budget, the rest on
disk, every view read back bit-identical."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from omnimap_core.gaussians.keyframe_store import KeyframeStore, TrainingView
from omnimap_core.interfaces import RenderCamera


def view(index: int, width: int = 16, height: int = 12) -> TrainingView:
    generator = torch.Generator().manual_seed(index)
    camera = RenderCamera(torch.eye(3, dtype=torch.float64) * (index + 1), torch.eye(4, dtype=torch.float64), width, height)
    return TrainingView(index, camera, torch.rand(height, width, 3, generator=generator),
                        torch.rand(height, width, generator=generator), torch.rand(height, width, 3, generator=generator))


def test_views_beyond_the_budget_go_to_disk_and_come_back_identical(tmp_path):
    """Bug caught: the budget not enforced (memory grows with every keyframe), the wrong views
    spilled (the newest instead of the oldest), or a view read back from another frame's files
    or in another dtype or layout."""
    per_view = view(0).nbytes  # 16 x 12 x 7 float32 images + 2 SSIM maps of 6 x 2 x 3 float32 = 5664 bytes
    store = KeyframeStore(memory_budget_mb=2.5 * per_view / 2**20, device=torch.device("cpu"), spill_dir=str(tmp_path))
    originals = [view(i) for i in (3, 7, 11, 12, 20)]
    for v in originals:
        store.add(v)
        assert store.memory_bytes <= store.budget_bytes
    assert list(store) == [3, 7, 11, 12, 20] and len(store) == 5 and 11 in store and 4 not in store
    assert store.spilled == 3 and store.memory_bytes == 2 * per_view
    assert store[12] is originals[3] and store[20] is originals[4]  # the two newest stay in memory
    for original in originals:
        back = store[original.frame_index]
        assert back.frame_index == original.frame_index and back.camera is original.camera
        for name in ("rgb", "depth", "normals"):
            got, want = getattr(back, name), getattr(original, name)
            assert got.dtype == want.dtype and got.shape == want.shape and torch.equal(got, want), (original.frame_index, name)
    with pytest.raises(ValueError, match="already in the buffer"):
        store.add(view(7))
    [spill_dir] = tmp_path.iterdir()
    assert sorted(p.name for p in spill_dir.iterdir())[:3] == ["11.depth.npy", "11.normals.npy", "11.rgb.npy"]
    store.close()
    assert not any(tmp_path.iterdir())


def test_a_view_larger_than_the_budget_stays_in_memory_and_zero_means_unbounded(tmp_path):
    """Bug caught: the view just added spilled at once (every draw of the newest keyframe a disk
    read, or an empty memory set), or budget 0 read as "nothing in memory"."""
    tight = KeyframeStore(memory_budget_mb=1e-9, device=torch.device("cpu"), spill_dir=str(tmp_path))
    for i in range(3):
        tight.add(view(i))
    assert tight.spilled == 2 and tight.memory_bytes == view(0).nbytes
    unbounded = KeyframeStore(memory_budget_mb=0, device=torch.device("cpu"), spill_dir=str(tmp_path))
    for i in range(50):
        unbounded.add(view(i))
    assert unbounded.spilled == 0 and unbounded.memory_bytes == 50 * view(0).nbytes
    with pytest.raises(ValueError, match="budget must be >= 0"):
        KeyframeStore(memory_budget_mb=-1, device=torch.device("cpu"))
    tight.clear()
    assert len(tight) == 0 and tight.spilled == 0 and not any(tmp_path.iterdir())


def test_a_failed_write_keeps_the_view_and_names_the_fix(tmp_path):
    """Bug caught: the view dropped from memory before its files were written, so a full disk
    loses a keyframe the map then cannot save."""
    store = KeyframeStore(memory_budget_mb=1e-9, device=torch.device("cpu"), spill_dir=str(tmp_path / "missing"))
    store.add(view(0))
    from omnimap_core.interfaces.errors import OmniMapError

    with pytest.raises(OmniMapError, match="keyframe_spill_dir"):
        store.add(view(1))
    assert list(store) == [0, 1] and store.spilled == 0
    assert torch.equal(store[0].rgb, view(0).rgb)


def test_a_state_save_maps_the_views_on_disk_instead_of_loading_them(tmp_path):
    """Bug caught: a checkpoint that reads every on-disk keyframe back into memory, so the save's
    peak memory is the whole buffer whatever the bound."""
    store = KeyframeStore(memory_budget_mb=1e-9, device=torch.device("cpu"), spill_dir=str(tmp_path))
    views = [view(i) for i in range(3)]
    for v in views:
        store.add(v)
    for v in views:
        camera, images = store.saved_arrays(v.frame_index)
        assert camera is v.camera
        assert isinstance(images["rgb"], np.memmap) == (v.frame_index != 2)  # the newest stays in memory
        for name in ("rgb", "depth", "normals"):
            np.testing.assert_array_equal(images[name], getattr(v, name).numpy())
