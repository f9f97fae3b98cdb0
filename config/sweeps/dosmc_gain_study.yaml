# Study (b) of issue 12: DOSMC's reaching gain kappa1 (both coordinates set to the grid
# value) against the observer scale c on the paper's experiment (nominal plant). The observer
# (4) is homogeneous: c multiplies the file's k1 by sqrt(c) and k2 by c (the file's gains are
# already the paper's scaled by 1000, README "Scenarios"; the observer caps k2 at 1e4, so
# c <= 1.78). kappa1 spans three decades (loggrid: 4, 16, ..., 4096), from a loop that never
# saturates to one whose pressures sit at their limits most of the time (from about 1000 on
# here). 6 x 5 grid points, 2 noise seeds each; the table and gain_grid.png show where DOSMC
# settles fastest (5 % band) and how often its inputs saturate.
#
#   soft-dosmc sweep --scenario config/sweeps/dosmc_gain_study.yaml --out runs/sweep_gains
sweep:
  scenario: ../paper_experiment.yaml
  samples: 2
  seed: 3
  controllers: ["dosmc"]
  vary:
    controller_node.dosmc.kappa1: "loggrid(4.0, 4096.0, 6)"
    observer_node.observer.scale: "grid(0.1, 1.7, 5)"
