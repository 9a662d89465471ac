"""Experiments: configs, cells and sweeps, under one schedule, one timer and one budget rule.

``config`` reads and checks a YAML experiment; ``seeds`` derives every run's randomness from its seed;
``budget`` plans passes under an spp or a time budget; ``cell`` runs one (scene, method, seed) through
warm-up, training, freeze and rendering; ``resources`` accounts for memory and compiled kernels;
``store`` keeps finished cells on disk (atomic, resumable); ``sweep`` runs every cell of an experiment
locally or through ``ray_executor``; ``reference`` renders and caches the reference images.
"""
