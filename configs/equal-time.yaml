# make reproduce, part 2: the same scenes and methods at equal time (training included in the budget).
name: equal-time
preset: practical
scenes: [cornell-box, cornell-glossy, door, door-diffuse, corridor, sky-window, furnace]
methods: all               # every registered method (methods/__init__.py); {all: true, except: [...]} to skip some
budget: {seconds: 20}
spp_per_pass: 16
runs: 3
metrics:
  reference_spp: 8192
  checkpoints_seconds: [1, 2, 5, 10, 20]
