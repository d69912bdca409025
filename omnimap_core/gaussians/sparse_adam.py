"""Adam over some rows of its parameters: the Gaussians an iteration's views showed.

Reference 3DGS steps every Gaussian every iteration: one no view of the iteration showed has a
zero gradient, yet its moments decay and it keeps moving along its momentum. That costs
O(map) per iteration however little of the map the views see. gsplat's ``SelectiveAdam`` (and
Taming 3DGS's sparse Adam) update only the visible rows: their moments and values follow Adam's
update exactly, with the bias correction of the optimiser's step count (one count per parameter,
advanced every step, as if every row took part); the other rows, their moments included, stay
as they are until a view shows them again.

The state is ``torch.optim.Adam``'s own (``step``, ``exp_avg``, ``exp_avg_sq`` per parameter), so
an optimiser stepped this way saves, loads and steps densely as any other.
"""

from __future__ import annotations

import math

import torch


def adam_step_rows(optimizer: torch.optim.Adam, rows: torch.Tensor, grads: dict[torch.Tensor, torch.Tensor]) -> None:
    """One Adam step of ``optimizer`` on rows ``rows`` (int64 [R], distinct) of the parameters in
    ``grads`` (parameter -> its gradient on those rows, [R, ...]); every other row and the
    parameters not in ``grads`` are left untouched. Plain Adam only: no weight decay, AMSGrad or
    maximisation (an error otherwise)."""
    with torch.no_grad():
        for group in optimizer.param_groups:
            if group["weight_decay"] or group["amsgrad"] or group["maximize"]:
                raise ValueError("adam_step_rows: plain Adam only (weight_decay 0, amsgrad and maximize off)")
            beta1, beta2 = group["betas"]
            for param in group["params"]:
                grad = grads.get(param)
                if grad is None:
                    continue
                state = optimizer.state[param]
                if not state:  # as torch.optim.Adam initialises it (a float32 count, as its fused step keeps it)
                    state["step"] = torch.zeros((), dtype=torch.float32, device=param.device)
                    state["exp_avg"] = torch.zeros_like(param, memory_format=torch.preserve_format)
                    state["exp_avg_sq"] = torch.zeros_like(param, memory_format=torch.preserve_format)
                state["step"] += 1
                if len(rows) == 0:
                    continue
                step = float(state["step"])
                # index_select, not x[rows]: the same gather at a fraction of advanced indexing's cost on CPU
                exp_avg = state["exp_avg"].index_select(0, rows).lerp_(grad, 1.0 - beta1)
                exp_avg_sq = state["exp_avg_sq"].index_select(0, rows).mul_(beta2).addcmul_(grad, grad, value=1.0 - beta2)
                denom = (exp_avg_sq.sqrt() / math.sqrt(1.0 - beta2 ** step)).add_(group["eps"])
                value = param.index_select(0, rows).addcdiv_(exp_avg, denom, value=-group["lr"] / (1.0 - beta1 ** step))
                state["exp_avg"].index_copy_(0, rows, exp_avg)
                state["exp_avg_sq"].index_copy_(0, rows, exp_avg_sq)
                param.index_copy_(0, rows, value)
