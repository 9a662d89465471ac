# The DF supplement's Table 6 control: the door's geometry with every BSDF diffuse, where product
# sampling cannot matter and a guide helps through its spatial and directional structure alone. Every
# method at equal time (60 s per cell, 30 % training), DF protocol (6 events, no NEE/RR, BSDF fraction
# 0.3), 3 seeds. Differs from the paper: our door-diffuse scene (scenes/door.py), budget and resolution.
#   python -m harness publish --only door-diffuse
name: door-diffuse
preset: paper
scenes: [door-diffuse]
methods: all
budget: {seconds: 60}
spp_per_pass: 16
runs: 3
metrics:
  reference_spp: 65536
