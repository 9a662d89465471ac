# The DF supplement's Table 1, the radiance-cache ablation: DF-L with its cache against DF-L-NC
# (the same network without it) and DF-N, PT as the baseline, at equal time (60 s per cell, 30 %
# training), DF protocol (6 events, no NEE/RR, BSDF fraction 0.3), 3 seeds. Differs from the paper:
# door and corridor only (the built-in scenes closest to its set), our budget and resolution.
#   python -m harness publish --only df-cache-ablation
name: df-cache-ablation
preset: paper
scenes: [door, corridor]
methods: [pt, df-l, df-n, df-l-nc]
budget: {seconds: 60}
spp_per_pass: 16
runs: 3
metrics:
  reference_spp: 65536
