# The paper's simulation (section IV): 1 extensible segment of 1 m and 0.3 kg, hanging
# straight down at q = 0 (base rotated by pi about x), K = 1, D = 0.1 per coordinate,
# generalized forces boxed at |tau| <= [10 10 15], 25 s, three step targets at
# 0/10/20 s, and the paper's lumped uncertainty d(t) (acceleration level, with the extra
# offsets on t in [14, 20) s) added to qdd. All gains are the paper's. The paper specifies
# no cross-section, so the segments are line masses, and nothing about sensing: the arm is
# observed through noise-free 100 Hz motion capture, IK and the Kalman velocity estimator.
# The true arm equals the nominal model: the uncertainty is d(t), as in the paper.
# The paper states no loop rate for its simulation, and its baseline gains assume a fast
# one: at 100 Hz the GC-PID derivative term alone is past the discrete stability limit
# (Kd dt / B ~ 3 for B ~ 0.025 kg m^2), so this scenario runs the whole chain at 500 Hz.
/**:
  ros__parameters:
    scenario:
      name: "paper_sim_1seg"
      duration_s: 25.0
      rate_hz: 500.0
      seed: 1
      controlled_segments: ["seg1"]
      disturbance_window_s: [14.0, 20.0]
    arm:
      segments: ["seg1"]
      gravity_world_m_s2: [0.0, 0.0, -9.81]
      base:
        translation_m: [0.0, 0.0, 2.5]
        rotation_rpy_rad: [3.141592653589793, 0.0, 0.0]
      quadrature_points: 6
      seg1:
        length_m: 1.0
        reference_radius_m: 1.0
        mass_kg: 0.3
        cross_section_radius_m: 0.0
        extensible: true
        stiffness: [1.0, 1.0, 1.0]
        damping: [0.1, 0.1, 0.1]
        actuation: "direct"
        tau_max: [10.0, 10.0, 15.0]
        mocap:
          rigid_body: "seg1_tip"

ik_node:
  ros__parameters:
    mocap:
      frame_id: "world"            # poses in another frame are dropped (wrong_frame)
    velocity:
      kind: "kalman"
      nominal_dt: 0.002
      noise_std: 0.00001
      process_noise: 10000000.0

observer_node:
  ros__parameters:
    observer:
      k1: 9.4
      k2: 5.6
      mu: 1.0
      phi: 0.0
      substeps: 1

controller_node:
  ros__parameters:
    controller: "dosmc"
    dosmc:
      alpha: [2.6, 2.5, 2.3]
      beta: [1.9, 1.5, 1.5]
      nu: 0.55
      delta: 0.01
      kappa1: 5.4
      kappa2: [1.7, 1.3, 1.1]
      rho: 0.7
      k_zeta: 0.7
      hbar1: 3.0
      hbar2: 2.0
      sigma: 0.001
      phi: 0.0
    gc_pid:
      kp: 20.0
      kd: 7.5
      ki: 1.2
    ismc:
      k1: 3.0
      k2: 1.0
      eta: 0.01

pressure_node:
  ros__parameters:
    pressure:
      base_pressure_bar: 0.0

reference_node:
  ros__parameters:
    reference:
      kind: "steps"
      coordinates: ["seg1_dx", "seg1_dy", "seg1_dl"]
      times_s: [0.0, 10.0, 20.0]
      values: [2.0, 2.0, 1.0, 1.0, 1.0, 0.5, 0.0, 0.0, 0.0]

sim_plant_node:
  ros__parameters:
    plant:
      integrator: "semi_implicit_euler"
      internal_rate_hz: 1000.0
      disturbance: "paper"
      scale:
        mass: 1.0
        stiffness: 1.0
        damping: 1.0
        length: 1.0
      regulator:
        time_constant_s: 0.0
        rate_limit_bar_per_s: 0.0
        noise_std_pa: 0.0
        delay_steps: 0
      mocap:
        rate_hz: 500.0
        position_noise_m: 0.0
        rotation_noise_rad: 0.0
        latency_s: 0.0
        drop_probability: 0.0
