# relMSE thresholds for ci.yaml: max(mean + max(3.0*std, 0.25*mean), 1.5*max) over 6 seeds (base seed 1000+) x code paths default, native-off, one-thread, generic-isa (harness/checks/regress.py); code_path_spread: the largest ratio of one seed's relMSE between code paths. Regenerate with `make thresholds`
cornell-glossy:
  df-l:
    code_path_spread: 1.3381670864869166
    code_paths: 4
    max: 0.11008594486660157
    mean: 0.057631644116373004
    seeds: 6
    std: 0.020967224525509618
    threshold: 0.16512891729990237
  df-l-nc:
    code_path_spread: 1.0002950763817806
    code_paths: 4
    max: 0.06400739192498195
    mean: 0.050218097084112255
    seeds: 6
    std: 0.012443437060943228
    threshold: 0.09601108788747292
  df-n:
    code_path_spread: 1.20048678295096
    code_paths: 4
    max: 0.08805916880305105
    mean: 0.055098529929469585
    seeds: 6
    std: 0.02225638206483961
    threshold: 0.13208875320457658
  nis:
    code_path_spread: 1.0000010872373681
    code_paths: 4
    max: 0.08109945383073287
    mean: 0.052538196580689846
    seeds: 6
    std: 0.019837218215542837
    threshold: 0.12164918074609932
  npm:
    code_path_spread: 1.0007983117177306
    code_paths: 4
    max: 0.04841730230468735
    mean: 0.03447809896508506
    seeds: 6
    std: 0.009969922045239448
    threshold: 0.07262595345703102
  ppg:
    code_path_spread: 1.0000000260934911
    code_paths: 4
    max: 0.04676317316169756
    mean: 0.04081210834935362
    seeds: 6
    std: 0.004985051627027955
    threshold: 0.07014475974254634
  pt:
    code_path_spread: 1.0000000315770778
    code_paths: 4
    max: 0.03266121638552355
    mean: 0.02635136530552487
    seeds: 6
    std: 0.003463734724230493
    threshold: 0.048991824578285326
  vapg:
    code_path_spread: 1.0000000597059546
    code_paths: 4
    max: 0.0825798474095155
    mean: 0.0480869070774963
    seeds: 6
    std: 0.018122039143988588
    threshold: 0.12386977111427325
door:
  df-l:
    code_path_spread: 1.8692689375923968
    code_paths: 4
    max: 1.5121781697828978
    mean: 0.8007576605660138
    seeds: 6
    std: 0.3342299837700101
    threshold: 2.2682672546743468
  df-l-nc:
    code_path_spread: 1.0007660704729084
    code_paths: 4
    max: 2.2451159975211157
    mean: 1.163759790849684
    seeds: 6
    std: 0.5322963744624266
    threshold: 3.3676739962816735
  df-n:
    code_path_spread: 1.2607372841935802
    code_paths: 4
    max: 1.17336588514247
    mean: 0.7476599950983608
    seeds: 6
    std: 0.21564564094429087
    threshold: 1.760048827713705
  nis:
    code_path_spread: 1.000007777833387
    code_paths: 4
    max: 0.7225406929323999
    mean: 0.5868752730256933
    seeds: 6
    std: 0.1042487302035707
    threshold: 1.0838110393985998
  npm:
    code_path_spread: 1.0057918341946372
    code_paths: 4
    max: 0.5068315301038534
    mean: 0.42947290103818586
    seeds: 6
    std: 0.06342777035236578
    threshold: 0.7602472951557802
  ppg:
    code_path_spread: 1.0000000483769285
    code_paths: 4
    max: 0.659940991582577
    mean: 0.527112831095435
    seeds: 6
    std: 0.10204476136619922
    threshold: 0.9899114873738655
  pt:
    code_path_spread: 1.0000000192718679
    code_paths: 4
    max: 0.33489723029946517
    mean: 0.2869067830595418
    seeds: 6
    std: 0.03225382540055742
    threshold: 0.5023458454491978
  vapg:
    code_path_spread: 1.0000000496720114
    code_paths: 4
    max: 0.9811134235042344
    mean: 0.6788660016553282
    seeds: 6
    std: 0.1985342072463619
    threshold: 1.4716701352563515
furnace:
  df-l:
    code_path_spread: 1.0318413474807886
    code_paths: 4
    max: 0.0017899209648300186
    mean: 0.0016218681260245702
    seeds: 6
    std: 0.00010222034328471228
    threshold: 0.002684881447245028
  df-l-nc:
    code_path_spread: 1.0204419004347483
    code_paths: 4
    max: 0.0020651426042392184
    mean: 0.0016875418722669814
    seeds: 6
    std: 0.00018436131435972168
    threshold: 0.0030977139063588276
  df-n:
    code_path_spread: 1.0194842026591329
    code_paths: 4
    max: 0.0019759053520406163
    mean: 0.0018498453605188582
    seeds: 6
    std: 0.00011938134472766715
    threshold: 0.0029638580280609244
  nis:
    code_path_spread: 1.0000006142320277
    code_paths: 4
    max: 0.0020480893746733656
    mean: 0.0019656667060397866
    seeds: 6
    std: 7.710748457019038e-05
    threshold: 0.0030721340620100484
  npm:
    code_path_spread: 1.0111957059928218
    code_paths: 4
    max: 0.0007320114831490371
    mean: 0.0006482304965048845
    seeds: 6
    std: 4.323807522752002e-05
    threshold: 0.0010980172247235557
  ppg:
    code_path_spread: 1.0000000719491766
    code_paths: 4
    max: 0.0015135249132634042
    mean: 0.0014263408252895478
    seeds: 6
    std: 6.969116414295321e-05
    threshold: 0.002270287369895106
  pt:
    code_path_spread: 1.0000002009378945
    code_paths: 4
    max: 0.0003650767866251446
    mean: 0.00034310980951553026
    seeds: 6
    std: 1.4395198918988918e-05
    threshold: 0.000547615179937717
  vapg:
    code_path_spread: 1.0000001009326784
    code_paths: 4
    max: 0.0013953660224376102
    mean: 0.0013129015569943198
    seeds: 6
    std: 5.2269088350824226e-05
    threshold: 0.0020930490336564154
