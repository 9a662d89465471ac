# The door-scene table at equal time: 60 s per cell on the machine that runs it, training included
# (30 % of it), every method, practical preset, 5 seeds. Costs are this device's: the table says which.
#   python -m harness run configs/door-time.yaml
# DF protocol: add --set preset=paper --set runs=5 --set name=door-time-paper
name: door-time
preset: practical
scenes: [door]
methods: all               # every registered method (methods/__init__.py); {all: true, except: [...]} to skip some
budget: {seconds: 60}
spp_per_pass: 16
runs: 5
metrics:
  reference_spp: 65536
