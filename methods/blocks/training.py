"""Training machinery shared by neural guides and caches: Adam with tiny-cuda-nn's semantics and
sparse (masked) grid rows (:class:`MaskedAdam`), the zero-started bias-corrected EMA whose copy does
all inference (:class:`EMA`), and the guarded train step (:class:`Trainer`: a non-finite loss or
gradient skips the step and is counted, so one bad batch cannot poison a network).
"""
from __future__ import annotations

import copy
import math

import torch
import torch.nn as nn


# ---- row-sparse gradients of grid tables -------------------------------------------------------------
# A dense grid's gradient touches at most batch x levels x 8 of its ~1 M rows. Written densely it costs
# a 16 MB zero fill and scatter per table, a scan to find the touched rows and a dense (masked) Adam
# update; a grid built with ``row_sparse_grad=True`` instead leaves ``p.grad`` None and gives the table
# its touched rows and their summed gradients (:func:`row_gradients_to_tables`), which :class:`MaskedAdam`
# and its finiteness check read (:func:`row_gradient`); :func:`zero_grad` clears both kinds. On float32
# CPU tables the C kernels of :mod:`methods.blocks.native` do the reduction and the row update;
# :func:`add_row_gradient` and :meth:`MaskedAdam._rows_update` are the PyTorch reference.
def scatter_add_rows(n_rows: int, index: torch.Tensor, src: torch.Tensor) -> torch.Tensor:
    """zeros(n_rows, F).index_add_(0, index, src), through the fast 1-D kernel on a complex64 view
    (pairs of float32 add exactly like float32)."""
    f = src.shape[1]
    if src.dtype == torch.float32 and f % 2 == 0:
        half = f // 2
        out = torch.zeros(n_rows * half, dtype=torch.complex64, device=src.device)
        idx = (index.to(torch.int32)[:, None] * half
               + torch.arange(half, dtype=torch.int32, device=src.device)).view(-1)
        out.index_add_(0, idx, src.contiguous().view(torch.complex64).view(-1))
        return out.view(torch.float32).view(n_rows, f)
    return torch.zeros(n_rows, f, dtype=src.dtype, device=src.device).index_add_(0, index, src)


def add_row_gradient(p: torch.Tensor, index: torch.Tensor, src: torch.Tensor) -> None:
    """Add rows ``index`` (flat, K) with values ``src`` (K, F) to ``p``'s row gradient, kept as (unique
    rows ascending, their sums); rows whose sum is exactly zero are left out, as the dense masked update
    would skip them."""
    index, src = index.reshape(-1), src.reshape(index.numel(), -1)
    held = row_gradient(p)
    if held is not None:                      # a second backward before the step: merge
        index, src = torch.cat([held[0].to(index.dtype), index]), torch.cat([held[1], src])
    n_rows = p.shape[0]
    # unique rows without a sort: mark them, then number the marked rows in order
    mark = torch.zeros(n_rows, dtype=torch.bool, device=p.device)
    mark[index] = True
    rows = mark.nonzero().squeeze(1)
    slot = torch.empty(n_rows, dtype=torch.int32, device=p.device)
    slot[rows] = torch.arange(rows.numel(), dtype=torch.int32, device=p.device)
    p._row_grad = _without_zero_rows(rows, scatter_add_rows(rows.numel(), slot[index], src))


def _without_zero_rows(rows, values):
    """Rows whose summed gradient is exactly zero left out, as the dense masked update skips them."""
    nonzero = values.ne(0).any(dim=1)
    if not bool(nonzero.all()):
        rows, values = rows[nonzero], values[nonzero]
    return rows, values.contiguous()


def _give_row_gradient(p: torch.Tensor, rows: torch.Tensor, values: torch.Tensor) -> None:
    """Set (or merge into) ``p``'s row gradient from already reduced, ascending ``rows``."""
    if row_gradient(p) is not None:
        add_row_gradient(p, rows, values)
    else:
        p._row_grad = _without_zero_rows(rows, values)


def native_row_gradients(tables, index: torch.Tensor, grad_outs) -> bool:
    """Whether :func:`row_gradients_to_tables` runs the C kernel for these tensors (float32 tables and
    gradients, int32 rows, all on the CPU, the library built)."""
    from methods.blocks import native
    return (index.dtype == torch.int32 and native.usable(index, *tables)
            and all(t.dtype == torch.float32 and g.dtype == torch.float32 for t, g in zip(tables, grad_outs)))


def row_gradients_to_tables(tables, index: torch.Tensor, weight: torch.Tensor, grad_outs, native_ok=None) -> None:
    """The backward of tables sharing one grid lookup (``index``, ``weight`` (B, L, corners), one
    ``grad_outs[t]`` (B, L, F_t) per table): each table gets its touched rows and their sums
    sum_c weight * grad_out. Float32 CPU tables: one pass of the C kernel for all of them (it keeps a
    zeroed (rows, sum F_t) scratch table on the first one); otherwise :func:`add_row_gradient` per table.
    ``native_ok``: :func:`native_row_gradients` if the caller already asked it."""
    if native_row_gradients(tables, index, grad_outs) if native_ok is None else native_ok:
        from methods.blocks import native
        b, levels, corners = index.shape
        cols = sum(g.shape[-1] for g in grad_outs)
        n_rows = tables[0].shape[0]
        scratch = getattr(tables[0], "_row_scratch", None)
        if scratch is None or scratch[0].shape != (n_rows, cols):
            scratch = (torch.zeros(n_rows, cols), torch.zeros(n_rows, dtype=torch.uint8))
            tables[0]._row_scratch = scratch
        grad = torch.cat([g.reshape(b * levels, -1) for g in grad_outs], dim=1)
        rows, values = native.row_gradients(index.reshape(-1), weight.reshape(-1), grad, corners, n_rows, *scratch)
        start = 0
        for t, g in zip(tables, grad_outs):
            f = g.shape[-1]
            _give_row_gradient(t, rows, values[:, start:start + f])
            start += f
        return
    for t, g in zip(tables, grad_outs):
        src = weight[..., None] * g[:, :, None, :]
        add_row_gradient(t, index.reshape(-1), src.reshape(-1, src.shape[-1]))


def row_gradient(p: torch.Tensor):
    """(rows (n,) int64 ascending, values (n, F)) of ``p``'s row gradient, or None."""
    return getattr(p, "_row_grad", None)


def clear_row_gradient(p: torch.Tensor) -> None:
    p._row_grad = None


def zero_grad(params) -> None:
    """``p.grad = None`` and no row gradient, for every parameter."""
    for p in params:
        p.grad = None
        clear_row_gradient(p)


class MaskedAdam(torch.optim.Optimizer):
    """Adam with tiny-cuda-nn semantics.

    * L2 (group key ``l2``) is added to the gradient (not decoupled); give it to MLP matrices only.
    * Each parameter has its own step count; lr_t = lr sqrt(1 - β2^t) / (1 - β1^t);
      update w -= lr_t m / (sqrt(v) + eps).
    * Group key ``masked=True`` (grid tables, 2-D): rows whose gradient is exactly zero in a step are
      skipped: no moment update, no step increment (per-row step counters), no value change.
    * :meth:`step` returns False, changes nothing and increments ``skipped_nonfinite`` if any gradient is
      non-finite."""

    #: masked groups take the sparse path (gather, update and scatter the touched rows) when fewer
    #: than this share of rows is touched, else the dense masked update
    SPARSE_BELOW = 0.25

    def __init__(self, params, lr: float = 3e-2, betas: tuple[float, float] = (0.9, 0.99), eps: float = 1e-15,
                 l2: float = 0.0, masked: bool = False):
        super().__init__(params, dict(lr=lr, betas=betas, eps=eps, l2=l2, masked=masked))
        self.skipped_nonfinite = 0

    def _grads(self) -> list[torch.Tensor]:
        dense = [p.grad for g in self.param_groups for p in g["params"] if p.grad is not None]
        rows = [row_gradient(p) for g in self.param_groups for p in g["params"]]
        return dense + [r[1] for r in rows if r is not None]

    def grads_finite(self) -> bool:
        """All gradients finite. One float64 sum per tensor: NaN and Inf propagate, and a float64 sum of
        float32 values cannot overflow, so this is exact (and cheaper than isfinite on 4 M entries)."""
        grads = self._grads()
        if not grads:
            return True
        return bool(torch.isfinite(torch.stack([g.sum(dtype=torch.float64) for g in grads])).all())

    @torch.no_grad()
    def step(self, closure=None, check_finite: bool = True) -> bool:  # noqa: D401
        if check_finite and not self.grads_finite():
            self.skipped_nonfinite += 1
            return False
        for group in self.param_groups:
            lr, (b1, b2), eps, l2 = group["lr"], group["betas"], group["eps"], group["l2"]
            for p in group["params"]:
                sparse = row_gradient(p)
                if sparse is not None and (p.grad is not None or not group["masked"]):
                    # both kinds on one tensor, or rows on an unmasked one: fold into a dense gradient
                    dense = torch.zeros_like(p) if p.grad is None else p.grad
                    p.grad = dense.index_add_(0, sparse[0], sparse[1].view((-1,) + p.shape[1:]))
                    clear_row_gradient(p)
                    sparse = None
                if p.grad is None and sparse is None:
                    continue
                g = p.grad
                if l2 and g is not None:
                    g = g.add(p, alpha=l2)
                state = self.state[p]
                if not state:
                    state["exp_avg"] = torch.zeros_like(p)
                    state["exp_avg_sq"] = torch.zeros_like(p)
                    state["step"] = (torch.zeros(p.shape[0], dtype=torch.int32, device=p.device)
                                     if group["masked"] else 0)
                m, v = state["exp_avg"], state["exp_avg_sq"]
                if group["masked"]:
                    state["calls"] = state.get("calls", 0) + 1
                    if sparse is not None:
                        rows, g_r = sparse
                        self._rows_update(p, rows, g_r.view((-1,) + p.shape[1:]), m, v, state, lr, b1, b2, eps, l2)
                    else:
                        self._masked_update(p, g, m, v, state, lr, b1, b2, eps)
                else:
                    state["step"] += 1
                    t = state["step"]
                    m.lerp_(g, 1.0 - b1)
                    v.mul_(b2).addcmul_(g, g, value=1.0 - b2)
                    lr_t = lr * math.sqrt(1.0 - b2 ** t) / (1.0 - b1 ** t)
                    p.addcdiv_(m, v.sqrt().add_(eps), value=-lr_t)
        return True

    def _rows_update(self, p, rows, g_r, m, v, state, lr, b1, b2, eps, l2=0.0):
        """Adam on the given rows only (gather, update, scatter back; one C loop for float32 CPU
        tables); every other row keeps its value, moments and step count. ``l2`` x the row's value is
        added to its gradient."""
        from methods.blocks import native
        steps = state["step"]
        table = self._lr_table(state, lr, b1, b2, p.dtype, p.device)
        if p.dtype == torch.float32 and p.dim() == 2 and p.is_contiguous() and native.usable(p):
            native.adam_rows(p.data, m, v, steps, rows, g_r, table, b1, b2, eps, l2)
            return
        if l2:
            g_r = g_r + l2 * p.detach().index_select(0, rows)
        t = steps.index_select(0, rows) + 1
        steps.index_copy_(0, rows, t)
        m_r = m.index_select(0, rows).lerp_(g_r, 1.0 - b1)
        v_r = v.index_select(0, rows).mul_(b2).addcmul_(g_r, g_r, value=1.0 - b2)
        m.index_copy_(0, rows, m_r)
        v.index_copy_(0, rows, v_r)
        lr_t = table.index_select(0, t.long()).view((-1,) + (1,) * (p.dim() - 1))
        p.index_copy_(0, rows, p.index_select(0, rows).addcdiv_(m_r * lr_t, v_r.sqrt().add_(eps), value=-1.0))

    @staticmethod
    def _lr_table(state, lr, b1, b2, dtype, device) -> torch.Tensor:
        """lr_t = lr sqrt(1 - b2^t) / (1 - b1^t) for t = 0..calls (entry 0 = 0), computed in float64.
        A row's step count never exceeds the number of calls, so a row's lr_t is one gather."""
        table = state.get("lr_table")
        key = (lr, b1, b2)
        if table is None or table.numel() <= state["calls"] or state.get("lr_key") != key:
            t = torch.arange(max(2 * state["calls"], 16) + 1, dtype=torch.float64)
            table = lr * torch.sqrt(1.0 - b2 ** t) / (1.0 - b1 ** t)
            table[0] = 0.0
            state["lr_table"], state["lr_key"] = table.to(dtype=dtype, device=device), key
        return state["lr_table"]

    def _masked_update(self, p, g, m, v, state, lr, b1, b2, eps):
        steps = state["step"]
        touched = g.reshape(g.shape[0], -1).ne(0).any(dim=1)
        n_touched = int(touched.sum())
        if n_touched == 0:
            return
        table = self._lr_table(state, lr, b1, b2, p.dtype, p.device)
        shape = (-1,) + (1,) * (p.dim() - 1)
        if n_touched < self.SPARSE_BELOW * p.shape[0]:   # sparse: gather, update, scatter the touched rows only
            rows = touched.nonzero().squeeze(1)
            self._rows_update(p, rows, g.index_select(0, rows), m, v, state, lr, b1, b2, eps)
            return
        # dense masked update: untouched rows get moment weight 0 and lr 0, so they stay bit-identical
        steps.add_(touched.to(steps.dtype))
        mask = touched.to(p.dtype).view(shape)
        m.lerp_(g, mask * (1.0 - b1))
        v.lerp_(g * g, mask * (1.0 - b2))
        lr_t = table.index_select(0, (steps * touched).long()).view(shape)          # 0 where untouched
        denom = v.sqrt().add_(eps)
        if eps <= 0:
            denom.clamp_(min=torch.finfo(p.dtype).tiny)    # untouched rows with v = 0: 0 / tiny = 0
        p.addcdiv_(m * lr_t, denom, value=-1.0)


class EMA:
    """Zero-started, bias-corrected exponential moving average of a module's parameters:
    e_t = (γ (1 - γ^(t-1)) e_{t-1} + (1 - γ) w_t) / (1 - γ^t), so e_1 = w_1. ``module`` is a full copy used
    for inference; before the first update all its parameters are zero (DF: uniform guide)."""

    def __init__(self, module: nn.Module, decay: float):
        self.decay = float(decay)
        self.steps = 0
        self.module = copy.deepcopy(module)
        self.module.requires_grad_(False)
        with torch.no_grad():
            for q in self.module.parameters():
                q.zero_()
        self._shadow = list(self.module.parameters())

    @torch.no_grad()
    def update(self, module: nn.Module) -> None:
        src = list(module.parameters())
        if len(src) != len(self._shadow):
            raise ValueError("EMA.update: module does not match the shadow copy")
        self.steps += 1
        g, t = self.decay, self.steps
        a = g * (1.0 - g ** (t - 1)) / (1.0 - g ** t)
        b = (1.0 - g) / (1.0 - g ** t)
        torch._foreach_mul_(self._shadow, a)
        torch._foreach_add_(self._shadow, [s.detach() for s in src], alpha=b)


class Trainer:
    """A network (raw weights, trained), its EMA (used for inference) and its optimizers.
    :meth:`guarded_step` is the one train step every neural method takes."""

    def __init__(self, net: nn.Module, ema_decay: float, optimizers: list):
        self.net = net
        self.ema = EMA(net, ema_decay)
        self.optimizers = optimizers
        self.steps = 0
        self.skipped_nonfinite = 0

    def guarded_step(self, loss_fn) -> dict:
        """Zero the gradients, evaluate ``loss_fn()``, back-propagate; if the loss or any gradient is
        not finite, count it and change nothing; else step every optimizer and update the EMA."""
        zero_grad(self.net.parameters())
        loss = loss_fn()
        finite = bool(torch.isfinite(loss))
        if finite:
            loss.backward()
            finite = all(o.grads_finite() for o in self.optimizers)
        if not finite:
            self.skipped_nonfinite += 1
            for o in self.optimizers:
                o.skipped_nonfinite += 1
            return dict(loss=float(loss.detach()), skipped=True)
        for o in self.optimizers:
            o.step(check_finite=False)
        self.ema.update(self.net)
        self.steps += 1
        return dict(loss=float(loss.detach()), skipped=False)
