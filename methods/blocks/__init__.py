"""Building blocks shared by guiding methods, none of them tied to one method.

* :mod:`methods.blocks.sphere`: the two equal-area maps between the sphere and the unit square that the
  methods use, in NumPy, Dr.Jit and PyTorch, each with its Jacobian;
* :mod:`methods.blocks.color`: luminance weightings, named for the standard they come from;
* :mod:`methods.blocks.density1d`: piecewise-constant and piecewise-linear 1-D densities on [0, 1]
  (pdf, CDF, exact inverse-CDF sampling), the factors of DF's factorised guide;
* :mod:`methods.blocks.encodings`: dense multi-resolution grid, spherical harmonics, OneBlob (the
  quartic-kernel one of tiny-cuda-nn and NIS's Gaussian one), triangle-wave and frequency encodings;
* :mod:`methods.blocks.mlp`: bias-free MLPs fed explicit constant-one padding (tiny-cuda-nn layout);
* :mod:`methods.blocks.training`: masked (sparse) Adam, the zero-started EMA and the guarded train step;
* :mod:`methods.blocks.batches`: batch plans (records of a pass -> optimizer steps);
* :mod:`methods.blocks.vmf`: von Mises–Fisher lobes and mixtures (pdf, sampling, closed-form product)
  in forms that hold at every concentration, NPM's distribution;
* :mod:`methods.blocks.torch_guide`: the tracer-facing half of a PyTorch guide (scene box, Dr.Jit <->
  torch, records to tensors with the unusable ones counted, memory accounting), DF's, NPM's and NIS's base.

Importing this package imports nothing heavy; the PyTorch modules import torch themselves, so a
Dr.Jit-only method never pulls it in.
"""
