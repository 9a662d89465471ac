# The door-scene table at equal time, 600 s per cell (training included, 30 % of it), in the DF paper's
# protocol (6 events, no NEE/RR, BSDF fraction 0.3), every method, 3 seeds: the README's headline at
# 600 s. Differs from the paper: our 192x108 door, our implementations, and the costs are this
# machine's (the table says which CPU).
#   python -m harness publish --only door-time-600
name: door-time-600
preset: paper
scenes: [door]
methods: all
budget: {seconds: 600}
spp_per_pass: 16
runs: 3
metrics:
  reference_spp: 65536
