# The door-scene table of issues 5 and 6: every guiding method against PT at equal spp, practical
# preset (NEE + MIS + RR), default resolution, 3 seeds. DF trains on the first 33 % of the spp.
#   python -m harness run configs/door.yaml
# DF protocol (6 events, no NEE/RR, BSDF fraction 0.3): add --set preset=paper
name: door
preset: practical
scenes: [door]
methods: [pt, ppg, vapg, df-n, df-l, df-l-nc]
budget: {spp: 256}
spp_per_pass: 4
runs: 3
metrics:
  reference_spp: 8192
  checkpoints_spp: [32, 64, 128, 256]
