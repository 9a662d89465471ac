# The DF supplement's Fig. 4 pair: "equal expressiveness, less time?" NIS with piecewise-quadratic
# couplings against DF-L without the radiance cache, both fed NIS's encoding (a one-blob of 32 Gaussian
# bins of position, wi and the shading normal) and both with 3x64 bias-free/biased MLPs of width 64 (NIS:
# one per coupling layer, DF: the θ- and φ-nets), at equal spp, DF protocol (6 events, no NEE/RR, BSDF
# fraction 0.3 for both). The table's time column is the "less time?" half of the question.
#   python -m harness run configs/fig4-pair.yaml              (any scene: --set 'scenes=[corridor]')
name: fig4-pair
preset: paper
scenes: [door]
methods:
  - pt
  - {method: nis, label: nis-pq-oneblob, config: {preset: cpu, coupling: pq, blob_bins: 32, bsdf_fraction: 0.3}}
  - {method: df-l-nc, label: df-l-nc-oneblob, config: {inputs: one-blob, blob_bins: 32}}
  - {method: df-l-nc, label: df-l-nc}
budget: {spp: 256}
spp_per_pass: 4
runs: 3
metrics:
  reference_spp: 65536
  checkpoints_spp: [32, 64, 128, 256]
