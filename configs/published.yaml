# The published experiments: `python -m harness publish` (= make publish) runs each into
# results/published/<name>/ (resumable) and writes results/published/README.md and index.html.
# One config per experiment; an existing config is listed where it already is the experiment.
# {config: PATH, paper: TABLE}: the experiment also gets paper.md, beside that table of configs/paper/df-egsr2025.yaml.
# {curve: PATH, spp: [N, ...]}: a budget curve, the config run once per budget (as `harness curve` runs it).
experiments:
  - door.yaml                          # door, equal spp, practical preset, every method, 5 seeds
  - {config: published/door-paper.yaml, paper: veach-door-equal-spp}      # door, equal spp, paper preset, every method, 5 seeds
  - {config: published/door-time-120.yaml, paper: veach-door-equal-time}  # door, equal time 120 s, paper preset, 3 seeds
  - {config: published/door-time-600.yaml, paper: veach-door-equal-time}  # door, equal time 600 s, paper preset, 3 seeds
  - published/df-cache-ablation.yaml   # DF supplement Table 1: DF with and without the radiance cache
  - npm-lobes.yaml                     # DF supplement Table 5: NPM with 8, 16, 32 lobes
  - published/door-diffuse.yaml        # DF supplement Table 6: the all-diffuse door
  - fig4-pair.yaml                     # DF supplement Fig. 4: NIS against DF-L-NC, same encoding
  - {curve: vapg-spp.yaml, spp: [64, 128, 256, 512, 1024, 2048, 4096]}   # does VAPG overtake PT with more samples?
