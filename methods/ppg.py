"""PPG: Practical Path Guiding (Müller, Gross, Novák, EGSR 2017) and its variance-aware variant
(Rath et al., TOG 2020), following the team spec ``shared/specs/ppg.md``.

**Status: data structures only.** This module holds the directional quadtrees (D-trees) of the SD-tree
as one flat *forest* (every spatial leaf's trees in shared NumPy pools), their host-side reset, build
and splat, and their pdf and sampling in Dr.Jit (vectorised over the wavefront, usable inside the
tracer's megakernel). The spatial binary tree, the iteration schedule, the guide class and its
registry entry come next (issue 5); nothing here is registered yet.

Conventions (spec §3, §5): the square is the cylindrical equal-area map of the full sphere,
``u = (z + 1) / 2``, ``v = phi / (2 pi)``, so ``pdf_omega = pdf_square / (4 pi)``. A D-tree node has four
slots; slot ``i`` covers ``u >= 1/2`` when ``i & 1`` and ``v >= 1/2`` when ``i & 2``. Slot energies are
float64. A child index of -1 marks a leaf slot.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

INV_FOUR_PI = 1.0 / (4.0 * math.pi)
MAX_DEPTH = 20          # spec §5.1: depth 1 = the root's slots
MAX_NODES = 65535       # per tree, the reference code's uint16 cap, kept for fidelity


# ---- direction <-> square (spec §3) -------------------------------------------------------------------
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

    # ---- build (spec §5.3) ----------------------------------------------------------------------------
    def build(self) -> None:
        """Bottom-up sums, level by level (children are always deeper than their parents), then S."""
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

    # ---- reset (spec §5.2) ----------------------------------------------------------------------------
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

    def splat_nearest(self, tree: np.ndarray, uv: np.ndarray, value: np.ndarray, weight: np.ndarray) -> dict:
        """Add value·weight to the leaf cell of every record; W += weight. Non-finite or non-positive
        weights are dropped; a record with value <= 0 still counts toward W (spec §6.3). Returns counts."""
        ok_w = np.isfinite(weight) & (weight > 0)
        np.add.at(self.weight, tree[ok_w], weight[ok_w])
        ok_e = ok_w & np.isfinite(value) & (value > 0)
        node, slot, _ = self.locate(tree[ok_e], uv[ok_e])
        np.add.at(self.sums, (node, slot), value[ok_e] * weight[ok_e])
        return {"splatted": int(ok_e.sum()), "weight_only": int((ok_w & ~ok_e).sum()), "rejected": int((~ok_w).sum())}

    # ---- pdf (host reference of the Dr.Jit version) --------------------------------------------------------
    def pdf_np(self, tree: np.ndarray, uv: np.ndarray) -> np.ndarray:
        """Solid-angle pdf (spec §5.4): uniform 1/(4 pi) for an empty tree, 0 in holes."""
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
    """Solid-angle pdf of the trees ``tree`` (mi.UInt32) at square points ``uv`` (mi.Point2f)."""
    active = mi.Bool(active)
    nonempty = dr.gather(mi.Bool, forest.nonempty, tree, active)
    node = dr.gather(mi.UInt32, forest.root, tree, active)
    u, v = mi.Float(uv.x), mi.Float(uv.y)
    p = mi.Float(1.0)
    going = active & nonempty
    for _ in range(MAX_DEPTH):  # unrolled: <= 20 levels, each a gather; lanes stop at their leaf
        bu, bv = u >= 0.5, v >= 0.5
        slot = dr.select(bu, 1, 0) + dr.select(bv, 2, 0)
        idx = node * 4 + mi.UInt32(slot)
        share = dr.gather(mi.Float, forest.share, idx, going)
        p = dr.select(going, p * 4.0 * share, p)
        nxt = dr.gather(mi.Int32, forest.child, idx, going)
        u = dr.select(going, 2.0 * u - dr.select(bu, 1.0, 0.0), u)
        v = dr.select(going, 2.0 * v - dr.select(bv, 1.0, 0.0), v)
        going &= (nxt >= 0) & (share > 0)
        node = dr.select(going, mi.UInt32(nxt), node)
    return dr.select(active, dr.select(nonempty, p, 1.0) * INV_FOUR_PI, 0.0)


def device_sample(mi, dr, forest: DeviceForest, tree, u2, active=True):
    """Warp a 2D sample through the trees (spec §5.5): returns (square point, solid-angle pdf).

    One 2D sample per guided sample, rescaled level by level in float64 (about 2 bits per level), so
    the sampler's dimension count stays fixed. The column is chosen with P(u < 1/2) = (s0 + s2)/t, the
    row within it with s0/(s0 + s2) or s1/(s1 + s3)."""
    active = mi.Bool(active)
    nonempty = dr.gather(mi.Bool, forest.nonempty, tree, active)
    node = dr.gather(mi.UInt32, forest.root, tree, active)
    x, y = mi.Float64(u2.x), mi.Float64(u2.y)
    lo_u, lo_v, size = mi.Float64(0.0), mi.Float64(0.0), mi.Float64(1.0)
    p = mi.Float(1.0)
    going = active & nonempty
    for _ in range(MAX_DEPTH):
        base = node * 4
        s = [dr.gather(mi.Float, forest.share, base + i, going) for i in range(4)]
        left = mi.Float64(s[0] + s[2])
        pick_right = x >= left
        x = dr.select(pick_right, (x - left) / dr.maximum(1.0 - left, 1e-300), x / dr.maximum(left, 1e-300))
        top_l, top_r = mi.Float64(s[0]) / dr.maximum(left, 1e-300), mi.Float64(s[1]) / dr.maximum(1.0 - left, 1e-300)
        top = dr.select(pick_right, top_r, top_l)
        pick_up = y >= top
        y = dr.select(pick_up, (y - top) / dr.maximum(1.0 - top, 1e-300), y / dr.maximum(top, 1e-300))
        slot = dr.select(pick_right, 1, 0) + dr.select(pick_up, 2, 0)
        share = dr.select(pick_right, dr.select(pick_up, s[3], s[1]), dr.select(pick_up, s[2], s[0]))
        half = size * 0.5
        lo_u = dr.select(going & pick_right, lo_u + half, lo_u)
        lo_v = dr.select(going & pick_up, lo_v + half, lo_v)
        size = dr.select(going, half, size)
        p = dr.select(going, p * 4.0 * share, p)
        nxt = dr.gather(mi.Int32, forest.child, base + mi.UInt32(slot), going)
        going &= nxt >= 0
        node = dr.select(going, mi.UInt32(nxt), node)
    # inside the final cell the remaining (x, y) are uniform; clamp for safety against rounding
    one_minus = float(np.nextafter(np.float32(1), np.float32(0)))
    x, y = dr.clip(x, 0.0, 1.0), dr.clip(y, 0.0, 1.0)
    u = dr.select(nonempty, mi.Float(lo_u + x * size), mi.Float(u2.x))
    v = dr.select(nonempty, mi.Float(lo_v + y * size), mi.Float(u2.y))
    uv = mi.Point2f(dr.clip(u, 0.0, one_minus), dr.clip(v, 0.0, one_minus))
    return uv, dr.select(active, dr.select(nonempty, p, 1.0) * INV_FOUR_PI, 0.0)
