# The door-scene table: every method against PT at equal spp, practical preset (NEE + MIS + RR),
# default resolution (192x108), 5 seeds. Guides train on the first 33 % of the spp.
#   python -m harness run configs/door.yaml
# DF protocol (6 events, no NEE/RR, BSDF fraction 0.3): add --set preset=paper --set runs=5 --set name=door-paper
# The reference (65536 spp, shared with door-time.yaml) keeps its own error (the floor printed under
# the table) below 10 % of the best method's relMSE at 60 s; at 8192 spp it was not.
name: door
preset: practical
scenes: [door]
methods: all               # every registered method (methods/__init__.py); {all: true, except: [...]} to skip some
budget: {spp: 256}
spp_per_pass: 4
runs: 5
metrics:
  reference_spp: 65536
  checkpoints_spp: [32, 64, 128, 256]
