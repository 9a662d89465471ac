# relMSE thresholds for ci.yaml: max(mean + max(3.0*std, 0.25*mean), 1.5*max) over 6 seeds (base seed 1000+), regenerate with `make thresholds`
cornell-glossy:
  df-l:
    mean: 0.05325905483751678
    seeds: 6
    std: 0.011259802097282607
    threshold: 0.09629165749276217
  df-l-nc:
    mean: 0.04995069777842245
    seeds: 6
    std: 0.015843081111347187
    threshold: 0.10714685690965525
  df-n:
    mean: 0.0527505573553596
    seeds: 6
    std: 0.01960151089130674
    threshold: 0.11904249331975195
  ppg:
    mean: 0.040867287106502795
    seeds: 6
    std: 0.005301904496734806
    threshold: 0.07014471780527394
  pt:
    mean: 0.02635140527656431
    seeds: 6
    std: 0.003714386892331994
    threshold: 0.04899177876498656
  vapg:
    mean: 0.048086978333347054
    seeds: 6
    std: 0.01943379491721565
    threshold: 0.12387019651511741
door:
  df-l:
    mean: 0.961104085634335
    seeds: 6
    std: 0.3492083537292724
    threshold: 2.3573699292701624
  df-l-nc:
    mean: 1.1877082826201832
    seeds: 6
    std: 0.5616641170258416
    threshold: 3.36917247001639
  df-n:
    mean: 0.7823030460269954
    seeds: 6
    std: 0.327776263499386
    threshold: 1.9618150352198542
  ppg:
    mean: 0.5279560549611388
    seeds: 6
    std: 0.11006734908120111
    threshold: 0.9897516791016554
  pt:
    mean: 0.28690796118792444
    seeds: 6
    std: 0.03458968630854463
    threshold: 0.5023504456800086
  vapg:
    mean: 0.678878332648805
    seeds: 6
    std: 0.2129211214986621
    threshold: 1.4717644395227036
furnace:
  df-l:
    mean: 0.0012835074496677233
    seeds: 6
    std: 0.00012407962410535705
    threshold: 0.0022344292963729796
  df-l-nc:
    mean: 0.0013687639696967398
    seeds: 6
    std: 0.00011251170339832078
    threshold: 0.002318660928301157
  df-n:
    mean: 0.0014119478412299611
    seeds: 6
    std: 0.00015721617240212568
    threshold: 0.0025091174347620796
  ppg:
    mean: 0.0014263408301420791
    seeds: 6
    std: 7.47353515364185e-05
    threshold: 0.0022702869376211485
  pt:
    mean: 0.0003431098646165629
    seeds: 6
    std: 1.5437158840642535e-05
    threshold: 0.0005476153830133925
  vapg:
    mean: 0.001312901484774241
    seeds: 6
    std: 5.605232636165827e-05
    threshold: 0.0020930485767419755
