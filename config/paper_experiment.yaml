# The paper's experiment (section V), simulated: two inextensible PCC segments of 110 mm and
# 108 g hanging down; segment 1 is passive, segment 2 has four chambers; the controllers see
# only segment 2 (a 2-DoF model) and treat segment 1 as an uncertainty. 100 Hz, 16 s,
# reference [-0.3, -0.3] then [0.2, 0.2] from 8 s. Gains are the paper's.
#
# The ONE number changed from the paper, and why: the chamber area. With the CAD area
# A_k = 210 mm^2, chamber radius 13.5 mm and d = 1 the chambers make at most
# 0.0135 * 210e-6 * 0.45e5 = 0.13 N m (0.16 N m at 0.55 bar), but holding q = -0.3 against the
# identified K = 1.2544 needs 0.38 N m: the published reference would be unreachable
# (facts.md section 1). We use an effective area of 840 mm^2 (4x), which leaves 25 % margin
# on the weaker (0.45 bar) pair; K, D, lengths, masses, pressure limits and gains are kept.
#
# A second, documented deviation: the observer gains. The paper reuses its simulation gains
# (k1 = 9.4, k2 = 5.6), which track a lumped disturbance of order 1 changing at under
# k2/2 = 2.8 per second. On this 2-DoF model the inertia is tiny (B ~ 7e-5 kg m^2 with d = 1),
# so the passive segment's coupling and the 30 ms regulator lag already make d ~ 1e2 rad/s^2;
# with the paper's gains DOSMC ends 0.1 off the reference (measured: q(16 s) = 0.32 for 0.2).
# The observer (4) is homogeneous: d scaled by c keeps its behaviour with k1 * sqrt(c),
# k2 * c. We use c = 1000: k1 = 9.4 sqrt(1000) = 297.3, k2 = 5.6 * 1000 = 5600.
#
# The reaching gain stays the paper's, kappa1 = diag(5.1, 4.7), and with it DOSMC settles in
# seconds, not the paper's 0.5 s (measured 7.04 / 2.51 s after the 0 s / 8 s steps, 5 % band):
# the issue 14 study (README, "Why the experiment settles in seconds") traced that to the
# 100 Hz hold against the arm's bending mode, wn h = 1.35. The rule that fixes it on principle,
# kappa1_i = 2 wn_i (wn_i = sqrt((B(0)^-1 K)_ii) of the controlled model), is the overlay
# config/overlays/paper_experiment_auto.yaml (kappa1: "auto"; 0.35 / 0.38 s, GC-PID and ISMC
# never settle); it is not the default so that this file keeps the paper's published gains.
#
# The true arm equals the nominal model here (plant.scale = 1): as in the paper, the
# uncertainty is the unmodelled passive segment, plus the regulator lag and the mocap noise,
# latency and dropped frames. circle_tracking.yaml adds parametric mismatch.
#
# Chambers are numbered as the paper's p1..p4 with the lab stack's pairing
# tau_y ~ (p2 - p1), tau_x ~ (p3 - p4): p1 at +90 deg, p2 at -90 deg, p3 at 180 deg, p4 at 0 deg.
/**:
  ros__parameters:
    scenario:
      name: "paper_experiment"
      duration_s: 16.0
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
      kind: "steps"
      coordinates: ["seg2_dx", "seg2_dy"]
      times_s: [0.0, 8.0]
      values: [-0.3, -0.3, 0.2, 0.2]

sim_plant_node:
  ros__parameters:
    plant:
      integrator: "semi_implicit_euler"
      internal_rate_hz: 1000.0
      disturbance: "none"
      scale:                        # true arm / nominal model
        mass: 1.0
        stiffness: 1.0
        damping: 1.0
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

# Hardware only (scripts/run_hardware.sh): valve channels of the four chambers p1..p4 on the
# Festo VTEM and the hard pressure ceiling the driver never exceeds (the scenario's limits).
vtem_driver_node:
  ros__parameters:
    vtem:
      valves: [0, 1, 2, 3]
      max_pressure_mbar: [550.0, 550.0, 450.0, 450.0]
