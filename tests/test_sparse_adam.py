"""Adam over some rows (:mod:`omnimap_core.gaussians.sparse_adam`) against torch's Adam and a
float64 hand-written one, and the optimiser's ``adam_rows=visible`` against ``all``."""

from __future__ import annotations

import pytest
import torch
from omnimap_plugins.rasterizers.torch_reference import TorchRasterizer

from omnimap_core.gaussians.sparse_adam import adam_step_rows

from .test_culling import optimiser, sliding_views
from .test_rasterizer_torch import intrinsics, pose, random_scene

BETAS, EPS = (0.9, 0.999), 1e-15


def two_parameters(seed: int) -> tuple[torch.nn.Parameter, torch.nn.Parameter]:
    gen = torch.Generator().manual_seed(seed)
    return (torch.nn.Parameter(torch.randn(50, 3, generator=gen)), torch.nn.Parameter(torch.randn(50, 1, 3, generator=gen)))


def gradients(step: int, params) -> list[torch.Tensor]:
    gen = torch.Generator().manual_seed(100 + step)
    return [torch.randn(p.shape, generator=gen) * (1 + step) for p in params]


def adam(params, fused: bool) -> torch.optim.Adam:
    return torch.optim.Adam([{"params": [params[0]], "lr": 0.05}, {"params": [params[1]], "lr": 0.003}],
                            betas=BETAS, eps=EPS, fused=fused)


@pytest.mark.parametrize("fused", [False, True])
def test_every_row_stepped_is_torchs_adam_and_its_state_steps_on_densely(fused):
    """All rows for four steps, then torch's own step: the same values as torch's Adam throughout.
    Catches a moment or bias correction off (beta1 for beta2, 1 - beta**t without the power), the
    learning rate of the wrong group, and a state that torch's step cannot continue (a step count
    of the wrong type)."""
    ours, theirs = two_parameters(0), two_parameters(0)
    mine, reference = adam(ours, fused), adam(theirs, fused)
    rows = torch.arange(50)
    for step in range(5):
        grads = gradients(step, ours)
        for p, g in zip(theirs, grads):
            p.grad = g.clone()
        reference.step()
        if step < 4:
            adam_step_rows(mine, rows, {p: g for p, g in zip(ours, grads)})
        else:
            for p, g in zip(ours, grads):
                p.grad = g.clone()
            mine.step()
        for a, b in zip(ours, theirs):
            torch.testing.assert_close(a, b, rtol=1e-6, atol=1e-6 * 0.05, msg=f"step {step}")


def test_rows_left_out_stay_put_and_rows_stepped_use_the_global_step_count():
    """Rows stepped at some steps only, against Adam written out in float64 per row: a row first
    stepped at step 3 is bias-corrected with t = 3 (the count advances every step), a row left out
    keeps its value and both moments bit for bit. Catches a per-row count, moments decayed for
    rows left out, and rows written back to the wrong positions."""
    params = two_parameters(1)
    optimizer = adam(params, fused=False)
    start = [p.detach().double().clone() for p in params]
    m = [torch.zeros_like(s) for s in start]
    v = [torch.zeros_like(s) for s in start]
    value = [s.clone() for s in start]
    lrs = (0.05, 0.003)
    schedule = [torch.tensor([0, 3, 7]), torch.tensor([7, 8]), torch.tensor([1, 3, 9, 20]), torch.tensor([], dtype=torch.long)]
    for t, rows in enumerate(schedule, start=1):
        grads = [g[rows] for g in gradients(t, params)]
        before = [(p.detach().clone(), {key: optimizer.state[p][key].clone() for key in ("exp_avg", "exp_avg_sq")}
                   if optimizer.state[p] else None) for p in params]
        adam_step_rows(optimizer, rows, {p: g for p, g in zip(params, grads)})
        for k in range(2):
            g = grads[k].double()
            m[k][rows] = BETAS[0] * m[k][rows] + (1 - BETAS[0]) * g
            v[k][rows] = BETAS[1] * v[k][rows] + (1 - BETAS[1]) * g * g
            m_hat, v_hat = m[k][rows] / (1 - BETAS[0] ** t), v[k][rows] / (1 - BETAS[1] ** t)
            value[k][rows] -= lrs[k] * m_hat / (v_hat.sqrt() + EPS)
            torch.testing.assert_close(params[k].detach().double(), value[k], rtol=1e-6, atol=1e-6 * lrs[k])
            out = torch.ones(50, dtype=torch.bool)
            out[rows] = False
            assert torch.equal(params[k].detach()[out], before[k][0][out])
            if before[k][1] is not None:
                for key, moment in before[k][1].items():
                    assert torch.equal(optimizer.state[params[k]][key][out], moment[out]), key
        assert float(optimizer.state[params[0]]["step"]) == t


def test_non_plain_adam_is_refused():
    params = two_parameters(2)
    optimizer = torch.optim.Adam(params, weight_decay=0.01)
    with pytest.raises(ValueError, match="plain Adam"):
        adam_step_rows(optimizer, torch.arange(3), {params[0]: torch.zeros(3, 3)})


@pytest.mark.parametrize("cull_cell_size", [None, 0.05])
def test_stepping_the_visible_rows_leaves_unseen_gaussians_where_all_rows_move_them(cull_cell_size):
    """A step on the two leftmost views, then one on the rightmost: from zero moments the first
    step is the same both ways (a zero gradient moves nothing yet); the second moves the Gaussians
    only the first step showed along their momentum when every row is stepped, and leaves them
    exactly where they were when only the visible rows are; the Gaussians the second step shows
    (none shown before) end at the same values both ways. Catches the rows of only one view of a
    step counted as shown, all rows stepped anyway, and visible rows left out."""
    width, height = 40, 32
    K = intrinsics(36.0, 36.0, 19.5, 15.5)
    T = pose(3)
    p = random_scene(3, 2500, width, height, K, T, sh_degree=1, log_scale=(-5.0, -4.0))
    views = sliding_views(p, K, T, width, height)
    left, right = views[0], views[3]

    def shown_by(opt, view) -> torch.Tensor:
        with torch.no_grad():
            return TorchRasterizer().render(opt.gaussians(), view.camera, torch.zeros(3)).radii > 0

    every, visible = optimiser(cull_cell_size, p, TorchRasterizer, "all"), optimiser(cull_cell_size, p, TorchRasterizer, "visible")
    shown_left = shown_by(visible, left) | shown_by(visible, views[1])
    for opt in (every, visible):
        opt._iterate([left, views[1]], opt.config.adam_rows)
    after_first = {name: param.detach().clone() for name, param in visible.params.items()}
    for name in every.params:  # from zero moments a zero gradient moves nothing: the same first step
        torch.testing.assert_close(visible.params[name], every.params[name], rtol=0.0, atol=1e-6)
    shown_right = shown_by(visible, right)
    only_left, only_right = shown_left & ~shown_right, shown_right & ~shown_left
    assert int(only_left.sum()) > 100 and int(only_right.sum()) > 100
    for opt in (every, visible):
        opt._iterate([right], opt.config.adam_rows)
    means_every, means_visible = every.params["means"].detach(), visible.params["means"].detach()
    assert torch.equal(means_visible[only_left], after_first["means"][only_left])
    moved = (means_every[only_left] - after_first["means"][only_left]).abs().amax(1) > 0
    assert moved.float().mean() > 0.9  # (those the first view showed with a zero gradient stay put)
    for name in every.params:
        torch.testing.assert_close(visible.params[name][only_right], every.params[name][only_right], rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("mapping, refinement", [("all", "visible"), ("visible", "all")])
def test_the_mapping_and_the_refinement_step_the_rows_their_keys_name(mapping, refinement, registry, tiny_frames,
                                                                      monkeypatch):
    """Three frames through a Mapper (warm-up and per-frame steps) then its refinement: the
    mapping's steps take ``adam_rows``, the refinement's ``post_adam_rows``, both ways round; a
    value outside the two is refused naming its key. Catches the keys swapped in either place."""
    from omnimap_plugins.gaussians import incremental

    from omnimap_core.interfaces.errors import ConfigError
    from omnimap_core.mapper import Mapper

    with pytest.raises(ConfigError, match="gaussians.post_adam_rows"):
        incremental.IncrementalGaussians(incremental.IncrementalGaussiansConfig(post_adam_rows="some"))
    source, frames = tiny_frames
    mapper = Mapper.from_overrides(["experiment=tiny", "gaussians=incremental", "gaussians.warmup_iters=2",
                                    "gaussians.window_size=1", "gaussians.post_iters=2", f"gaussians.adam_rows={mapping}",
                                    f"gaussians.post_adam_rows={refinement}"], registry, source.class_names)
    calls = []
    monkeypatch.setattr(mapper.gaussians, "_iterate", lambda views, adam_rows: calls.append(adam_rows))
    for frame in frames[:3]:
        mapper.integrate(frame)
    assert calls == [mapping] * 4  # 2 warm-up steps, then one a frame
    calls.clear()
    mapper.gaussians.finish()
    assert calls == [refinement] * 2
