"""PPG: Practical Path Guiding (Müller, Gross, Novák, EGSR 2017) and variance-aware PPG (Rath et al.
2020); registry names ``ppg`` and ``vapg`` (PPG with ``distribution: full``).

The SD-tree: a spatial binary tree over the scene's bounding cube (:class:`STree`) whose leaves own
directional quadtrees (D-trees), all held in one flat *forest* (:class:`DTreeForest`, shared NumPy
pools). Reset, build, refinement and splatting run on the host between passes, vectorised by tree
level (frontier expansion, no per-record Python loops); lookups, pdfs and sampling run in Dr.Jit over
the wavefront, so PPG guides from inside the tracer's megakernel. Iterations of 1, 2, 4, ... training
passes.

Options (:class:`PPGConfig`):

* ``distribution``: ``radiance`` (PPG: RGB mean of L_i, divided by the mixture pdf once);
  ``simple`` ((mean(f·cos·L)·m)²) and ``full`` ((mean(acc·p/I_px)·m)², the default of ``vapg``), with
  the MIS compensation m = p_g/p (1 before the first build and in guide holes), the sqrt(s·4^-d) leaf
  transform at build, and I_px from the training passes' images (:meth:`Guide.observe_pass`): three
  rounds of a separable clamp-to-edge box sum with VAR's half-width rule, + 1e-3, 0.5 before the first
  estimate. The pixel estimate uses the accumulated image of all training passes so far (the GPU
  port's choice; the VAR code uses the last iteration only) and is refreshed after every iteration.
* vapg ablations (defaults = the spec): ``estimate_floor`` (1e-3), ``estimate_filter`` (``box`` | ``none``),
  ``estimate_frames`` (``all`` | ``last``: the VAR code's last iteration), ``estimate_image`` (an EXR as
  I_px, an oracle), ``sqrt_build`` and ``mis_compensation`` (on); see "vapg" below for what they showed.
* ``spatial_filter``: ``stochastic`` (default; jitter within the record's leaf box), ``box`` (every
  overlapped leaf gets w·Vol(B∩L)/Vol(B); the part outside the cube is lost) or ``nearest``.
* ``directional_filter``: ``box`` (default; a square of the receiving building leaf's size, the part
  outside [0,1]² lost, no seam wrap) or ``nearest``.
* ``selection``: ``fixed`` α = ``bsdf_fraction`` (0.5; the paper preset sets 0.3) or ``learned``: one
  logit per S-tree leaf, Adam on the KL (or ``var``) loss, θ ∈ [-20, 20], α ∈ [2e-9,
  1 - 2e-9], state copied to both children on a split, α uploaded as an evaluated per-leaf array
  gathered by leaf (never a literal, which would recompile the kernels). For ``simple``/``full`` the
  loss sees the relative full integrand, as the VAR code.
* ``combination``: ``all`` (default, the harness's equal-weight accumulation, the DF
  protocol), ``discard`` (the last group of passes only: the frozen render passes, or the running
  iteration at a checkpoint during training), ``inversevar`` (the last <= 4 groups weighted by
  N_k/σ̂²_k, with σ̂² from per-pixel sample moments the tracer returns) and ``inversevar_code``
  (1/σ̂²_k, the PPG code's weights). Groups are PPG iterations (``image_group`` from :meth:`update`)
  and the render passes, which the runner sums separately (:meth:`Guide.combine_images`).
* NEE interaction: the tracer's ``record_target`` (``weighted`` / ``full`` / ``indirect``)
  decides what a record's L_i holds (PPG's ``always`` = ``indirect``, ``never`` = tracer ``nee: false``);
  ``nee_mode: kickstart`` is the PPG code's own mode (see the deviations below).

Safeguards: records with p <= 0 or non-finite/negative acc or f·cos are rejected and
counted; L_c = acc_c/β_c only where β_c·p > 1e-4 (anti-firefly); enormous finite values are kept and
splatted as they are (float64 sums); W counts records whose value is 0; no finite scene bounds, or
no training energy at all, leave BSDF sampling in force with a warning.

Deviations from the spec, and why:

* The schedule is the harness's (one for all methods): training ends where its training share ends,
  usually inside an iteration; see :class:`PPG`. VAPG therefore keeps PPG's schedule (no VAR time
  schedule, no disabled extension rule) and PPG's practical defaults (c = 4000, ρ = 0.01, filters),
  which is the DF protocol's "PPG preset with distribution = full".
* Learned α: at most ``selection_max_steps`` (256) Adam steps per leaf and pass; a leaf with more than
  2·256 records per pass takes proportionally larger mini-batches instead of one step per record pair
  (Python cost per pass is bounded by the number of rounds, not by the records). α changes between
  passes only. Delta-lobe and null records do not train α (the tracer never records delta vertices).
* ``discard``/``inversevar`` combine the harness's groups: with an spp budget the final group is the
  render share of the budget, not PPG's extended final iteration.
* NEE interaction, the PPG code's ``kickstart`` (``nee_mode: kickstart``): NEE is on for a pass
  while the training spp rendered before its iteration started is below ``kickstart_spp`` (128), off
  afterwards (a guide may switch the tracer's NEE per pass, :meth:`Guide.pass_nee`). The render passes
  count as one more iteration that starts at the total training spp: NEE is off in them once training
  rendered at least ``kickstart_spp`` spp, and stays on after a shorter training; while it is on,
  every record has weight 0.5 and each light sample adds a record (ω_l, L̂ = Le·w_l, p = p_l, weight
  0.5). Deviation: the light-sample records skip the β·p anti-firefly test (their throughput is not
  recorded) and never train the learned α. Radiance target only.

Left out: the 32-records-per-path cap (paths are at most ``max_scattering_events`` long, 6 by
default). The optional S-tree memory cap (off by default in the spec).

vapg (variance-aware path guiding: the SD-tree learns sqrt of the pixel-relative second moment).
**At the budgets of this machine vapg loses to PT, and that is the method, not a bug** (measured
Dec 2026 in the DF paper protocol: no NEE/RR, alpha = 0.3, 6 events, 256 spp, 4 spp per pass,
door, seeds 0-2; relMSE mean ± std):

* 192x108: PT 1.03 ± 0.05, PPG 0.98 ± 0.13, vapg 2.19 ± 0.67; at 1024 spp PT 0.27 ± 0.01,
  PPG 0.23 ± 0.02, vapg 0.52 ± 0.06. More spp barely helps; more pixels (more training paths at
  equal spp) does: PPG/PT and vapg/PT are 2.1 and 4.5 at 96x54, 0.94 and 2.1 at 192x108, 0.51
  and 1.11 at 384x216 (2 seeds), roughly halving per 4x pixels. The DF paper's 1280x720 has 44x
  our pixels, which puts its vapg 3.8x and PPG 9.7x better than PT within reach of this trend.
* Why: without NEE only about 40 records per D-tree carry light when the final trees are built,
  and squaring their pixel-relative contributions (beta_k·f·cos·L/I_px) leaves an energy-weighted
  effective sample size (Σv)²/Σv² of 1.1-1.7 records per D-tree at 4-32 training passes (PPG's
  radiance target: 17-323; ``simple``: about 20; the reference image as I_px: 1.8; a constant
  I_px: 2.0, so the squared path prefix makes the tail, not the noise of I_px). Each D-tree is a
  spike around one training path that 1 - alpha = 70 % of the samples follow, while paths that
  find the light elsewhere carry up to 1/alpha per bounce: 93 % of vapg's untrimmed error sits in
  the top 0.1 % of elements (PT: 13 %).
* Checked and correct: the record's pixel (lane // spp, row-major), the sqrt(s·4^-d) build and
  m = p_g/p, as the VAR code does them (tests/test_vapg_*.py).
* Ablations at 192x108 (the ``estimate_*``, ``sqrt_build`` and ``mis_compensation`` options),
  none of which beats PT: the reference image as I_px 2.18 ± 1.06, floor 0.1 1.65 ± 0.45,
  unfiltered I_px 1.93 ± 0.04, the last iteration's image 2.54 ± 0.10, no m 2.30 ± 0.02, no sqrt
  3.72 ± 0.80, render passes only 2.19 ± 0.68, alpha = 0.5 1.34 ± 0.28 (PPG 0.77 ± 0.16),
  learned alpha 1.41 ± 0.48, ``simple`` 1.08 ± 0.32. The fixed alpha = 0.3 of the protocol hurts
  vapg much more than PPG.

Conventions: the square is the cylindrical equal-area map of the full sphere,
``u = (z + 1) / 2``, ``v = phi / (2 pi)``, so ``pdf_omega = pdf_square / (4 pi)``. A D-tree node has four
slots; slot ``i`` covers ``u >= 1/2`` when ``i & 1`` and ``v >= 1/2`` when ``i & 2``. Slot energies are
float64. A child index of -1 marks a leaf slot.
"""
from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import numpy as np

INV_FOUR_PI = 1.0 / (4.0 * math.pi)
MAX_DEPTH = 20          # depth 1 = the root's slots
MAX_NODES = 65535       # per tree, the reference code's uint16 cap, kept for fidelity


# ---- direction <-> square -------------------------------------------------------------------
def dir_to_square_np(d: np.ndarray) -> np.ndarray:
    """(N, 3) unit directions -> (N, 2) points in [0, 1)^2; a non-finite direction maps to (0, 0)."""
    z = np.clip(d[:, 2], -1.0, 1.0)
    phi = np.arctan2(d[:, 1], d[:, 0])
    phi = np.where(phi < 0, phi + 2 * np.pi, phi)
    uv = np.stack([(z + 1) / 2, phi / (2 * np.pi)], axis=1)
    bad = ~np.all(np.isfinite(d), axis=1)
    uv[bad] = 0.0
    return np.clip(uv, 0.0, np.nextafter(1.0, 0.0))


def square_to_dir_np(uv: np.ndarray) -> np.ndarray:
    z = 2 * uv[:, 0] - 1
    r = np.sqrt(np.maximum(0.0, 1 - z * z))
    phi = 2 * np.pi * uv[:, 1]
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def dir_to_square(mi, dr, d):
    """Dr.Jit version of :func:`dir_to_square_np` (mi.Vector3f -> mi.Point2f)."""
    z = dr.clip(d.z, -1.0, 1.0)
    phi = dr.atan2(d.y, d.x)
    phi = dr.select(phi < 0, phi + 2 * dr.pi, phi)
    ok = dr.isfinite(d.x) & dr.isfinite(d.y) & dr.isfinite(d.z)
    one_minus = float(np.nextafter(np.float32(1), np.float32(0)))
    u = dr.select(ok, dr.clip((z + 1) * 0.5, 0.0, one_minus), 0.0)
    v = dr.select(ok, dr.clip(phi * (0.5 / dr.pi), 0.0, one_minus), 0.0)
    return mi.Point2f(u, v)


def square_to_dir(mi, dr, uv):
    z = 2 * uv.x - 1
    r = dr.safe_sqrt(1 - z * z)
    phi = 2 * dr.pi * uv.y
    return mi.Vector3f(r * dr.cos(phi), r * dr.sin(phi), z)


# ---- the forest ------------------------------------------------------------------------------------------
@dataclass
class DTreeForest:
    """Many D-trees in shared pools. Tree ``t`` has its root at ``root[t]``; node ``n`` has slot energies
    ``sums[n]`` (float64, 4) and children ``child[n]`` (int32, 4, -1 = leaf slot). ``total[t]`` (S) and
    ``weight[t]`` (W, the summed record weight) are valid after :meth:`build`."""
    sums: np.ndarray
    child: np.ndarray
    tree_of: np.ndarray     # owning tree per node
    depth: np.ndarray       # depth of a node's slots (root: 1)
    root: np.ndarray
    total: np.ndarray
    weight: np.ndarray

    @staticmethod
    def single_node(n_trees: int) -> "DTreeForest":
        """``n_trees`` trees of one node each (four empty cells)."""
        return DTreeForest(sums=np.zeros((n_trees, 4)), child=np.full((n_trees, 4), -1, np.int32),
                           tree_of=np.arange(n_trees, dtype=np.int32), depth=np.ones(n_trees, np.int32),
                           root=np.arange(n_trees, dtype=np.int32), total=np.zeros(n_trees),
                           weight=np.zeros(n_trees))

    @property
    def n_trees(self) -> int:
        return len(self.root)

    def nodes_per_tree(self) -> np.ndarray:
        return np.bincount(self.tree_of, minlength=self.n_trees)

    # ---- build ----------------------------------------------------------------------------
    def build(self, sqrt_leaves: bool = False) -> None:
        """Bottom-up sums, level by level (children are always deeper than their parents), then S.

        ``sqrt_leaves`` (vapg): every leaf slot s first becomes sqrt(s·4^-d), the integral
        of sqrt(density) over the cell, so the pdf follows the square root of the learned second moment."""
        if sqrt_leaves:
            leaf = self.child < 0
            area = np.repeat((0.25 ** self.depth.astype(np.float64))[:, None], 4, axis=1)
            self.sums[leaf] = np.sqrt(np.maximum(self.sums[leaf], 0.0) * area[leaf])
        parent_node, parent_slot = self._parents()
        for d in range(int(self.depth.max()), 1, -1):
            nodes = np.nonzero(self.depth == d)[0]
            self.sums[parent_node[nodes], parent_slot[nodes]] = self.sums[nodes].sum(axis=1)
        self.total = self.sums[self.root].sum(axis=1)

    def _parents(self):
        n = len(self.sums)
        parent_node = np.full(n, -1, np.int64)
        parent_slot = np.full(n, -1, np.int64)
        nodes, slots = np.nonzero(self.child >= 0)
        parent_node[self.child[nodes, slots]] = nodes
        parent_slot[self.child[nodes, slots]] = slots
        return parent_node, parent_slot

    # ---- reset ----------------------------------------------------------------------------
    def reset(self, rho: float, max_depth: int = MAX_DEPTH) -> "DTreeForest":
        """A new (empty) building forest whose topology is this forest refined/pruned by the energy test.

        A slot splits when its share of its tree's energy exceeds ``rho`` (uniform shares 4^-d for an
        empty tree). A split slot mirrors this forest's subtree where one exists; a former leaf is
        refined with its energy quartered per level. Breadth-first over all trees at once.
        """
        n_trees = self.n_trees
        total = self.total
        # frontier: one entry per new node to fill: (tree, depth, energies of its 4 slots, source node or -1)
        f_tree = np.arange(n_trees, dtype=np.int64)
        f_depth = np.ones(n_trees, np.int64)
        f_energy = self.sums[self.root].copy()
        f_src = self.root.astype(np.int64)
        nodes_tree, nodes_depth, children = [f_tree], [f_depth], []
        counts = np.ones(n_trees, np.int64)
        next_id = n_trees
        f_ids = np.arange(n_trees, dtype=np.int64)
        while len(f_ids):
            share = np.where(total[f_tree, None] > 0, f_energy / np.where(total[f_tree, None] > 0, total[f_tree, None], 1),
                             0.25 ** f_depth[:, None])
            split = (f_depth[:, None] < max_depth) & (share > rho)
            # the node cap: stop creating nodes in trees that would exceed it
            want = np.bincount(f_tree, weights=split.sum(axis=1), minlength=n_trees)
            over = counts + want > MAX_NODES
            split &= ~over[f_tree, None]
            k_idx, slot = np.nonzero(split)
            n_new = len(k_idx)
            new_ids = next_id + np.arange(n_new)
            next_id += n_new
            child_of = np.full((len(f_ids), 4), -1, np.int64)
            child_of[k_idx, slot] = new_ids
            children.append(child_of)
            counts += np.bincount(f_tree[k_idx], minlength=n_trees)
            # energies of the new nodes: mirror the source subtree or quarter the slot's energy
            src = f_src[k_idx]
            src_child = np.where(src >= 0, self.child[np.maximum(src, 0), slot], -1)
            mirrored = src_child >= 0
            energy = np.repeat((f_energy[k_idx, slot] / 4)[:, None], 4, axis=1)
            energy[mirrored] = self.sums[src_child[mirrored]]
            f_tree, f_depth, f_energy, f_src, f_ids = f_tree[k_idx], f_depth[k_idx] + 1, energy, src_child, new_ids
            nodes_tree.append(f_tree)
            nodes_depth.append(f_depth)
        tree_of = np.concatenate(nodes_tree).astype(np.int32)
        depth = np.concatenate(nodes_depth).astype(np.int32)
        child = np.concatenate(children).astype(np.int32) if children else np.full((n_trees, 4), -1, np.int32)
        return DTreeForest(sums=np.zeros((len(tree_of), 4)), child=child, tree_of=tree_of, depth=depth,
                           root=np.arange(n_trees, dtype=np.int32), total=np.zeros(n_trees), weight=np.zeros(n_trees))

    # ---- point location and splatting (host) ---------------------------------------------------------------
    def locate(self, tree: np.ndarray, uv: np.ndarray):
        """Leaf (node, slot, depth) of points ``uv`` (N, 2) in trees ``tree`` (N,)."""
        node = self.root[tree].astype(np.int64)
        u, v = uv[:, 0].astype(np.float64).copy(), uv[:, 1].astype(np.float64).copy()
        depth = np.ones(len(tree), np.int64)
        slot = np.zeros(len(tree), np.int64)
        active = np.ones(len(tree), bool)
        for _ in range(MAX_DEPTH):
            bu, bv = u >= 0.5, v >= 0.5
            s = bu.astype(np.int64) + 2 * bv.astype(np.int64)
            slot = np.where(active, s, slot)
            u = np.where(active, 2 * u - bu, u)
            v = np.where(active, 2 * v - bv, v)
            nxt = self.child[node, slot]
            go = active & (nxt >= 0)
            node = np.where(go, nxt, node)
            depth = np.where(go, depth + 1, depth)
            active = go
            if not active.any():
                break
        return node, slot, depth

    def splat(self, tree: np.ndarray, uv: np.ndarray, value: np.ndarray, weight: np.ndarray,
              directional: str = "nearest") -> dict:
        """Add value·weight to the trees ``tree`` at ``uv`` through the directional filter
        (``nearest`` leaf cell or ``box``); W += weight. Non-finite or non-positive weights are dropped;
        a record with value <= 0 still counts toward W. Returns counts."""
        ok_w = np.isfinite(weight) & (weight > 0)
        self.weight += np.bincount(tree[ok_w], weights=weight[ok_w], minlength=self.n_trees)
        ok_e = ok_w & np.isfinite(value) & (value > 0)
        energy = value[ok_e] * weight[ok_e]
        if directional == "box":
            cells, energy = self._box_cells(tree[ok_e], uv[ok_e], energy)
        else:
            node, slot, _ = self.locate(tree[ok_e], uv[ok_e])
            cells = node * 4 + slot
        # bincount sums in float64 and is much faster than np.add.at
        self.sums += np.bincount(cells, weights=energy, minlength=self.sums.size).reshape(-1, 4)
        return {"splatted": int(ok_e.sum()), "weight_only": int((ok_w & ~ok_e).sum()), "rejected": int((~ok_w).sum())}

    def splat_nearest(self, tree, uv, value, weight) -> dict:
        return self.splat(tree, uv, value, weight, "nearest")

    def _box_cells(self, tree: np.ndarray, uv: np.ndarray, energy: np.ndarray):
        """The directional box filter: a square of the side h = 2^-d of the building-tree
        leaf that holds ``uv``, centred on it, spread over every leaf cell it overlaps by area. The part
        outside [0,1]^2 is lost (no wrap at the seam, no pole handling), as in the reference code.

        Frontier expansion: (record, node) pairs descend level by level while the square overlaps the
        child square; leaf slots receive energy·area(Q ∩ C)/h^2. Returns (cell ids node*4+slot, energies)."""
        _, _, depth = self.locate(tree, uv)
        h = 0.5 ** depth.astype(np.float64)
        q_lo, q_hi = uv - h[:, None] / 2, uv + h[:, None] / 2
        density = energy / (h * h)
        rec = np.arange(len(tree))
        node = self.root[tree].astype(np.int64)
        n_lo = np.zeros((len(tree), 2))
        size = np.ones(len(tree))
        offset = np.array([[0, 0], [1, 0], [0, 1], [1, 1]], np.float64)  # slot i: u half i & 1, v half i >> 1
        cells, energies = [], []
        while len(rec):
            half = size / 2
            c_lo = n_lo[:, None, :] + offset[None] * half[:, None, None]               # (M, 4, 2)
            ext = np.clip(np.minimum(q_hi[rec, None, :], c_lo + half[:, None, None])
                          - np.maximum(q_lo[rec, None, :], c_lo), 0.0, None)
            area = ext[..., 0] * ext[..., 1]                                             # (M, 4)
            child = self.child[node]
            hit_leaf = (child < 0) & (area > 0)
            k, slot = np.nonzero(hit_leaf)
            cells.append(node[k] * 4 + slot)
            energies.append(density[rec[k]] * area[k, slot])
            k, slot = np.nonzero((child >= 0) & (area > 0))
            rec, node, n_lo, size = rec[k], child[k, slot].astype(np.int64), c_lo[k, slot], half[k]
        return np.concatenate(cells), np.concatenate(energies)

    # ---- pdf (host reference of the Dr.Jit version) --------------------------------------------------------
    def pdf_np(self, tree: np.ndarray, uv: np.ndarray) -> np.ndarray:
        """Solid-angle pdf: uniform 1/(4 pi) for an empty tree, 0 in holes."""
        node = self.root[tree].astype(np.int64)
        u, v = uv[:, 0].astype(np.float64).copy(), uv[:, 1].astype(np.float64).copy()
        p = np.ones(len(tree))
        active = self.total[tree] > 0
        out_uniform = ~active
        for _ in range(MAX_DEPTH):
            bu, bv = u >= 0.5, v >= 0.5
            s = bu.astype(np.int64) + 2 * bv.astype(np.int64)
            sums = self.sums[node]
            t = sums.sum(axis=1)
            si = sums[np.arange(len(node)), s]
            p = np.where(active, np.where(si > 0, p * 4 * si / np.where(t > 0, t, 1), 0.0), p)
            active &= si > 0
            u, v = 2 * u - bu, 2 * v - bv
            nxt = self.child[node, s]
            go = active & (nxt >= 0)
            node = np.where(go, nxt, node)
            active = go
            if not active.any():
                break
        return np.where(out_uniform, 1.0, p) * INV_FOUR_PI

    # ---- device copies for Dr.Jit ------------------------------------------------------------------------
    def to_device(self, mi, dr) -> "DeviceForest":
        """Flat Dr.Jit arrays for pdf/sampling: per node the four slot shares s_i/t (float32, 0 where
        t <= 0) and children; per tree root and whether it is non-empty."""
        t = self.sums.sum(axis=1, keepdims=True)
        share = np.where(t > 0, self.sums / np.where(t > 0, t, 1), 0.0)
        return DeviceForest(share=mi.Float(share.astype(np.float32).ravel()),
                            child=mi.Int32(self.child.astype(np.int32).ravel()),
                            root=mi.UInt32(self.root.astype(np.uint32)),
                            nonempty=mi.Bool((self.total > 0) & np.isfinite(self.total)))


@dataclass
class DeviceForest:
    """Evaluated Dr.Jit arrays of a built forest (see :meth:`DTreeForest.to_device`)."""
    share: object
    child: object
    root: object
    nonempty: object


def device_pdf(mi, dr, forest: DeviceForest, tree, uv, active=True):
    """Solid-angle pdf of the trees ``tree`` (mi.UInt32) at square points ``uv`` (mi.Point2f).

    A per-lane loop that stops at each lane's leaf (at most MAX_DEPTH levels): lanes in shallow
    regions do not pay for the deepest ones."""
    active = mi.Bool(active)
    nonempty = dr.gather(mi.Bool, forest.nonempty, tree, active)
    node = dr.gather(mi.UInt32, forest.root, tree, active)

    def body(node, u, v, p, going):
        bu, bv = u >= 0.5, v >= 0.5
        idx = node * 4 + dr.select(bu, 1, 0) + dr.select(bv, 2, 0)
        share = dr.gather(mi.Float, forest.share, idx, going)
        p = dr.select(going, p * 4.0 * share, p)
        nxt = dr.gather(mi.Int32, forest.child, idx, going)
        u = dr.select(going, 2.0 * u - dr.select(bu, 1.0, 0.0), u)
        v = dr.select(going, 2.0 * v - dr.select(bv, 1.0, 0.0), v)
        going &= (nxt >= 0) & (share > 0)
        return dr.select(going, mi.UInt32(nxt), node), u, v, p, going

    state = (node, mi.Float(uv.x), mi.Float(uv.y), dr.full(mi.Float, 1.0, dr.width(node)), active & nonempty)
    _, _, _, p, _ = dr.while_loop(state=state, cond=lambda *s: s[-1], body=body, label="dtree_pdf",
                                  max_iterations=MAX_DEPTH)
    return dr.select(active, dr.select(nonempty, p, 1.0) * INV_FOUR_PI, 0.0)


def device_sample(mi, dr, forest: DeviceForest, tree, u2, active=True):
    """Warp a 2D sample through the trees: returns (square point, solid-angle pdf).

    One 2D sample per guided sample, rescaled level by level in float64 (about 2 bits per level), so
    the sampler's dimension count stays fixed. The column is chosen with P(u < 1/2) = (s0 + s2)/t, the
    row within it with s0/(s0 + s2) or s1/(s1 + s3). A per-lane loop that stops at the lane's leaf."""
    active = mi.Bool(active)
    nonempty = dr.gather(mi.Bool, forest.nonempty, tree, active)
    node = dr.gather(mi.UInt32, forest.root, tree, active)
    tiny = 1e-300

    def body(node, x, y, lo_u, lo_v, size, p, going):
        base = node * 4
        s = [dr.gather(mi.Float, forest.share, base + i, going) for i in range(4)]
        left = mi.Float64(s[0] + s[2])
        pick_right = x >= left
        x = dr.select(pick_right, (x - left) / dr.maximum(1.0 - left, tiny), x / dr.maximum(left, tiny))
        top = dr.select(pick_right, mi.Float64(s[1]) / dr.maximum(1.0 - left, tiny),
                        mi.Float64(s[0]) / dr.maximum(left, tiny))
        pick_up = y >= top
        y = dr.select(pick_up, (y - top) / dr.maximum(1.0 - top, tiny), y / dr.maximum(top, tiny))
        share = dr.select(pick_right, dr.select(pick_up, s[3], s[1]), dr.select(pick_up, s[2], s[0]))
        half = size * 0.5
        lo_u = dr.select(going & pick_right, lo_u + half, lo_u)
        lo_v = dr.select(going & pick_up, lo_v + half, lo_v)
        size = dr.select(going, half, size)
        p = dr.select(going, p * 4.0 * share, p)
        nxt = dr.gather(mi.Int32, forest.child, base + dr.select(pick_right, 1, 0) + dr.select(pick_up, 2, 0), going)
        going &= nxt >= 0
        return dr.select(going, mi.UInt32(nxt), node), x, y, lo_u, lo_v, size, p, going

    n = dr.width(node)
    state = (node, mi.Float64(u2.x), mi.Float64(u2.y), dr.zeros(mi.Float64, n), dr.zeros(mi.Float64, n),
             dr.full(mi.Float64, 1.0, n), dr.full(mi.Float, 1.0, n), active & nonempty)
    _, x, y, lo_u, lo_v, size, p, _ = dr.while_loop(state=state, cond=lambda *s: s[-1], body=body,
                                                    label="dtree_sample", max_iterations=MAX_DEPTH)
    # inside the final cell the remaining (x, y) are uniform; clamp for safety against rounding
    one_minus = float(np.nextafter(np.float32(1), np.float32(0)))
    x, y = dr.clip(x, 0.0, 1.0), dr.clip(y, 0.0, 1.0)
    u = dr.select(nonempty, mi.Float(lo_u + x * size), mi.Float(u2.x))
    v = dr.select(nonempty, mi.Float(lo_v + y * size), mi.Float(u2.y))
    uv = mi.Point2f(dr.clip(u, 0.0, one_minus), dr.clip(v, 0.0, one_minus))
    return uv, dr.select(active, dr.select(nonempty, p, 1.0) * INV_FOUR_PI, 0.0)


# ---- forest surgery: copies of trees (for S-tree splits) ---------------------------------------------------
def take_trees(f: DTreeForest, trees: np.ndarray) -> DTreeForest:
    """A forest holding copies of ``f``'s trees ``trees`` (repeats allowed), tree i of the result being
    a copy of ``f``'s tree ``trees[i]``, with its sums, topology, S and W."""
    order = np.argsort(f.tree_of, kind="stable")          # nodes grouped by tree, parents before children
    counts = np.bincount(f.tree_of, minlength=f.n_trees)
    start = np.concatenate([[0], np.cumsum(counts)[:-1]])
    local = np.empty(len(order), np.int64)
    local[order] = np.arange(len(order)) - np.repeat(start, counts)  # node -> index within its tree
    sizes = counts[trees]
    new_start = np.concatenate([[0], np.cumsum(sizes)[:-1]])
    src = order[np.repeat(start[trees], sizes) + (np.arange(sizes.sum()) - np.repeat(new_start, sizes))]
    offset = np.repeat(new_start, sizes)
    child = f.child[src].astype(np.int64)
    child = np.where(child >= 0, local[np.maximum(child, 0)] + offset[:, None], -1)
    root_local = local[f.root[trees]]
    return DTreeForest(sums=f.sums[src].copy(), child=child.astype(np.int32),
                       tree_of=np.repeat(np.arange(len(trees), dtype=np.int32), sizes), depth=f.depth[src].copy(),
                       root=(new_start + root_local).astype(np.int32), total=f.total[trees].copy(),
                       weight=f.weight[trees].copy())


# ---- spatial binary tree -------------------------------------------------------------------------
@dataclass
class STree:
    """Binary tree over the scene's bounding cube; leaf ``n`` owns D-tree ``leaf_tree[n]``."""
    lo: np.ndarray          # cube min (3,)
    extent: float           # cube edge E (max extent of the scene box)
    axis: np.ndarray        # per node: split axis (x, y, z cycling from the root's x)
    child: np.ndarray       # per node: (2,) children, -1 for leaves
    leaf_tree: np.ndarray   # per node: D-tree id of a leaf, -1 for inner nodes

    @staticmethod
    def over_box(lo, hi) -> "STree":
        lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
        extent = float(np.max(hi - lo))
        if not np.isfinite(extent) or extent <= 0:
            extent = 1.0
        return STree(lo=lo, extent=extent, axis=np.zeros(1, np.int32), child=np.full((1, 2), -1, np.int32),
                     leaf_tree=np.zeros(1, np.int32))

    def lookup(self, x: np.ndarray):
        """(leaf node, D-tree id, leaf box size (N, 3)) for positions (N, 3)."""
        q = np.clip((x - self.lo) / self.extent, 0.0, 1.0)
        node = np.zeros(len(x), np.int64)
        size = np.full((len(x), 3), self.extent)
        rows = np.arange(len(x))
        while True:
            inner = self.child[node, 0] >= 0
            if not inner.any():
                break
            a = self.axis[node]
            qa = q[rows, a]
            right = qa >= 0.5
            q[rows[inner], a[inner]] = np.where(right, 2 * qa - 1, 2 * qa)[inner]
            size[rows[inner], a[inner]] *= 0.5
            node = np.where(inner, self.child[node, right.astype(np.int64)], node)
        return node, self.leaf_tree[node], size

    def box_overlaps(self, x: np.ndarray, size: np.ndarray):
        """The spatial box filter: every leaf overlapping the box of edge ``size`` (N, 3)
        centred on ``x`` (N, 3), with the overlapped share Vol(B ∩ L)/Vol(B) of the box. The part of
        the box outside the cube is lost, not renormalised. Returns (record index, D-tree id, share).

        Frontier expansion over the tree: (record, node) pairs with positive overlap descend one
        level per step (each inner node splits its box at the midpoint of its axis)."""
        b_lo, b_hi = x - size / 2, x + size / 2
        vol = np.prod(size, axis=1)
        rec = np.arange(len(x))
        node = np.zeros(len(x), np.int64)
        n_lo = np.repeat(self.lo[None].astype(np.float64), len(x), axis=0)
        n_size = np.full((len(x), 3), self.extent)

        def overlap(lo, sz, r):
            return np.prod(np.clip(np.minimum(b_hi[r], lo + sz) - np.maximum(b_lo[r], lo), 0.0, None), axis=1)

        keep = overlap(n_lo, n_size, rec) > 0
        rec, node, n_lo, n_size = rec[keep], node[keep], n_lo[keep], n_size[keep]
        out_rec, out_tree, out_share = [], [], []
        while len(rec):
            leaf = self.child[node, 0] < 0
            out_rec.append(rec[leaf])
            out_tree.append(self.leaf_tree[node[leaf]])
            out_share.append(overlap(n_lo[leaf], n_size[leaf], rec[leaf]) / vol[rec[leaf]])
            inner = ~leaf
            rec, node, n_lo, n_size = rec[inner], node[inner], n_lo[inner], n_size[inner]
            rows = np.arange(len(rec))
            a = self.axis[node]
            n_size = n_size.copy()
            n_size[rows, a] *= 0.5
            right_lo = n_lo.copy()
            right_lo[rows, a] += n_size[rows, a]
            rec = np.concatenate([rec, rec])
            node = np.concatenate([self.child[node, 0], self.child[node, 1]]).astype(np.int64)
            n_lo, n_size = np.concatenate([n_lo, right_lo]), np.concatenate([n_size, n_size])
            keep = overlap(n_lo, n_size, rec) > 0
            rec, node, n_lo, n_size = rec[keep], node[keep], n_lo[keep], n_size[keep]
        return np.concatenate(out_rec), np.concatenate(out_tree).astype(np.int64), np.concatenate(out_share)

    def refine(self, weights: np.ndarray, threshold: float):
        """Split every leaf whose D-tree weight exceeds ``threshold`` until none does (depth-first over
        new children too). Returns (tree source ids for the new D-tree list, new weights scale)."""
        source = np.arange(len(weights))       # new tree i is a copy of old tree source[i]
        scale = np.ones(len(weights))          # weight multiplier (halved per split)
        while True:
            leaves = np.nonzero(self.child[:, 0] < 0)[0]
            t = self.leaf_tree[leaves]
            heavy = leaves[weights[source[t]] * scale[t] > threshold]
            if len(heavy) == 0:
                return source, scale
            n0 = len(self.axis)
            k = len(heavy)
            parent_tree = self.leaf_tree[heavy]
            new_trees = len(source) + np.arange(2 * k)
            source = np.concatenate([source, np.repeat(source[parent_tree], 2)])
            scale = np.concatenate([scale, np.repeat(scale[parent_tree] * 0.5, 2)])
            self.axis = np.concatenate([self.axis, np.repeat((self.axis[heavy] + 1) % 3, 2)]).astype(np.int32)
            self.child = np.concatenate([self.child, np.full((2 * k, 2), -1, np.int32)])
            self.child[heavy, 0] = n0 + 2 * np.arange(k)
            self.child[heavy, 1] = n0 + 2 * np.arange(k) + 1
            self.leaf_tree = np.concatenate([self.leaf_tree, new_trees.astype(np.int32)])
            self.leaf_tree[heavy] = -1

    def to_device(self, mi):
        return {"axis": mi.UInt32(self.axis.astype(np.uint32)), "child": mi.Int32(self.child.ravel()),
                "leaf_tree": mi.Int32(self.leaf_tree), "lo": [float(c) for c in self.lo],
                "inv_extent": 1.0 / self.extent}


def device_stree_lookup(mi, dr, st: dict, p, active=True, with_size: bool = False):
    """D-tree id (mi.UInt32) of positions ``p`` (mi.Point3f), as :meth:`STree.lookup` (nearest leaf);
    with ``with_size`` also the leaf's box size (mi.Vector3f), for the stochastic spatial filter."""
    q = [dr.clip((p[i] - st["lo"][i]) * st["inv_extent"], 0.0, 1.0) for i in range(3)]

    def cond(node, qx, qy, qz, going, size):
        return going

    def body(node, qx, qy, qz, going, size):
        c0 = dr.gather(mi.Int32, st["child"], node * 2, going)
        inner = going & (c0 >= 0)
        a = dr.gather(mi.UInt32, st["axis"], node, inner)
        qa = dr.select(a == 0, qx, dr.select(a == 1, qy, qz))
        right = qa >= 0.5
        qa2 = dr.select(right, 2 * qa - 1, 2 * qa)
        qx = dr.select(inner & (a == 0), qa2, qx)
        qy = dr.select(inner & (a == 1), qa2, qy)
        qz = dr.select(inner & (a == 2), qa2, qz)
        nxt = dr.gather(mi.Int32, st["child"], node * 2 + dr.select(right, 1, 0), inner)
        node = dr.select(inner, mi.UInt32(nxt), node)
        if with_size:
            size = mi.Vector3f(*(dr.select(inner & (a == i), size[i] * 0.5, size[i]) for i in range(3)))
        return node, qx, qy, qz, inner, size

    size0 = mi.Vector3f(1.0 / st["inv_extent"]) if with_size else mi.Float(0.0)
    node, _, _, _, _, size = dr.while_loop(
        state=(dr.zeros(mi.UInt32, dr.width(q[0])), q[0], q[1], q[2], mi.Bool(active), size0),
        cond=cond, body=body, label="stree_lookup")
    tree = mi.UInt32(dr.gather(mi.Int32, st["leaf_tree"], node, active))
    return (tree, size) if with_size else tree


def stree_threshold(c: float, k: int, spp_per_pass: int) -> int:
    """T_k = floor(c·sqrt(2^k·spp_per_pass/4)): a leaf splits when its iteration weight exceeds it."""
    return math.floor(c * math.sqrt(2 ** k * spp_per_pass / 4))


# ---- pixel estimate (vapg ``full``) and image combination ----------------------------
def box_sum(a: np.ndarray, half_width: int, axis: int) -> np.ndarray:
    """Sum over the window [i - W, i + W] along ``axis`` with clamp-to-edge borders (cumulative sums)."""
    pad = [(0, 0)] * a.ndim
    pad[axis] = (half_width + 1, half_width)
    c = np.cumsum(np.pad(a, pad, mode="edge"), axis=axis)
    n = a.shape[axis]
    hi = np.take(c, np.arange(2 * half_width + 1, 2 * half_width + 1 + n), axis=axis)
    lo = np.take(c, np.arange(n), axis=axis)
    return hi - lo


def pixel_filter_half_width(image: np.ndarray) -> int:
    """W of :func:`pixel_estimate`: wider where many pixels are black (their estimate needs neighbours)."""
    f_black = float(np.mean(np.all(image == 0, axis=2)))
    b = 1.0 / (math.sqrt(1.0 - f_black) + 1e-3)
    return max(1, min(int(3 * b), min(image.shape[:2]) - 1))


def pixel_estimate(image: np.ndarray, floor: float = 1e-3) -> np.ndarray:
    """VAR's smoothed pixel estimate I_px of an (H, W, 3) mean image: three rounds of a separable box
    sum of half-width W = max(1, min(int(3b), min(H, W) - 1)), b = 1/(sqrt(1 - f_black) + 1e-3)
    (f_black: share of pixels with all channels exactly 0), normalised by (2W+1)^-6, plus 1e-3."""
    image = np.asarray(image, np.float64)
    w = pixel_filter_half_width(image)
    out = image
    for _ in range(3):
        out = box_sum(box_sum(out, w, 0), w, 1)   # columns, then rows
    return out * float(2 * w + 1) ** -6 + floor


# Rec. 709 luminance of linear RGB (Mitsuba's mi.luminance)
LUMINANCE = np.array([0.212671, 0.715160, 0.072169])


def iteration_variance(group) -> float:
    """PPG's per-sample variance σ̂²_k of one iteration's image: the sum over pixels of
    min(lum(Σx² - (Σx)²/N), 10^4), divided by n_pixels·(N - 1); NaN when N < 2."""
    if group.moments is None or group.spp < 2:
        return float("nan")
    s1, s2 = np.asarray(group.moments[0], np.float64), np.asarray(group.moments[1], np.float64)
    per_pixel = np.minimum((s2 - s1 * s1 / group.spp) @ LUMINANCE, 1e4)
    return float(per_pixel.sum() / (per_pixel.size * (group.spp - 1)))


def combination_weights(groups, mode: str):
    """Weights of the runner's image groups (one per iteration, the frozen render passes last) for
    PPG's combinations; None means the harness's equal-weight accumulation (``all``).

    ``discard``: the last group alone. ``inversevar``: the last <= 4 groups weighted by N_k/σ̂²_k (the
    minimum-variance weights of iteration means); ``inversevar_code``: by 1/σ̂²_k as the PPG code does.
    Groups with N < 2 or a non-finite variance get weight 0; if none is left, the last groups are
    weighted by their spp."""
    if mode == "all" or not groups:
        return None
    weights = np.zeros(len(groups))
    if mode == "discard":
        weights[-1] = 1.0
        return weights.tolist()
    last = np.arange(len(groups))[-4:]
    n = np.array([groups[i].spp for i in last], np.float64)
    var = np.array([iteration_variance(groups[i]) for i in last])
    ok = np.isfinite(var) & (var >= 0)
    score = np.where(ok, (n if mode == "inversevar" else 1.0) / np.maximum(np.where(ok, var, 1.0), 1e-300), 0.0)
    if not ok.any():
        score = n
    weights[last] = score / score.sum()
    return weights.tolist()


# ---- learned BSDF-selection probability ------------------------------------------------------------
class SelectionAdam:
    """One logit θ per S-tree leaf (α = σ(θ), θ₀ = 0), trained with Adam on PPG's KL (or variance) loss.

    Mini-batches as the spec's "rounds": the records of a pass are grouped by leaf, and round r takes
    the r-th chunk of every leaf at once, so each leaf gets ceil(n_leaf/2) steps on pairs of records
    (one step once the accumulated weight exceeds 1). Deviation: at most ``max_steps`` rounds per pass;
    a leaf with more records than 2·max_steps takes proportionally larger chunks. State persists across
    iterations and is copied to both children of a split (:meth:`take`)."""
    LR, BETA1, BETA2, EPS, L2, THETA_MAX = 0.01, 0.9, 0.999, 1e-8, 0.01, 20.0
    ALPHA_MIN = 2e-9  # α in [2e-9, 1 - 2e-9]: the mixture must cover D-tree holes (pitfalls B5)

    def __init__(self, n_trees: int, loss: str = "kl", max_steps: int = 256):
        self.exponent = 1.0 if loss == "kl" else 2.0
        self.max_steps = max_steps
        self.theta, self.m, self.v = np.zeros(n_trees), np.zeros(n_trees), np.zeros(n_trees)
        self.t = np.zeros(n_trees, np.int64)
        self.grad, self.acc = np.zeros(n_trees), np.zeros(n_trees)   # mini-batch Σ g·w and Σ w

    FIELDS = ("theta", "m", "v", "t", "grad", "acc")

    def take(self, source: np.ndarray) -> None:
        for name in self.FIELDS:
            setattr(self, name, getattr(self, name)[source].copy())

    @classmethod
    def sigmoid(cls, theta):
        return np.clip(1.0 / (1.0 + np.exp(-theta)), cls.ALPHA_MIN, 1.0 - cls.ALPHA_MIN)

    def alpha(self) -> np.ndarray:
        return self.sigmoid(self.theta)

    def train(self, leaf, product, p_bsdf, p_guide, pdf, weight) -> int:
        """Records (their nearest leaf, product P > 0, p_b, p_g at wo, the pdf that drew wo, weight);
        returns the number of Adam steps taken."""
        n_trees = len(self.theta)
        counts = np.bincount(leaf, minlength=n_trees)
        order = np.argsort(leaf, kind="stable")
        rank = np.empty(len(leaf), np.int64)
        rank[order] = np.arange(len(leaf)) - (np.cumsum(counts) - counts)[leaf[order]]
        steps = np.minimum((counts + 1) // 2, self.max_steps)
        chunk = rank * steps[leaf] // np.maximum(counts[leaf], 1)
        by = np.lexsort((leaf, chunk))
        bounds = np.searchsorted(chunk[by], np.arange(int(chunk.max(initial=-1)) + 2))
        taken = 0
        for c in range(len(bounds) - 1):
            idx = by[bounds[c]:bounds[c + 1]]
            lf, th = leaf[idx], self.theta[leaf[idx]]
            a = self.sigmoid(th)
            q = a * p_bsdf[idx] + (1 - a) * p_guide[idx]
            with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
                r = (product[idx] / q) ** self.exponent
                g = -r * (p_bsdf[idx] - p_guide[idx]) / pdf[idx] * a * (1 - a) + self.L2 * th
            w = np.where(np.isfinite(g), weight[idx], 0.0)
            self.grad += np.bincount(lf, weights=np.where(w > 0, g, 0.0) * w, minlength=n_trees)
            self.acc += np.bincount(lf, weights=w, minlength=n_trees)
            s = np.nonzero(self.acc > 1)[0]
            if len(s):
                self._adam(s)
                taken += len(s)
        return taken

    def _adam(self, s) -> None:
        g = self.grad[s] / self.acc[s]
        self.t[s] += 1
        self.m[s] = self.BETA1 * self.m[s] + (1 - self.BETA1) * g
        self.v[s] = self.BETA2 * self.v[s] + (1 - self.BETA2) * g * g
        lr = self.LR * np.sqrt(1 - self.BETA2 ** self.t[s]) / (1 - self.BETA1 ** self.t[s])
        self.theta[s] = np.clip(self.theta[s] - lr * self.m[s] / (np.sqrt(self.v[s]) + self.EPS),
                                -self.THETA_MAX, self.THETA_MAX)
        self.grad[s], self.acc[s] = 0.0, 0.0


# ---- the guide -----------------------------------------------------------------------------------------------
from methods.base import NEE_SAMPLE_FIELDS, ConfigError, Guide, GuideConfig, GuideVertex, Records, UpdateResult  # noqa: E402

DISTRIBUTIONS = ("radiance", "simple", "full")
SPATIAL_FILTERS = ("stochastic", "box", "nearest")
DIRECTIONAL_FILTERS = ("box", "nearest")
SELECTIONS = ("fixed", "learned")
SELECTION_LOSSES = ("kl", "var")
COMBINATIONS = ("all", "discard", "inversevar", "inversevar_code")
NEE_MODES = ("tracer", "kickstart")
FIREFLY_BETA_PDF = 1e-4  # L_c only where β_{k+1,c}·p > 1e-4 (PPG commit 368a449)


def _choice(key, value, allowed):
    if value not in allowed:
        raise ConfigError(f"{key} must be one of {', '.join(allowed)}, got '{value}'")


@dataclass(frozen=True)
class PPGConfig(GuideConfig):
    """Defaults: the practical preset with a fixed α (the paper preset sets 0.3)."""
    spatial_threshold: float = 4000.0   # c: a leaf splits when its iteration weight > c·sqrt(2^k·spp/4)
    rho: float = 0.01                   # D-tree split share
    max_depth: int = MAX_DEPTH          # D-tree depth cap
    bsdf_fraction: float = 0.5          # alpha with selection = fixed
    selection: str = "fixed"            # fixed (bsdf_fraction) | learned (per S-tree leaf, Adam)
    selection_loss: str = "kl"          # learned selection: kl | var (exponent 1 | 2 of P/q)
    selection_max_steps: int = 256      # learned selection: at most this many Adam steps per leaf and pass
    distribution: str = "radiance"      # splatted target: radiance (ppg) | simple | full (vapg)
    spatial_filter: str = "stochastic"  # stochastic (jitter within the record's leaf box) | box | nearest
    directional_filter: str = "box"     # box (square of the receiving leaf's size) | nearest
    combination: str = "all"            # all (harness equal weight) | discard | inversevar | inversevar_code
    nee_mode: str = "tracer"            # tracer (its nee/record_target hold) | kickstart (PPG code)
    kickstart_spp: int = 128            # kickstart: NEE while the training spp at the iteration's start is below this
    seed: int = 0                       # seeds the spatial-filter jitter
    # vapg ablations (defaults = the published method)
    estimate_floor: float = 1e-3        # full: offset added to the smoothed pixel estimate I_px
    estimate_filter: str = "box"        # full: box (VAR's 3-round box sum) | none (the raw training image)
    estimate_frames: str = "all"        # full: all training passes so far (GPU port) | last iteration (VAR code)
    estimate_image: str = ""            # full: an EXR used as I_px instead (oracle ablation; "" = learned)
    sqrt_build: bool = True             # simple/full: sqrt(s·4^-d) leaf transform at build
    mis_compensation: bool = True       # simple/full: the factor m = p_g/p in the target

    def __post_init__(self):
        if not self.spatial_threshold > 0:
            raise ConfigError(f"spatial_threshold must be positive, got {self.spatial_threshold}")
        if not 0 < self.rho < 1:
            raise ConfigError(f"rho must be in (0, 1), got {self.rho}")
        if not 1 <= self.max_depth <= MAX_DEPTH:
            raise ConfigError(f"max_depth must be in [1, {MAX_DEPTH}], got {self.max_depth}")
        if not 0 < self.bsdf_fraction < 1:
            raise ConfigError(f"bsdf_fraction must be in (0, 1), got {self.bsdf_fraction}")
        if not self.selection_max_steps >= 1:
            raise ConfigError(f"selection_max_steps must be >= 1, got {self.selection_max_steps}")
        for key, allowed in (("selection", SELECTIONS), ("selection_loss", SELECTION_LOSSES),
                             ("distribution", DISTRIBUTIONS), ("spatial_filter", SPATIAL_FILTERS),
                             ("directional_filter", DIRECTIONAL_FILTERS), ("combination", COMBINATIONS),
                             ("nee_mode", NEE_MODES)):
            _choice(key, getattr(self, key), allowed)
        if self.nee_mode == "kickstart" and self.distribution != "radiance":
            raise ConfigError("nee_mode 'kickstart' is PPG's radiance-target mode; use distribution 'radiance'")
        _choice("estimate_filter", self.estimate_filter, ("box", "none"))
        _choice("estimate_frames", self.estimate_frames, ("all", "last"))
        if not self.estimate_floor >= 0:
            raise ConfigError(f"estimate_floor must be >= 0, got {self.estimate_floor}")
        if not self.kickstart_spp >= 0:
            raise ConfigError(f"kickstart_spp must be >= 0, got {self.kickstart_spp}")


class PPG(Guide):
    """SD-tree guide: iterations of 1, 2, 4, ... training passes; after iteration k the building trees
    become the sampling trees, the S-tree refines with T_k and the building trees are reset.

    Deviation (harness schedule): training ends where the harness's training share ends, usually inside
    an iteration. The unfinished iteration's trees are adopted at ``end_training`` when it holds at least
    as many passes as the last finished one (their noise is then no worse), else discarded."""
    Config = PPGConfig
    name = "ppg"
    record_fields = frozenset({"p", "wo", "pdf", "Li", "beta", "bsdf_cos", "pdf_guide"})

    def __init__(self, config=None, **overrides):
        super().__init__(config, **overrides)
        c = self.config
        fields = set(PPG.record_fields)
        if c.distribution != "radiance":
            fields.add("sample_index")          # the pixel of the record, for I_px (and the α loss)
        if c.selection == "learned":
            fields.add("pdf_bsdf")
        if c.nee_mode == "kickstart":
            fields |= NEE_SAMPLE_FIELDS | {"sample_index"}
        self.record_fields = frozenset(fields)
        self._spp_total = 0                     # spp rendered so far (training passes)
        self._iteration_start_spp = 0           # training spp when the current iteration started (kickstart)
        self._pass_nee = None                   # what pass_nee() answered for the pass being rendered
        self.image_moments = c.combination.startswith("inversevar")
        self.stree = None
        self.sampling = None
        self.building = None
        self.selection = None
        self.iteration = 0
        self.passes_in_iteration = 0
        self.passes_last_built = 0
        self.built = False
        self.fallback = False                   # BSDF sampling only (no finite scene bounds)
        self._device = None
        self._estimate = None                   # I_px (H*W, 3) for vapg, None before the first
        self._image_sum, self._image_spp = None, 0
        self._rng = np.random.default_rng(c.seed)
        self.build_seconds = []
        self.stats = {"records": 0, "splatted": 0, "rejected": 0, "builds": 0, "selection_steps": 0}

    def prepare(self, scene, analysis=None) -> None:
        import mitsuba as mi
        box = scene.bbox()
        lo, hi = np.array([float(c) for c in box.min]), np.array([float(c) for c in box.max])
        if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi)) and np.all(hi >= lo)):
            warnings.warn(f"{self.name}: scene bounds are not finite; guiding falls back to BSDF sampling",
                          RuntimeWarning, stacklevel=2)
            self.fallback = True
            lo, hi = np.zeros(3), np.ones(3)
        self.stree = STree.over_box(lo, hi)
        self.building = DTreeForest.single_node(1).reset(self.config.rho, self.config.max_depth)
        self.sampling = DTreeForest.single_node(1)
        self.sampling.build()
        self.selection = SelectionAdam(1, self.config.selection_loss, self.config.selection_max_steps)
        self._upload(mi)

    # ---- training ----------------------------------------------------------------------------------------
    def observe_pass(self, image, spp) -> None:
        """The training passes' images, accumulated for the pixel estimate of vapg's targets."""
        if self.config.distribution == "radiance":
            return
        image = np.asarray(image, np.float64) * spp
        self._image_sum = image if self._image_sum is None else self._image_sum + image
        self._image_spp += spp

    def pass_nee(self):
        """kickstart: NEE on while the training spp rendered before the current iteration started is
        below ``kickstart_spp``, off afterwards; None (the tracer's setting) in the other modes.

        Render passes see the value ``end_training`` left: the render phase is the final iteration,
        starting at the total training spp, so NEE stays on in the render passes exactly when
        training rendered fewer than ``kickstart_spp`` spp."""
        self._pass_nee = None
        if self.config.nee_mode == "kickstart":
            self._pass_nee = self._iteration_start_spp < self.config.kickstart_spp
        return self._pass_nee

    def update(self, records) -> dict:
        import mitsuba as mi
        group = self.iteration                  # the iteration that rendered this pass
        if records.size and not self.fallback:
            if self._pass_nee and records.nee_pdf is not None:
                # kickstart with NEE: every record at weight 0.5, plus one record per light sample
                self._train(records, weight_scale=0.5)
                nee = self._nee_records(records)
                if nee is not None:
                    self._train(nee, weight_scale=0.5, train_selection=False)
            else:
                self._train(records)
            self._upload_alpha(mi)
        self.passes_in_iteration += 1
        self._spp = records.spp or 1
        self._spp_total += self._spp
        if self.passes_in_iteration >= 2 ** self.iteration:
            self._finish_iteration()
        return UpdateResult(image_group=group, stats={"iteration": self.iteration,
                                                      "leaves": int((self.stree.child[:, 0] < 0).sum())})

    @staticmethod
    def _nee_records(records):
        """kickstart's extra records: at x_k, direction ω_l, L̂ = Le·w_l, p = p_l; the
        "throughput" β_k·f·cos/p_l is not recorded, so β is 1 (the anti-firefly test is skipped)."""
        import drjit as dr
        import mitsuba as mi
        idx = dr.compress(records.nee_pdf > 0)
        m = dr.width(idx)
        if m == 0:
            return None
        take = lambda x: dr.gather(type(x), x, idx)  # noqa: E731
        return Records(p=take(records.p), wo=take(records.nee_wo), pdf=take(records.nee_pdf), Li=take(records.nee_Li),
                       bsdf_cos=take(records.nee_bsdf_cos), beta=dr.full(mi.Color3f, 1.0, m),
                       pdf_guide=dr.zeros(mi.Float, m), pdf_bsdf=dr.zeros(mi.Float, m),
                       sample_index=take(records.sample_index), size=m, spp=records.spp)

    def _train(self, records, weight_scale: float = 1.0, train_selection: bool = True) -> None:
        import drjit as dr
        import mitsuba as mi
        c = self.config
        r = {k: v.astype(np.float64) if v.dtype.kind == "f" else v for k, v in records.numpy().items()}
        pdf, beta, fcos = r["pdf"], r["beta"], r["bsdf_cos"]
        acc = r["Li"] * beta                     # radiance accumulated after the record
        # /reject p <= 0 and non-finite or negative acc or f·cos (not even W counts)
        valid = (np.all(np.isfinite(acc) & (acc >= 0), axis=1) & np.all(np.isfinite(fcos) & (fcos >= 0), axis=1)
                 & np.isfinite(pdf) & (pdf > 0))
        pdf = np.where(valid, pdf, 1.0)
        acc, fcos = np.where(valid[:, None], acc, 0.0), np.where(valid[:, None], fcos, 0.0)
        # anti-firefly: L_c = acc_c/β_c only where β_c·p > 1e-4 (a negligible prefix·BSDF)
        radiance = np.where((beta * pdf[:, None] > FIREFLY_BETA_PDF) & valid[:, None], r["Li"], 0.0)
        relative = None
        if c.distribution != "radiance":
            estimate = 0.5 if self._estimate is None else self._estimate[r["sample_index"] // (records.spp or 1)]
            relative = np.mean(acc * pdf[:, None] / estimate, axis=1)   # this vertex's share of its pixel
        target = self._target(r, radiance, fcos, relative, pdf)
        with np.errstate(over="ignore", invalid="ignore"):
            value = np.where(valid, target / pdf, 0.0)
        weight = valid.astype(np.float64) * weight_scale
        uv = dir_to_square_np(r["wo"])
        st = self._device[0]
        own = None
        if c.spatial_filter == "box":
            keep = np.nonzero(valid)[0]
            x = r["p"][keep]
            _, _, size = self.stree.lookup(x)
            rec, tree, share = self.stree.box_overlaps(x, size)
            self.building.splat(tree, uv[keep][rec], value[keep][rec], share * weight_scale, c.directional_filter)
        else:
            x = records.p
            if c.spatial_filter == "stochastic":  # jitter within the record's own leaf box
                own, size = device_stree_lookup(mi, dr, st, x, True, with_size=True)
                xi = mi.Vector3f(self._rng.random((3, records.size)).astype(np.float32))
                x = mi.Point3f(x + size * (xi - 0.5))
            tree = np.array(device_stree_lookup(mi, dr, st, x, True)).astype(np.int64)
            own = tree if c.spatial_filter == "nearest" else own
            self.building.splat(tree, uv, value, weight, c.directional_filter)
        self.stats["records"] += int(records.size)
        self.stats["splatted"] += int(np.sum(valid & np.isfinite(value) & (value > 0)))
        self.stats["rejected"] += int(np.sum(~valid))
        if c.selection == "learned" and self.built and train_selection:
            if own is None:
                own = device_stree_lookup(mi, dr, st, records.p, True)
            product = np.mean(radiance * fcos, axis=1) if relative is None else relative
            ok = valid & np.isfinite(product) & (product > 0)
            self.stats["selection_steps"] += self.selection.train(
                np.array(own).astype(np.int64)[ok], product[ok], r["pdf_bsdf"][ok], r["pdf_guide"][ok], pdf[ok],
                weight[ok])

    def _target(self, r, radiance, fcos, relative, pdf):
        """The value whose integral the tree learns, before the division by p."""
        if self.config.distribution == "radiance":
            return radiance.mean(axis=1)
        # MIS compensation m = p_g/p, skipped before the first build and in guide holes
        m = np.where(self.built & (r["pdf_guide"] > 0), r["pdf_guide"] / pdf, 1.0)
        if not self.config.mis_compensation:
            m = 1.0
        if self.config.distribution == "simple":
            return (np.mean(fcos * radiance, axis=1) * m) ** 2
        return (relative * m) ** 2

    def end_training(self) -> dict:
        if self.passes_in_iteration and self.passes_in_iteration >= self.passes_last_built:
            self._finish_iteration(start_next=False)
        # The render phase is the final iteration: it starts at the total training spp, which decides
        # pass_nee for every render pass (NEE on only if training stayed below kickstart_spp).
        self._iteration_start_spp = self._spp_total
        if not self.built and not self.fallback:
            warnings.warn(f"{self.name}: no training record carried energy; guiding falls back to BSDF sampling",
                          RuntimeWarning, stacklevel=2)
        return dict(self.stats)

    def _finish_iteration(self, start_next: bool = True) -> None:
        import time

        import mitsuba as mi
        t0 = time.perf_counter()
        self.building.build(sqrt_leaves=self.config.distribution != "radiance" and self.config.sqrt_build)
        self.sampling = self.building
        # an iteration without energy (no records, black scene) leaves BSDF sampling in force
        energy = float(self.sampling.total.sum())
        self.built = self.built or (np.isfinite(energy) and energy > 0 and not self.fallback)
        self.stats["builds"] += 1
        self.passes_last_built = self.passes_in_iteration
        self.iteration += 1
        self.passes_in_iteration = 0
        self._iteration_start_spp = self._spp_total
        if self.config.estimate_image:
            from harness.images import read_exr
            self._estimate = np.asarray(read_exr(self.config.estimate_image)[0], np.float64)[..., :3].reshape(-1, 3) \
                + self.config.estimate_floor
        elif self._image_spp:
            mean = self._image_sum / self._image_spp
            self._estimate = (pixel_estimate(mean, self.config.estimate_floor) if self.config.estimate_filter == "box"
                              else mean + self.config.estimate_floor).reshape(-1, 3)
            if self.config.estimate_frames == "last":
                self._image_sum, self._image_spp = None, 0
        if start_next:
            threshold = stree_threshold(self.config.spatial_threshold, self.iteration, self._spp)
            source, scale = self.stree.refine(self.sampling.weight, threshold)
            leaves = np.nonzero(self.stree.child[:, 0] < 0)[0]
            used = source[self.stree.leaf_tree[leaves]]
            self.sampling = take_trees(self.sampling, used)
            self.sampling.weight = self.sampling.weight * scale[self.stree.leaf_tree[leaves]]
            self.selection.take(used)
            self.stree.leaf_tree[leaves] = np.arange(len(used), dtype=np.int32)
            self.building = self.sampling.reset(self.config.rho, self.config.max_depth)
        self._upload(mi)
        self.build_seconds.append(time.perf_counter() - t0)

    def _upload(self, mi) -> None:
        import drjit as dr
        self._device = (self.stree.to_device(mi), self.sampling.to_device(mi, dr))
        dr.eval(self._device[0]["axis"], self._device[0]["child"], self._device[0]["leaf_tree"],
                self._device[1].share, self._device[1].child, self._device[1].root, self._device[1].nonempty)
        self._upload_alpha(mi)

    def _upload_alpha(self, mi) -> None:
        """α as evaluated arrays: a Python float would be baked into the kernel (and recompile). Learned
        α is one value per D-tree, gathered by leaf; 1 (BSDF sampling) everywhere until the first build."""
        import drjit as dr
        if self.config.selection == "learned":
            alpha = self.selection.alpha() if self.built else np.ones(self.sampling.n_trees)
            self._alpha = mi.Float(alpha.astype(np.float32))
            dr.eval(self._alpha)
        else:
            self._alpha = dr.opaque(mi.Float, self.config.bsdf_fraction if self.built else 1.0)

    def combine_images(self, groups):
        return combination_weights(groups, self.config.combination)

    def summary(self) -> dict:
        """Tree sizes and host bytes (for ``bench method``)."""
        def f_bytes(f):
            return sum(getattr(f, k).nbytes for k in ("sums", "child", "tree_of", "depth", "root", "total", "weight"))

        st = self.stree
        return {"stree_nodes": int(len(st.axis)), "stree_leaves": int((st.child[:, 0] < 0).sum()),
                "dtree_nodes_sampling": int(len(self.sampling.sums)), "dtree_nodes_building": int(len(self.building.sums)),
                "bytes_stree": int(st.axis.nbytes + st.child.nbytes + st.leaf_tree.nbytes),
                "bytes_dtrees": int(f_bytes(self.sampling) + f_bytes(self.building)),
                "bytes_selection": int(sum(getattr(self.selection, k).nbytes for k in SelectionAdam.FIELDS)),
                "build_ms": [round(1e3 * s, 2) for s in self.build_seconds]}

    # ---- guiding (pure Dr.Jit: runs inside the tracer's megakernel) --------------------------------------------
    def _alpha_at(self, tree, active):
        import drjit as dr
        import mitsuba as mi
        if self.config.selection == "learned":
            return dr.gather(mi.Float, self._alpha, tree, active)
        return self._alpha

    def vertex(self, query, u2, wo_bsdf, wo_nee, active, pick=None) -> GuideVertex:
        """One tree lookup serves the sample and both pdfs; PPG's α may vary per leaf, so it has no
        ``fixed_bsdf_fraction`` and ``pick`` is never passed (accepted for the contract)."""
        import drjit as dr
        import mitsuba as mi
        st, forest = self._device
        tree = device_stree_lookup(mi, dr, st, query.p, active)
        uv, pdf_wo = device_sample(mi, dr, forest, tree, u2, active)
        wo = square_to_dir(mi, dr, uv)
        pdf_bsdf = device_pdf(mi, dr, forest, tree, dir_to_square(mi, dr, wo_bsdf), active)
        pdf_nee = device_pdf(mi, dr, forest, tree, dir_to_square(mi, dr, wo_nee), active)
        return GuideVertex(alpha=self._alpha_at(tree, active), wo=wo, pdf_wo=pdf_wo,
                           pdf_bsdf=pdf_bsdf, pdf_nee=pdf_nee)

    def bsdf_fraction(self, query, active):
        import drjit as dr
        import mitsuba as mi
        if self.config.selection == "learned":
            return self._alpha_at(device_stree_lookup(mi, dr, self._device[0], query.p, active), active)
        return self._alpha

    def sample(self, query, u2, active):
        import drjit as dr
        import mitsuba as mi
        st, forest = self._device
        tree = device_stree_lookup(mi, dr, st, query.p, active)
        uv, pdf = device_sample(mi, dr, forest, tree, u2, active)
        return square_to_dir(mi, dr, uv), pdf

    def pdf(self, query, wo, active):
        import drjit as dr
        import mitsuba as mi
        st, forest = self._device
        tree = device_stree_lookup(mi, dr, st, query.p, active)
        return device_pdf(mi, dr, forest, tree, dir_to_square(mi, dr, wo), active)
