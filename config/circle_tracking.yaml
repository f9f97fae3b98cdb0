# Our own trajectory-tracking scenario: the experiment's arm (see paper_experiment.yaml for
# the chamber-area and observer-gain choices) tracks a circle of radius 0.15 in the
# (seg2_dx, seg2_dy) plane, period 4 s, ramped in over 1 s, for 12 s, while the true arm
# differs from the nominal model: 10 % heavier, 5 % softer, 30 % more damping.
/**:
  ros__parameters:
    scenario:
      name: "circle_tracking"
      duration_s: 12.0
      rate_hz: 100.0
      seed: 7
      controlled_segments: ["seg2"]
    arm:
      segments: ["seg1", "seg2"]
      gravity_world_m_s2: [0.0, 0.0, -9.81]
      base:
        translation_m: [0.0, 0.0, 0.5]
        rotation_rpy_rad: [3.141592653589793, 0.0, 0.0]
      quadrature_points: 6
      seg1:
        length_m: 0.11
        reference_radius_m: 1.0
        mass_kg: 0.108
        cross_section_radius_m: 0.02
        extensible: false
        stiffness: [1.4496, 1.4496]
        damping: [0.0043, 0.0043]
        actuation: "passive"
        mocap:
          rigid_body: "seg1_tip"
      seg2:
        length_m: 0.11
        reference_radius_m: 1.0
        mass_kg: 0.108
        cross_section_radius_m: 0.02
        extensible: false
        stiffness: [1.2544, 1.2544]
        damping: [0.0043, 0.0043]
        actuation: "chambers"
        chambers:
          count: 4
          radius_m: 0.0135
          azimuths_rad: [1.5707963267948966, -1.5707963267948966, 3.141592653589793, 0.0]
          area_m2: 0.00084
          p_max_bar: [0.55, 0.55, 0.45, 0.45]
        mocap:
          rigid_body: "seg2_tip"

ik_node:
  ros__parameters:
    mocap:
      frame_id: "world"            # poses in another frame are dropped (wrong_frame)
    velocity:
      kind: "kalman"
      nominal_dt: 0.01
      noise_std: 0.001
      process_noise: 100.0

observer_node:
  ros__parameters:
    observer:
      k1: 297.3
      k2: 5600.0
      mu: 1.0
      phi: 0.0
      substeps: 1

controller_node:
  ros__parameters:
    controller: "dosmc"
    dosmc:
      alpha: [8.9, 6.7]
      beta: [4.5, 4.8]
      nu: 0.55
      delta: 0.01
      kappa1: [5.1, 4.7]
      kappa2: [2.3, 3.0]
      rho: 0.7
      k_zeta: 0.7
      hbar1: 3.0
      hbar2: 2.0
      sigma: 0.001
      phi: 0.05
    gc_pid:
      kp: [0.88, 0.55]
      kd: [0.15, 0.12]
      ki: [0.9, 0.7]
    ismc:
      k1: 3.0
      k2: 4.5
      eta: 0.01

pressure_node:
  ros__parameters:
    pressure:
      base_pressure_bar: 0.0

reference_node:
  ros__parameters:
    reference:
      kind: "circle"
      coordinates: ["seg2_dx", "seg2_dy"]
      circle:
        plane: ["seg2_dx", "seg2_dy"]
        centre: [0.0, 0.0]
        radius: 0.15
        period_s: 4.0
        phase_rad: 0.0
        ramp_in_s: 1.0

sim_plant_node:
  ros__parameters:
    plant:
      integrator: "semi_implicit_euler"
      internal_rate_hz: 1000.0
      disturbance: "none"
      scale:                        # true arm / nominal model
        mass: 1.1
        stiffness: 0.95
        damping: 1.3
        length: 1.0
      regulator:
        time_constant_s: 0.03
        rate_limit_bar_per_s: 0.0
        noise_std_pa: 50.0
        delay_steps: 0
      mocap:
        rate_hz: 100.0
        position_noise_m: 0.0002
        rotation_noise_rad: 0.002
        latency_s: 0.004
        drop_probability: 0.01
