"""Visible-set culling (:mod:`omnimap_core.gaussians.culling`): the cells a view keeps hold every
Gaussian the rasterizer would composite (against the shared projection's own test), rendering
the kept subset gives the whole set's image, and an optimiser that culls trains exactly as one
that renders everything."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from omnimap_plugins.cameras.identity import IdentityCamera, IdentityCameraConfig
from omnimap_plugins.gaussians.incremental import IncrementalGaussians, IncrementalGaussiansConfig
from omnimap_plugins.rasterizers.cpu_kernel import CpuKernelRasterizer, CpuKernelRasterizerConfig
from omnimap_plugins.rasterizers.torch_reference import TorchRasterizer

from omnimap_core.gaussians.culling import CellIndex
from omnimap_core.gaussians.keyframe_store import TrainingView
from omnimap_core.gaussians.normals import normals_from_depth
from omnimap_core.gaussians.projection import project_gaussians
from omnimap_core.interfaces import Gaussians, RenderCamera

from .test_rasterizer_torch import intrinsics, pose, random_scene

KERNEL = CpuKernelRasterizer.unavailable_reason()
RASTERIZERS = [pytest.param(TorchRasterizer, id="torch"),
               pytest.param(CpuKernelRasterizer, id="cpu_kernel",
                            marks=pytest.mark.skipif(KERNEL is not None, reason=f"cpu_kernel unavailable: {KERNEL}"))]
BLACK = torch.zeros(3)


def gaussians_of(p: dict) -> Gaussians:
    return Gaussians(**{k: v.float() for k, v in p.items()})


def indexed(means: torch.Tensor, log_scales: torch.Tensor, cell_size: float) -> CellIndex:
    cells = CellIndex(cell_size)
    cells.append(means)
    cells.refresh(means, log_scales)
    return cells


def composited(gaussians: Gaussians, camera: RenderCamera) -> torch.Tensor:
    """Rows the shared projection keeps (radius > 0): what every rasterizer composites."""
    with torch.no_grad():
        return torch.nonzero(project_gaussians(gaussians, camera).radii > 0).squeeze(1)


def surrounding_cloud(n: int, seed: int) -> Gaussians:
    """Gaussians in a 12 m cube around the origin: beside, behind and just in front of a camera
    there, with standard deviations of 3 mm to 0.5 m (a few large ones reach far into the view)."""
    gen = torch.Generator().manual_seed(seed)
    return Gaussians(means=12.0 * torch.rand(n, 3, generator=gen) - 6.0, quats=torch.randn(n, 4, generator=gen),
                     log_scales=math.log(0.003) + math.log(150.0) * torch.rand(n, 3, generator=gen) ** 3,
                     opacity_logits=6.0 * torch.rand(n, generator=gen) - 1.0, sh=torch.randn(n, 1, 3, generator=gen))


@pytest.mark.parametrize("seed", range(6))
def test_the_kept_cells_hold_every_gaussian_the_projection_keeps_and_few_others(seed):
    """Catches a bound that is not conservative (the splat's extent or the Jacobian's spread left
    out, the edge margin m dropped, an edge's sign or the principal point wrong): a composited
    Gaussian in a dropped cell. Dropping only the low-pass part of m passes (the bound's slack
    covers it; checked). Also that the test culls: a camera sees ~1/8 of the directions."""
    gaussians = surrounding_cloud(20_000, seed)
    width, height = (64, 48) if seed % 2 else (41, 97)
    K = intrinsics(0.8 * width * (1 + seed / 4), 0.9 * width, 0.3 * width + seed, 0.6 * height)  # off-centre
    camera = RenderCamera(K, pose(seed), width, height)
    cells = indexed(gaussians.means, gaussians.log_scales, cell_size=0.5)
    kept, needed = cells.visible(camera), composited(gaussians, camera)
    assert len(needed) > 500
    assert torch.isin(needed, kept).all(), f"{int((~torch.isin(needed, kept)).sum())} composited Gaussians culled"
    assert len(kept) < 0.6 * len(gaussians)


def test_single_gaussian_cells_around_the_image_edges_keep_every_splat_that_reaches_it():
    """One Gaussian a cell (the tightest boxes), centres in a band around all four edges, some just
    beyond the near plane: the kept set still holds every composited Gaussian, and the bound culls
    beyond the edges (a bound that keeps everything fails). The bound has slack (‖J‖_F >= ‖J‖_2,
    the splat's extent at full opacity), so a margin of only MARGIN_PX passes here (checked); the
    random clouds above catch that and a missing spread term or box half size."""
    width, height = 48, 36
    K = intrinsics(40.0, 44.0, 23.5, 17.0)
    camera = RenderCamera(K, torch.eye(4, dtype=torch.float64), width, height)
    gen = torch.Generator().manual_seed(3)
    n = 40_000
    z = torch.cat([0.011 + 0.05 * torch.rand(n // 4, generator=gen), 0.05 + 5.0 * torch.rand(n - n // 4, generator=gen)])
    # centres in a 40 px band around the image, none inside it
    u = -40.0 + (width + 79.0) * torch.rand(4 * n, generator=gen)
    v = -40.0 + (height + 79.0) * torch.rand(4 * n, generator=gen)
    outside = (u < 0) | (u > width - 1) | (v < 0) | (v > height - 1)
    u, v = u[outside][:n], v[outside][:n]
    means = torch.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], -1).float()
    gaussians = Gaussians(means=means, quats=torch.randn(n, 4, generator=gen),
                          log_scales=(torch.log(z)[:, None] + math.log(0.02) * torch.rand(n, 3, generator=gen) - 1.0).float(),
                          opacity_logits=torch.full((n,), 8.0), sh=torch.zeros(n, 1, 3))
    cells = indexed(gaussians.means, gaussians.log_scales, cell_size=1e-4)
    assert cells.cells == n
    kept, needed = cells.visible(camera), composited(gaussians, camera)
    assert 0.05 * n < len(needed) < len(kept) < 0.9 * n
    assert torch.isin(needed, kept).all(), f"{int((~torch.isin(needed, kept)).sum())} composited Gaussians culled"


def test_cells_follow_the_gaussians_once_refreshed_and_new_gaussians_get_cells():
    """Catches boxes that are not recomputed from the current centres (a Gaussian moved into view
    stays culled), Gaussians appended after the grouping that belong to no cell, and culling
    with boxes not yet computed."""
    camera = RenderCamera(intrinsics(30.0, 30.0, 15.5, 11.5), torch.eye(4, dtype=torch.float64), 32, 24)
    behind = torch.tensor([[0.0, 0.0, -2.0], [0.3, 0.1, -3.0]])
    log_scales = torch.full((2, 3), math.log(0.01))
    cells = indexed(behind, log_scales, cell_size=0.5)
    assert len(cells.visible(camera)) == 0
    in_front = -behind
    cells.mark_moved()
    cells.refresh(in_front, log_scales)
    assert cells.visible(camera).tolist() == [0, 1]
    grown = torch.cat([in_front, torch.tensor([[0.0, 0.0, 1.0], [0.0, 0.0, -1.0]])])
    cells.append(grown)
    with pytest.raises(RuntimeError, match="refresh"):  # new cells have no boxes until refreshed
        cells.visible(camera)
    cells.refresh(grown, torch.full((4, 3), math.log(0.01)))  # the new cells' boxes, without marking
    assert cells.visible(camera).tolist() == [0, 1, 2]


def test_a_refresh_of_some_cells_recomputes_those_cells_boxes_from_all_their_members():
    """Every Gaussian moves from behind the camera to in front of it, but only the cells of
    rows 0 and 2 are marked moved: those cells (row 3 shares row 2's) become visible and row 1's
    stays culled until its cell is marked too. Catches boxes written to the wrong cells (the
    moved cells' positions among all cells mixed up) and a cell's box taken from its moved row
    alone (row 3 left out)."""
    camera = RenderCamera(intrinsics(30.0, 30.0, 15.5, 11.5), torch.eye(4, dtype=torch.float64), 32, 24)
    behind = torch.tensor([[0.0, 0.0, -2.0], [0.3, 0.1, -3.0], [0.6, 0.1, -2.1], [0.7, 0.2, -2.3]])
    log_scales = torch.full((4, 3), math.log(0.01))
    cells = indexed(behind, log_scales, cell_size=0.5)
    assert cells.cells == 3 and cells.cell[2] == cells.cell[3]
    in_front = -behind
    marked = torch.zeros(cells.cells, dtype=torch.bool)
    marked[cells.cell[[0, 2]]] = True
    cells.mark_moved(marked)
    cells.refresh(in_front, log_scales)
    assert cells.visible(camera).tolist() == [0, 2, 3]
    cells.mark_moved()
    cells.refresh(in_front, log_scales)
    assert cells.visible(camera).tolist() == [0, 1, 2, 3]


def test_a_saved_grouping_loads_as_it_was_and_a_broken_one_is_refused_by_name():
    """A grouping saved and loaded culls as the one saved; a saved grouping with an empty cell
    (whose box the refresh's reduction over each cell's rows cannot form) or a row missing from
    its order is refused naming the array, not turned into boxes of other cells' rows."""
    camera = RenderCamera(intrinsics(30.0, 30.0, 15.5, 11.5), torch.eye(4, dtype=torch.float64), 32, 24)
    means = torch.tensor([[0.0, 0.0, 2.0], [0.3, 0.1, 3.0], [0.6, 0.1, -2.1], [0.7, 0.2, 2.3]])
    log_scales = torch.full((4, 3), math.log(0.01))
    saved = indexed(means, log_scales, cell_size=0.5).state_dict()
    restored = CellIndex(0.5)
    restored.load_state_dict(saved, means)
    restored.refresh(means, log_scales)
    assert restored.visible(camera).tolist() == [0, 1, 3]
    empty_cell = {**saved, "cells.offsets": np.concatenate([saved["cells.offsets"][:1], saved["cells.offsets"]])}
    with pytest.raises(ValueError, match="cells.offsets"):
        CellIndex(0.5).load_state_dict(empty_cell, means)
    repeated_row = {**saved, "cells.order": np.array([0, 0, 2, 3])}
    with pytest.raises(ValueError, match="cells.order"):
        CellIndex(0.5).load_state_dict(repeated_row, means)


@pytest.mark.parametrize("rasterizer_class", RASTERIZERS)
def test_rendering_the_kept_subset_gives_the_whole_sets_image(rasterizer_class):
    """Catches a subset whose rows are out of order (depth ties broken differently: two Gaussians
    at one depth on either side of a cell boundary, the later cell holding the lower row) and any
    composited Gaussian culled."""
    width, height = 48, 40
    K = intrinsics(45.0, 45.0, 23.5, 19.5)
    T = pose(7)
    p = random_scene(7, 3000, width, height, K, T)
    # a tie: rows 10 and 11 at the same depth, overlapping on screen, in cells in the other order
    centre = T[:3, :3] @ torch.tensor([0.0, 0.0, 2.0], dtype=torch.float64) + T[:3, 3]
    side = T[:3, 0]
    cell_size = 0.25
    boundary = torch.round(centre / cell_size) * cell_size
    for row, sign in ((10, 1.0), (11, -1.0)):
        p["means"][row] = centre + (boundary - centre) @ side * side + sign * 1e-3 * side
        p["log_scales"][row] = math.log(0.05)
        p["opacity_logits"][row] = 0.0
    p["sh"][10], p["sh"][11] = 2.0, -2.0
    gaussians = gaussians_of(p)
    camera = RenderCamera(K, T, width, height)
    cells = indexed(gaussians.means, gaussians.log_scales, cell_size)
    rows = cells.visible(camera)
    assert len(rows) < len(gaussians)
    rasterizer = rasterizer_class()
    with torch.no_grad():
        whole = rasterizer.render(gaussians, camera, BLACK)
        part = rasterizer.render(Gaussians(**{k: getattr(gaussians, k)[rows] for k in
                                              ("means", "quats", "log_scales", "opacity_logits", "sh")}), camera, BLACK)
    for name in ("rgb", "depth", "alpha"):
        torch.testing.assert_close(getattr(part, name), getattr(whole, name), rtol=0.0, atol=1e-6)


def optimiser(cull_cell_size, p: dict, rasterizer_class, adam_rows: str = "visible") -> IncrementalGaussians:
    """An optimiser holding the scene ``p``, means learning fast (Gaussians cross cell boxes). The
    kernel runs one thread: its per-thread gradient sums are added in the order the threads
    finish, which Adam's normalised steps would turn into differences between any two runs."""
    opt = IncrementalGaussians(IncrementalGaussiansConfig(cull_cell_size=cull_cell_size, lr_means=0.2, adam_rows=adam_rows))
    rasterizer = CpuKernelRasterizer(CpuKernelRasterizerConfig(threads=1)) if rasterizer_class is CpuKernelRasterizer else rasterizer_class()
    opt.bind(rasterizer, IdentityCamera(IdentityCameraConfig()))
    start = {"means": p["means"], "quats": p["quats"], "log_scales": p["log_scales"], "opacity_logits": p["opacity_logits"],
             "sh_dc": p["sh"][:, :1], "sh_rest": p["sh"][:, 1:]}
    opt._replace_parameters(lambda name, old, state: start[name].float().clone())  # the cells are grouped on first use
    return opt


def synchronise(target: IncrementalGaussians, source: IncrementalGaussians) -> None:
    """Give ``target`` the parameters and Adam moments of ``source`` (in place: the optimiser
    keeps its tensors, and ``target`` its cells)."""
    with torch.no_grad():
        for name, param in source.params.items():
            target.params[name].copy_(param)
            for key, value in source.optimizer.state[param].items():
                target.optimizer.state[target.params[name]][key].copy_(value)


def sliding_views(p: dict, K: torch.Tensor, T: torch.Tensor, width: int, height: int) -> list[TrainingView]:
    """Four views of the scene ``p`` moved by 1 cm, sliding sideways: each sees a part."""
    views = []
    truth = gaussians_of({**p, "means": p["means"] + 0.01})
    for i in range(4):
        T_i = T.clone()
        T_i[:3, 3] += T[:3, 0] * (0.6 * i - 0.9)
        camera = RenderCamera(K, T_i, width, height)
        with torch.no_grad():
            target = TorchRasterizer().render(truth, camera, BLACK)
        views.append(TrainingView(i, camera, target.rgb.clamp(0, 1), target.depth, normals_from_depth(target.depth, K)))
    return views


def coinciding_views(p: dict, K: torch.Tensor, T: torch.Tensor, width: int, height: int) -> list[TrainingView]:
    """Two views from one camera of the scene ``p`` moved by 1 and by 2 cm: each sees every cell
    the step keeps, with a gradient of its own."""
    camera = RenderCamera(K, T, width, height)
    views = []
    for i, shift in enumerate((0.01, 0.02)):
        with torch.no_grad():
            target = TorchRasterizer().render(gaussians_of({**p, "means": p["means"] + shift}), camera, BLACK)
        views.append(TrainingView(i, camera, target.rgb.clamp(0, 1), target.depth, normals_from_depth(target.depth, K)))
    return views


@pytest.mark.parametrize("make_views", [sliding_views, coinciding_views], ids=["sliding", "coinciding"])
@pytest.mark.parametrize("adam_rows", ["all", "visible"])
@pytest.mark.parametrize("rasterizer_class", RASTERIZERS)
def test_an_optimiser_that_culls_trains_as_one_that_renders_everything(rasterizer_class, adam_rows, make_views):
    """Eight iterations over four views each seeing part of the scene (``sliding``), or over two
    views that each see all of the step's cells (``coinciding``), with and without culling: each
    step, from the same parameters, ends at the same parameters, whichever rows Adam steps.
    Catches gradients of the subset not scattered back to their rows (or to the wrong rows), a
    parameter left out, one view's gradient kept instead of the views' sum, cell boxes not
    refreshed after a step (the Gaussians, 7-18 mm wide, move up to 20 cm (~4 px) a step across
    5 cm cells), and, stepping the visible rows, rows marked shown at the wrong positions. The
    two are brought back together after every step: rendering a subset
    rounds differently from rendering everything (by 1e-7 after one step), and with the means'
    learning rate this high eight free-running steps amplify that to centimetres."""
    width, height = 40, 32
    K = intrinsics(36.0, 36.0, 19.5, 15.5)
    T = pose(3)
    p = random_scene(3, 2500, width, height, K, T, sh_degree=1, log_scale=(-5.0, -4.0))  # 7-18 mm: tight boxes
    views = make_views(p, K, T, width, height)
    reference, culling = optimiser(None, p, rasterizer_class, adam_rows), optimiser(0.05, p, rasterizer_class, adam_rows)
    for step in range(8):
        reference._iterate(views, adam_rows)
        culling._iterate(views, adam_rows)
        for name in reference.params:
            torch.testing.assert_close(culling.params[name], reference.params[name], rtol=1e-5, atol=1e-5, msg=f"{name}, step {step}")
        synchronise(culling, reference)
    moved = (culling.params["means"] - torch.as_tensor(p["means"]).float()).norm(dim=1)
    assert moved.max() > 0.5


@pytest.mark.parametrize("adam_rows", ["all", "visible"])
@pytest.mark.parametrize("rasterizer_class", RASTERIZERS)
def test_culling_where_every_gaussian_is_in_view_with_one_view_steps_between(rasterizer_class, adam_rows):
    """Steps in turn over two wide views that see every Gaussian (so the step's kept rows are all
    rows: its gradients are taken as gathered, without the scatter into full-size ones), over one
    of them alone (stepping every row, such a step is not culled at all) and over four narrow
    sliding views, with and without culling: each step ends at the same parameters. Catches the
    kept rows left cell after cell instead of ascending (their gradients land on other rows) and
    the boxes not marked for a refresh after an un-culled step (the narrow views then cull
    Gaussians that moved into them: they move across the 5 cm cells at this learning rate)."""
    width, height = 40, 32
    K = intrinsics(36.0, 36.0, 19.5, 15.5)
    T = pose(3)
    p = random_scene(3, 2500, width, height, K, T, sh_degree=1, log_scale=(-5.0, -4.0))
    p = {name: value[4:] for name, value in p.items()}  # without the ones behind the camera and far off-screen
    wide = coinciding_views(p, intrinsics(9.0, 9.0, 19.5, 15.5), T, width, height)  # a quarter of the focal length
    steps = [wide, wide[1:], sliding_views(p, K, T, width, height)]
    reference, culling = optimiser(None, p, rasterizer_class, adam_rows), optimiser(0.05, p, rasterizer_class, adam_rows)
    for step in range(9):
        reference._iterate(steps[step % 3], adam_rows)
        culling._iterate(steps[step % 3], adam_rows)
        if step == 0:  # many cells, each seen by both wide views
            culling._sync_cells()
            assert culling.cells.cells > 50 and all(bool(culling.cells.visible_cells(v.camera).all()) for v in wide)
        for name in reference.params:
            torch.testing.assert_close(culling.params[name], reference.params[name], rtol=1e-5, atol=1e-5, msg=f"{name}, step {step}")
        if not (adam_rows == "all" and step % 3 == 1):
            # (an un-culled step leaves both the same: bringing them together is an edit the cell
            # index would notice, which would hide a missing refresh after that step)
            synchronise(culling, reference)
    moved = (culling.params["means"] - torch.as_tensor(p["means"]).float()).norm(dim=1)
    assert moved.max() > 0.5


def test_an_optimiser_that_culls_follows_centres_edited_outside_its_steps():
    """Centres moved in place (no add, prune or step: an edit the cell index is not told of) are
    culled where they are now: after a step on the rightmost view, every centre is moved 1.8 m to
    the right, so the part the leftmost view saw comes into the rightmost view; the next step on
    it is given every Gaussian the projection composites there. Catches boxes refreshed only for
    the cells the optimiser's own last step marked (the part moved in stays culled)."""
    width, height = 40, 32
    K = intrinsics(36.0, 36.0, 19.5, 15.5)
    T = pose(3)
    p = random_scene(3, 2500, width, height, K, T, log_scale=(-5.0, -4.0))
    views = sliding_views(p, K, T, width, height)
    shift = (1.8 * T[:3, 0]).float()

    def counting(opt):
        given = []
        render = opt.rasterizer.render
        opt.rasterizer.render = lambda gaussians, camera, background: given.append(len(gaussians.means)) or render(gaussians, camera, background)
        return given

    edited = optimiser(0.05, p, TorchRasterizer)
    given = counting(edited)
    edited._iterate(views[3:], "visible")
    with torch.no_grad():
        edited.params["means"] += shift
    edited._iterate(views[3:], "visible")
    needed = len(composited(edited.gaussians(), views[3].camera))
    assert needed > 100 and given[1] >= needed
