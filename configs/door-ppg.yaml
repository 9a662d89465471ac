# Issue 5's closing table: PT, PPG and VAPG on door at equal spp (practical preset), 3 seeds.
name: door-ppg
preset: practical
scenes: [door]
methods: [pt, ppg, vapg]
budget: {spp: 256}
spp_per_pass: 4
runs: 3
metrics:
  reference_spp: 8192
  checkpoints_spp: [32, 64, 128, 256]
