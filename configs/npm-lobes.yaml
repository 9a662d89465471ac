# The DF supplement's Table 5: NPM with 8, 16 and 32 lobes at equal time on door and corridor, DF
# protocol (6 events, no NEE/RR, BSDF fraction 0.3), 60 s per cell including training (30 %), 3 seeds.
# The table reports relMSE and the spp each reached (more lobes: a larger output layer and more
# mixture work per query, so fewer samples in the same time). Costs are this device's.
#   python -m harness run configs/npm-lobes.yaml
name: npm-lobes
preset: paper
scenes: [door, corridor]
methods:
  - {method: npm, label: npm-8, config: {lobes: 8}}
  - {method: npm, label: npm-16, config: {lobes: 16}}
  - {method: npm, label: npm-32, config: {lobes: 32}}
budget: {seconds: 60}
spp_per_pass: 16
runs: 3
metrics:
  reference_spp: 65536
