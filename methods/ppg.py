"""PPG: Practical Path Guiding (Müller, Gross, Novák, EGSR 2017), following the team spec
``shared/specs/ppg.md``; registry name ``ppg``.

The SD-tree: a spatial binary tree over the scene's bounding cube (:class:`STree`) whose leaves own
directional quadtrees (D-trees), all held in one flat *forest* (:class:`DTreeForest`, shared NumPy
pools). Reset, build, refinement and splatting run on the host between passes, vectorised by tree
level; lookups, pdfs and sampling run in Dr.Jit over the wavefront, so PPG guides from inside the
tracer's megakernel. Iterations of 1, 2, 4, ... training passes; the target is incident radiance
(RGB mean of Li, divided by the mixture pdf once), splatted with the stochastic spatial filter.

Left out so far (issue 5 continues): the variance-aware variant ``vapg``; the box spatial and box
directional filters; the learned BSDF-selection probability; PPG's own image combinations
(last iteration, inverse variance; the harness's equal-weight accumulation is used); the NEE
``kickstart`` mode (the tracer's ``record_target`` modes cover weighted/full/indirect); the
anti-firefly test on β·p (records carry Li, not β); the 32-records-per-path cap (paths are shorter).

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
        self.weight += np.bincount(tree[ok_w], weights=weight[ok_w], minlength=self.n_trees)
        ok_e = ok_w & np.isfinite(value) & (value > 0)
        node, slot, _ = self.locate(tree[ok_e], uv[ok_e])
        # bincount sums in float64 and is much faster than np.add.at
        self.sums += np.bincount(node * 4 + slot, weights=value[ok_e] * weight[ok_e],
                                 minlength=self.sums.size).reshape(-1, 4)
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
    """Warp a 2D sample through the trees (spec §5.5): returns (square point, solid-angle pdf).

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


# ---- spatial binary tree (spec §4) -------------------------------------------------------------------------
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
    """T_k = floor(c·sqrt(2^k·spp_per_pass/4)): a leaf splits when its iteration weight exceeds it (§4)."""
    return math.floor(c * math.sqrt(2 ** k * spp_per_pass / 4))


# ---- the guide -----------------------------------------------------------------------------------------------
from methods.base import ConfigError, Guide, GuideConfig, GuideVertex  # noqa: E402


@dataclass(frozen=True)
class PPGConfig(GuideConfig):
    """Defaults: the spec's practical preset (§2), with the filters not yet implemented marked."""
    spatial_threshold: float = 4000.0   # c: a leaf splits when its iteration weight > c·sqrt(2^k·spp/4)
    rho: float = 0.01                   # D-tree split share
    max_depth: int = MAX_DEPTH          # D-tree depth cap
    bsdf_fraction: float = 0.5          # alpha, fixed (the paper preset sets 0.3)
    spatial_filter: str = "stochastic"  # stochastic (box jitter of the record position) | nearest
    directional_filter: str = "nearest"  # nearest (box: not yet implemented)
    seed: int = 0                       # seeds the spatial-filter jitter

    def __post_init__(self):
        if not self.spatial_threshold > 0:
            raise ConfigError(f"spatial_threshold must be positive, got {self.spatial_threshold}")
        if not 0 < self.rho < 1:
            raise ConfigError(f"rho must be in (0, 1), got {self.rho}")
        if not 1 <= self.max_depth <= MAX_DEPTH:
            raise ConfigError(f"max_depth must be in [1, {MAX_DEPTH}], got {self.max_depth}")
        if not 0 < self.bsdf_fraction < 1:
            raise ConfigError(f"bsdf_fraction must be in (0, 1), got {self.bsdf_fraction}")
        if self.spatial_filter not in ("stochastic", "nearest"):
            raise ConfigError(f"spatial_filter must be stochastic or nearest, got '{self.spatial_filter}'")
        if self.directional_filter != "nearest":
            raise ConfigError(f"directional_filter must be nearest (box is not implemented yet), "
                              f"got '{self.directional_filter}'")


class PPG(Guide):
    """SD-tree guide: iterations of 1, 2, 4, ... training passes; after iteration k the building trees
    become the sampling trees, the S-tree refines with T_k and the building trees are reset.

    Deviation (harness schedule): training ends where the harness's training share ends, usually inside
    an iteration. The unfinished iteration's trees are adopted at ``end_training`` when it holds at least
    as many passes as the last finished one (their noise is then no worse), else discarded."""
    Config = PPGConfig
    name = "ppg"
    record_fields = frozenset({"p", "wo", "pdf", "Li"})

    def __init__(self, config=None, **overrides):
        super().__init__(config, **overrides)
        self.stree = None
        self.sampling = None
        self.building = None
        self.iteration = 0
        self.passes_in_iteration = 0
        self.passes_last_built = 0
        self.built = False
        self._device = None
        self._rng = np.random.default_rng(self.config.seed)
        self.stats = {"records": 0, "splatted": 0, "rejected": 0, "builds": 0}

    def prepare(self, scene, analysis=None) -> None:
        import mitsuba as mi
        box = scene.bbox()
        lo, hi = np.array([float(c) for c in box.min]), np.array([float(c) for c in box.max])
        if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
            import sys
            print("warning: ppg: scene bounds are not finite; guiding falls back to BSDF sampling", file=sys.stderr)
            lo, hi = np.zeros(3), np.ones(3)
        self.stree = STree.over_box(lo, hi)
        self.building = DTreeForest.single_node(1).reset(self.config.rho, self.config.max_depth)
        self.sampling = DTreeForest.single_node(1)
        self.sampling.build()
        self._upload(mi)

    # ---- training ----------------------------------------------------------------------------------------
    def update(self, records) -> dict:
        import drjit as dr
        import mitsuba as mi
        if records.size:
            r = records.numpy()
            # spec §6.2/§13: reject records with p <= 0 or non-finite/negative radiance (not even W counts)
            valid = (np.all(np.isfinite(r["Li"]), axis=1) & np.all(r["Li"] >= 0, axis=1)
                     & np.isfinite(r["pdf"]) & (r["pdf"] > 0))
            value = np.where(valid, r["Li"].mean(axis=1) / np.where(valid, r["pdf"], 1.0), 0.0)
            weight = valid.astype(np.float64)
            st = self._device[0]
            x = records.p
            if self.config.spatial_filter == "stochastic":  # jitter within the record's own leaf box
                _, size = device_stree_lookup(mi, dr, st, x, True, with_size=True)
                xi = mi.Vector3f(self._rng.random((3, records.size)).astype(np.float32))
                x = mi.Point3f(x + size * (xi - 0.5))
            tree = np.array(device_stree_lookup(mi, dr, st, x, True)).astype(np.int64)
            counts = self.building.splat_nearest(tree, dir_to_square_np(r["wo"].astype(np.float64)), value, weight)
            self.stats["records"] += int(records.size)
            self.stats["splatted"] += counts["splatted"]
            self.stats["rejected"] += counts["rejected"]
        self.passes_in_iteration += 1
        self._spp = records.spp or 1
        if self.passes_in_iteration >= 2 ** self.iteration:
            self._finish_iteration()
        return {"iteration": self.iteration, "leaves": int((self.stree.child[:, 0] < 0).sum())}

    def end_training(self) -> dict:
        if self.passes_in_iteration and self.passes_in_iteration >= self.passes_last_built:
            self._finish_iteration(start_next=False)
        return dict(self.stats)

    def _finish_iteration(self, start_next: bool = True) -> None:
        import mitsuba as mi
        self.building.build()
        self.sampling = self.building
        self.built = True
        self.stats["builds"] += 1
        self.passes_last_built = self.passes_in_iteration
        self.iteration += 1
        self.passes_in_iteration = 0
        if start_next:
            threshold = stree_threshold(self.config.spatial_threshold, self.iteration, self._spp)
            source, scale = self.stree.refine(self.sampling.weight, threshold)
            leaves = np.nonzero(self.stree.child[:, 0] < 0)[0]
            used = self.stree.leaf_tree[leaves]
            self.sampling = take_trees(self.sampling, source[used])
            self.sampling.weight = self.sampling.weight * scale[used]
            self.stree.leaf_tree[leaves] = np.arange(len(used), dtype=np.int32)
            self.building = self.sampling.reset(self.config.rho, self.config.max_depth)
        self._upload(mi)

    def _upload(self, mi) -> None:
        import drjit as dr
        self._device = (self.stree.to_device(mi), self.sampling.to_device(mi, dr))
        dr.eval(self._device[0]["axis"], self._device[0]["child"], self._device[0]["leaf_tree"],
                self._device[1].share, self._device[1].child, self._device[1].root, self._device[1].nonempty)
        # alpha as an evaluated array: a Python float would be baked into the kernel (and recompile)
        self._alpha = dr.opaque(mi.Float, self.config.bsdf_fraction if self.built else 1.0)

    # ---- guiding (pure Dr.Jit: runs inside the tracer's megakernel) --------------------------------------------
    def vertex(self, query, u2, wo_bsdf, wo_nee, active) -> GuideVertex:
        import drjit as dr
        import mitsuba as mi
        st, forest = self._device
        tree = device_stree_lookup(mi, dr, st, query.p, active)
        uv, pdf_wo = device_sample(mi, dr, forest, tree, u2, active)
        wo = square_to_dir(mi, dr, uv)
        pdf_bsdf = device_pdf(mi, dr, forest, tree, dir_to_square(mi, dr, wo_bsdf), active)
        pdf_nee = device_pdf(mi, dr, forest, tree, dir_to_square(mi, dr, wo_nee), active)
        return GuideVertex(alpha=self._alpha, wo=wo, pdf_wo=pdf_wo,
                           pdf_bsdf=pdf_bsdf, pdf_nee=pdf_nee)

    def bsdf_fraction(self, query, active):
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
