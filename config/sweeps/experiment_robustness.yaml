# Study (a) of issue 12: the paper's experiment (config/paper_experiment.yaml) on 200 true
# arms that are not the nominal model. Mass, stiffness, damping and the chambers' effective
# area are each +-20 % (uniform), the regulator lag 30-60 ms and the mocap latency 0-8 ms;
# the controllers keep the nominal model of the file. Every sample also gets its own noise
# seed (mocap noise and drops, regulator noise), the same for all four controllers.
#
#   soft-dosmc sweep --scenario config/sweeps/experiment_robustness.yaml --out runs/sweep_robustness
sweep:
  scenario: ../paper_experiment.yaml
  samples: 200
  seed: 12
  controllers: ["dosmc", "dosmc_nosat", "gc_pid", "ismc"]
  vary:
    sim_plant_node.plant.scale.mass: "rel(0.2)"
    sim_plant_node.plant.scale.stiffness: "rel(0.2)"
    sim_plant_node.plant.scale.damping: "rel(0.2)"
    sim_plant_node.plant.scale.chamber_area: "rel(0.2)"
    sim_plant_node.plant.regulator.time_constant_s: "uniform(0.03, 0.06)"
    sim_plant_node.plant.mocap.latency_s: "uniform(0.0, 0.008)"
