# make reproduce: PT on the built-in scenes, scored against native-path references.
# Later issues add the guiding methods and the equal-time sweep (configs/ grows with them).
name: reproduce-pt
scenes: [cornell-box, cornell-glossy, furnace]
methods: [pt]
width: 128
height: 128
spp: 64
spp_per_pass: 16
runs: 3
reference_spp: 4096
tracer:
  max_scattering_events: 6   # = Mitsuba max_depth 7
  nee: true
  russian_roulette: true
