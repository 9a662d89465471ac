name: fig4-pair
scenes:
- door
methods:
- label: pt
  method: pt
  config: {}
- label: nis-pq-oneblob
  method: nis
  config:
    preset: cpu
    coupling: pq
    blob_bins: 32
    bsdf_fraction: 0.3
- label: df-l-nc-oneblob
  method: df-l-nc
  config:
    inputs: one-blob
    blob_bins: 32
- label: df-l-nc
  method: df-l-nc
  config: {}
budget_kind: spp
budget: 256
training_fraction: 0.33
runs: 3
base_seed: 0
width: null
height: null
scale: 1.0
spp_per_pass: 4
tracer:
  max_scattering_events: 6
  nee: false
  russian_roulette: false
method_defaults:
  bsdf_fraction: 0.3
reference_spp: 65536
checkpoints_spp:
- 32
- 64
- 128
- 256
checkpoints_seconds: []
references: {}
save_snapshots: false
variant: null
source: /work/main/configs/fig4-pair.yaml
executor:
  type: local
probes: []
probe_view: true
probe_spp: 64
