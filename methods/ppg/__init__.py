"""PPG: Practical Path Guiding (Müller, Gross, Novák, EGSR 2017) and variance-aware PPG (Rath et al.
2020); registry names ``ppg`` and ``vapg`` (PPG with ``distribution: full``).

The SD-tree: a spatial binary tree over the scene's bounding cube (:class:`STree`) whose leaves own
directional quadtrees (D-trees), all held in one flat *forest* (:class:`DTreeForest`, shared NumPy
pools). Reset, build, refinement and splatting run on the host between passes, vectorised by tree
level (frontier expansion, no per-record Python loops); lookups, pdfs and sampling run in Dr.Jit over
the wavefront, so PPG guides from inside the tracer's megakernel. Iterations of 1, 2, 4, ... training
passes.

What a guided vertex costs: an S-tree lookup that starts at its cell of a 16^3 grid of the tree's
nodes at depth 12 (:meth:`STree.start_grid`; the first twelve levels are one gather), one D-tree
descent per lane when α is fixed (the tracer picks the strategy first: the guide's sample, or the
pdf at the BSDF's sample, :func:`device_sample_or_pdf`), and the pdf at the light direction only on
lanes with a light sample that can contribute.

Options (:class:`PPGConfig`):

* ``distribution``: ``radiance`` (PPG: RGB mean of L_i, divided by the mixture pdf once);
  ``simple`` ((mean(f·cos·L)·m)²) and ``full`` ((mean(acc·p/I_px)·m)², the default of ``vapg``), with
  the MIS compensation m = p_g/p (1 before the first build and in guide holes), the sqrt(s·4^-d) leaf
  transform at build, and I_px from the training passes' images (:meth:`Guide.observe_pass`): three
  rounds of a separable clamp-to-edge box sum with VAR's half-width rule, + 1e-3, 0.5 before the first
  estimate. The pixel estimate uses the accumulated image of all training passes so far (the GPU
  port's choice; the VAR code uses the last iteration only) and is refreshed after every iteration.
* vapg ablations (defaults = the published method): ``estimate_floor`` (1e-3), ``estimate_filter`` (``box`` | ``none``),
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

Deviations from the papers and their code, and why:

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
default). The optional S-tree memory cap (off by default in the PPG code).

vapg (variance-aware path guiding: the SD-tree learns sqrt of the pixel-relative second moment)
loses to PT at this machine's small budgets and resolutions and beats it, in the paper's order, at 4x
the pixels: a property of the method at few training paths per D-tree (each D-tree is a spike around
the one or two training paths that dominate its squared target), not a bug. The measurements, the
budget curve and the ablations are in ``docs/measurements.md`` ("vapg at small budgets").

Conventions: the square is the cylindrical equal-area map of the full sphere,
``u = (z + 1) / 2``, ``v = phi / (2 pi)``, so ``pdf_omega = pdf_square / (4 pi)``. A D-tree node has four
slots; slot ``i`` covers ``u >= 1/2`` when ``i & 1`` and ``v >= 1/2`` when ``i & 2``. Slot energies are
float64. A child index of -1 marks a leaf slot.

Layout: :mod:`.dtree` (the D-tree forest, its device pdf and sampling), :mod:`.stree` (the S-tree and
its device lookup), :mod:`.images` (vapg's pixel estimate, the image combinations), :mod:`.selection`
(the learned α) and :mod:`.guide` (:class:`PPGConfig`, :class:`PPG`). The direction <-> square maps
are the z-up maps of :mod:`methods.blocks.sphere`, re-exported here under PPG's names. Importing this
package imports Dr.Jit and Mitsuba only inside the functions that need them, and never PyTorch.
"""
from __future__ import annotations

from methods.blocks.sphere import dir_to_square_zup as dir_to_square, dir_to_square_zup_np as dir_to_square_np
from methods.blocks.sphere import square_to_dir_zup as square_to_dir, square_to_dir_zup_np as square_to_dir_np
from methods.ppg.dtree import (MAX_DEPTH, MAX_NODES, DeviceForest, DTreeForest, device_pdf, device_sample,
                               device_sample_or_pdf, take_trees)
from methods.ppg.guide import (COMBINATIONS, DIRECTIONAL_FILTERS, DISTRIBUTIONS, FIREFLY_BETA_PDF, NEE_MODES,
                               SELECTION_LOSSES, SELECTIONS, SPATIAL_FILTERS, PPG, PPGConfig)
from methods.ppg.images import (box_sum, combination_weights, iteration_variance, pixel_estimate,
                                pixel_filter_half_width)
from methods.ppg.selection import SelectionAdam
from methods.ppg.stree import STree, device_stree_lookup, stree_threshold

__all__ = [
    "PPG", "PPGConfig", "DISTRIBUTIONS", "SPATIAL_FILTERS", "DIRECTIONAL_FILTERS", "SELECTIONS", "SELECTION_LOSSES",
    "COMBINATIONS", "NEE_MODES", "FIREFLY_BETA_PDF",
    "DTreeForest", "DeviceForest", "device_pdf", "device_sample", "device_sample_or_pdf", "take_trees",
    "MAX_DEPTH", "MAX_NODES",
    "STree", "device_stree_lookup", "stree_threshold",
    "box_sum", "pixel_filter_half_width", "pixel_estimate", "iteration_variance", "combination_weights",
    "SelectionAdam",
    "dir_to_square", "dir_to_square_np", "square_to_dir", "square_to_dir_np",
]
