# Does VAPG overtake PT with more samples? relMSE against the spp budget for PT, PPG and VAPG on door in
# the DF protocol (6 events, no NEE/RR, BSDF fraction 0.3), one run per budget and seed (every budget
# trains on its own first 33 %), 3 seeds:
#   python -m harness curve configs/vapg-spp.yaml --spp 64 128 256 512 1024 2048 4096
# writes results/vapg-spp-curve/{curve.md,curve.csv,plots/door_curve.png} and one experiment folder per budget.
name: vapg-spp
preset: paper
scenes: [door]
methods: [pt, ppg, vapg]
budget: {spp: 256}         # replaced by each --spp budget
spp_per_pass: 4
runs: 3
metrics:
  reference_spp: 65536     # the door tables' reference (floor 0.0002 relMSE)
