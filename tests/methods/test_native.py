"""The C kernels for grid training (methods/blocks/native.py, grid_kernels.c) against the PyTorch
reference they replace: the same touched rows and summed gradients for tables that share a lookup,
the same Adam update on those rows, the same DF train steps; and the fallback when they are off."""
from __future__ import annotations

import os
import shutil

import pytest

torch = pytest.importorskip("torch")

from methods import df_core  # noqa: E402
from methods.blocks import encodings, native, training  # noqa: E402

# A machine without a C compiler runs the PyTorch path only (and every other test on it); with one, the
# kernels must build (test_the_kernels_build_here) and agree with the reference.
pytestmark = pytest.mark.skipif(not (os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc")),
                                reason="no C compiler: the kernels cannot be built here")


def test_the_kernels_build_here():
    assert native.library() is not None, native.status()


@pytest.fixture
def torch_path(monkeypatch):
    """Everything below runs the PyTorch reference instead of the kernels."""
    monkeypatch.setattr(native, "usable", lambda *tensors: False)


def _grids(seed, n=2, levels=3):
    torch.manual_seed(seed)
    grids = [encodings.DenseGrid(levels=levels, row_sparse_grad=True) for _ in range(n)]
    return grids


def _backward(grids, xs, gouts):
    for x, gout in zip(xs, gouts):
        index, weight = grids[0].lookup(x)
        outs = encodings.interpolate_tables(grids, index, weight)
        sum((o * g).sum() for o, g in zip(outs, gout)).backward()


def test_row_gradients_of_tables_sharing_a_lookup_equal_the_reference(monkeypatch):
    """Two tables, two accumulated backward passes (the second merges), a table whose gradient on one
    level is exactly zero (those rows are left out as the reference leaves them out); the scratch
    table is zero again afterwards."""
    torch.manual_seed(2)
    xs = [torch.rand(300, 3) for _ in range(2)]
    gouts = [[torch.randn(300, 4 * 3) for _ in range(2)] for _ in range(2)]
    gouts[0][1][:, :4] = 0.0                        # table 1, level 0: no gradient from the first batch
    fast = _grids(3)
    _backward(fast, xs[:1], gouts[:1])
    first = [training.row_gradient(g.table) for g in fast]
    _backward(fast, xs[1:], gouts[1:])
    ref = _grids(3)
    with monkeypatch.context() as m:
        m.setattr(native, "usable", lambda *tensors: False)
        _backward(ref, xs[:1], gouts[:1])
        ref_first = [training.row_gradient(g.table) for g in ref]
        _backward(ref, xs[1:], gouts[1:])
    for (r_fast, v_fast), (r_ref, v_ref) in zip(first, ref_first):
        assert torch.equal(r_fast, r_ref) and torch.allclose(v_fast, v_ref, rtol=1e-5, atol=1e-7)
    assert first[1][0].numel() < first[0][0].numel()                    # the zero level's rows dropped
    for g_fast, g_ref in zip(fast, ref):
        (r_fast, v_fast), (r_ref, v_ref) = training.row_gradient(g_fast.table), training.row_gradient(g_ref.table)
        assert g_fast.table.grad is None
        # merged sums: (first) + (second batch's sum) against a running sum over both: float32 rounding
        assert torch.equal(r_fast, r_ref) and torch.allclose(v_fast, v_ref, rtol=1e-5, atol=2e-6)
        assert bool((r_fast[1:] > r_fast[:-1]).all())                  # each row once, ascending
    scratch, mark = fast[0].table._row_scratch
    assert scratch.shape == (fast[0].n_entries, 8) and not scratch.any() and not mark.any()


def test_row_gradient_equals_the_float64_dense_gradient():
    grid, = _grids(4, n=1)
    dense = encodings.DenseGrid(levels=3).double()
    dense.table.data.copy_(grid.table.data)
    x, gout = torch.rand(200, 3), torch.randn(200, 12)      # 4,800 corners: the row-sparse regime
    (grid(x) * gout).sum().backward()
    (dense(x.double()) * gout.double()).sum().backward()
    rows, values = training.row_gradient(grid.table)
    expected = dense.table.grad.ne(0).any(1).nonzero().squeeze(1)
    assert torch.equal(rows, expected)
    assert torch.allclose(values.double(), dense.table.grad[expected], rtol=1e-4, atol=1e-6)


def test_past_the_dense_threshold_the_kernel_still_gives_rows_and_the_same_step(monkeypatch):
    """With the kernels a grid hands back rows at any batch size (the PyTorch path switches to a dense
    gradient past ROW_SPARSE_UP_TO x the rows); one masked Adam step from either gives the same table."""
    torch.manual_seed(12)
    fast, = _grids(13, n=1, levels=2)
    dense = encodings.DenseGrid(levels=2)
    dense.table.data.copy_(fast.table.data)
    x = torch.rand(int(3 * fast.n_entries / 16), 3)                      # 3x the rows in corners
    gout = torch.randn(x.shape[0], 8)
    (fast(x) * gout).sum().backward()
    assert training.row_gradient(fast.table) is not None and fast.table.grad is None
    with monkeypatch.context() as m:
        m.setattr(native, "usable", lambda *tensors: False)
        (dense(x) * gout).sum().backward()
        assert dense.table.grad is not None
        opt_dense = training.MaskedAdam([{"params": [dense.table], "masked": True}], lr=3e-2)
        opt_dense.step()
    opt_fast = training.MaskedAdam([{"params": [fast.table], "masked": True}], lr=3e-2)
    opt_fast.step()
    assert torch.equal(opt_fast.state[fast.table]["step"], opt_dense.state[dense.table]["step"])
    assert torch.allclose(fast.table, dense.table, rtol=1e-5, atol=1e-7)


@pytest.mark.parametrize("l2", [0.0, 1e-2])
def test_adam_on_rows_equals_the_reference(l2, monkeypatch):
    """Three steps on changing rows: values, moments and per-row step counts as the PyTorch rows update
    (float32 rounding), rows never touched bit-identical to their start."""
    torch.manual_seed(5)
    start = torch.randn(1000, 4)
    sides = []
    for use_native in (True, False):
        p = torch.nn.Parameter(start.clone())
        opt = training.MaskedAdam([{"params": [p], "masked": True, "l2": l2}], lr=3e-2)
        gen = torch.Generator().manual_seed(6)
        with monkeypatch.context() as m:
            if not use_native:
                m.setattr(native, "usable", lambda *tensors: False)
            for _ in range(3):
                rows = torch.randperm(1000, generator=gen)[:200].sort().values
                p._row_grad = (rows, torch.randn(200, 4, generator=gen))
                assert opt.step() is True
        sides.append((p.detach(), opt.state[p]))
    (p_fast, s_fast), (p_ref, s_ref) = sides
    assert torch.equal(s_fast["step"], s_ref["step"]) and int(s_fast["step"].max()) >= 2
    for key in ("exp_avg", "exp_avg_sq"):
        assert torch.allclose(s_fast[key], s_ref[key], rtol=1e-5, atol=1e-8)
    assert torch.allclose(p_fast, p_ref, rtol=1e-5, atol=1e-7)
    untouched = s_fast["step"] == 0
    assert bool(untouched.any()) and torch.equal(p_fast[untouched], start[untouched])


def test_df_train_steps_with_the_kernels_follow_the_reference(monkeypatch):
    """Five DF steps from the same start on the same batches, kernels on and off: the same loss
    trajectory, the same pdf from the rendering (EMA) network, and weights that agree as tensors.

    Weights are not compared element by element: Adam moves every element by about lr per step whatever
    the size of its gradient, so a grid entry near 1e-5 whose gradient is at rounding level gets a step
    whose sign is decided by summation order (kernels or PyTorch, AVX2 or AVX-512 code paths). On an
    AMD EPYC (AVX2) such elements differed by 5e-5 after five steps while every tensor agreed to 6e-6 of
    its norm and the pdfs to 6e-7. The bounds (1e-4) hold 15-100x above those values and far below what
    a wrong step gives: a learning rate 1 % too large, or Adam's beta2 0.999 for 0.99, moved some tensor
    by more than 0.1 of its norm in the same five steps."""
    def batch(gen, b=512):
        pos = torch.rand(b, 3, generator=gen)
        wi = torch.nn.functional.normalize(torch.randn(b, 3, generator=gen), dim=1)
        u, v = torch.rand(b, generator=gen), torch.rand(b, generator=gen)
        return dict(pos=pos, wi=wi, aux=torch.rand(b, 3, generator=gen), u=u, v=v, u_cond=u,
                    F=torch.rand(b, generator=gen), p=torch.full((b,), 0.25))
    probe = torch.Generator().manual_seed(9)
    n = 4096
    pos, aux = torch.rand(n, 3, generator=probe), torch.rand(n, 3, generator=probe)
    wi, wo = (torch.nn.functional.normalize(torch.randn(n, 3, generator=probe), dim=1) for _ in range(2))
    runs = []
    for use_native in (True, False):
        torch.manual_seed(7)
        tr = df_core.DFTrainer("linear", grid_levels=4)
        gen = torch.Generator().manual_seed(8)
        with monkeypatch.context() as m:
            if not use_native:
                m.setattr(native, "usable", lambda *tensors: False)
            losses = [tr.step(batch(gen))["loss"] for _ in range(5)]
        with torch.no_grad():
            pdf = df_core.guide_pdf(tr.guide, pos, wi, aux, wo, "linear")
        runs.append((losses, pdf, [p.detach().clone() for p in tr.net.parameters()],
                     [p.detach().clone() for p in tr.guide.parameters()]))
    (l_fast, pdf_fast, w_fast, e_fast), (l_ref, pdf_ref, w_ref, e_ref) = runs
    assert l_fast == pytest.approx(l_ref, rel=1e-4)
    assert float(((pdf_fast - pdf_ref).abs() / pdf_ref).max()) < 1e-4
    for a, b in zip(w_fast + e_fast, w_ref + e_ref):
        assert float((a - b).norm() / b.norm()) < 1e-4


def test_rows_outside_the_table_raise_and_change_nothing():
    """The kernels check every row before writing: an index past the table raises, the scratch stays
    zero, an Adam step on a bad row leaves the table and its state as they were."""
    n_rows = 64
    scratch, mark = torch.zeros(n_rows, 4), torch.zeros(n_rows, dtype=torch.uint8)
    index = torch.tensor([3, 5, 64, 7], dtype=torch.int32)
    with pytest.raises(IndexError, match="row 64"):
        native.row_gradients(index, torch.ones(4), torch.ones(1, 4), 4, n_rows, scratch, mark)
    assert not scratch.any() and not mark.any()
    p, m, v = torch.randn(n_rows, 4), torch.zeros(n_rows, 4), torch.zeros(n_rows, 4)
    steps, before = torch.zeros(n_rows, dtype=torch.int32), p.clone()
    with pytest.raises(IndexError, match="row 70"):
        native.adam_rows(p, m, v, steps, torch.tensor([1, 70]), torch.ones(2, 4), torch.ones(8), 0.9, 0.99, 1e-15, 0.0)
    assert torch.equal(p, before) and not steps.any() and not m.any()


def test_kernels_off_fall_back_to_the_reference(torch_path):
    grid, = _grids(9, n=1)
    (grid(torch.rand(50, 3)) ** 2).sum().backward()
    rows, values = training.row_gradient(grid.table)
    assert rows.numel() > 0 and getattr(grid.table, "_row_scratch", None) is None


def test_status_names_why_the_kernels_are_off(monkeypatch):
    monkeypatch.setattr(native, "_LIB", None)
    monkeypatch.setenv("PATHGUIDE_NATIVE", "0")
    assert native.library() is None and native.status() == "off (disabled by PATHGUIDE_NATIVE=0)"
    monkeypatch.setattr(native, "_LIB", None)
    monkeypatch.delenv("PATHGUIDE_NATIVE")
    assert native.library() is not None and native.status() == "on"


@pytest.mark.parametrize("threads", [1, 2, 3])
def test_gather_rows_copies_the_indexed_rows(threads):
    """The roofline's C gather reference: out[i] = table[index[i]], whatever the slicing into threads."""
    gen = torch.Generator().manual_seed(4)
    table = torch.randn(1000, 8, generator=gen)
    index = torch.randint(0, 1000, (4099,), generator=gen)
    out = torch.empty(4099, 8)
    native.gather_rows(table, index, out, threads)
    assert torch.equal(out, torch.index_select(table, 0, index))
