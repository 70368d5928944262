# spiral_avoid parameters, ROS 2 layout (node_name: ros__parameters:). Paper values are Table II of
# McFadyen, Durand-Petiteville, Mejias, "Decision Strategies for Automated Visual Collision Avoidance".
# The same file is loaded, unchanged, by the nodes, the in-process simulator and the Monte Carlo
# campaign (spiral_avoid.core.params). SI units and radians throughout.
/**:
  ros__parameters:
    control_period_s: 0.025        # T_s = 1/40 s, VPC rate 40 Hz
    image_period_s: 0.1            # T_i = 1/10 s (Table II prints "T_c" twice; the text says T_i > T_s)
    forward_speed_mps: 0.1         # v, as printed in Table II
    mass_kg: 0.66                  # open in the paper: chosen so hover thrust m*g = 6.47 N lies inside [6, 7] N
    gravity_mps2: 9.81
    yaw_rate_lag_per_s: 5.89       # eq. (23)
    # The expected uncertainties of Table II, one value each for the whole graph: feature_ingest fuses with
    # measurement noise std vs_s and decides to be ready at decision-rate std vs_sdot; avoidance_decision's
    # threshold is eta = vs_s * vs_sdot (Algorithms 1-2). The simulated camera's own noise is
    # quadrotor_sim.camera_feature_noise_std_rad (the world, which need not match the assumption).
    feature_bound_rad: 0.04        # vs_s (Table II prints N(0, vs I2); read as the standard deviation of q_s)
    rate_bound_radps: 0.04         # vs_sdot (12 frames, 1.1 s, to a rate std this low at the defaults)

feature_ingest:
  ros__parameters:
    rate_process_noise: 0.05       # open in the paper: white-acceleration PSD of the feature-rate filter, rad^2/s^3
    max_frame_gap_s: 1.0           # open: a gap longer than this restarts the rate filter
    min_frames_for_rate: 5         # open: frames before the rate estimate is trusted (0.4 s at 10 Hz)
    decision_process_noise: 0.001  # open: PSD of the slow filter whose rates feed Algorithms 1-2 (steady rate std 0.029 rad/s)
    size_noise_std: 0.05           # open: std of ln(angular size) per frame, the camera's relative size noise
    size_process_noise: 0.001      # open: PSD of the expansion-rate filter on ln(angular size), 1/s^3

avoidance_decision:
  ros__parameters:
    sigma_offset_rad: 0.610865238  # sigma_o* = 35 deg (Algorithm 1)
    head_on_half_angle_rad: 0.174532925  # open: |gamma| below 10 deg in D counts as head-on, CAR 162(2)
    # Overtaking (CAR 162(3)): the paper assumes "a qualitative measure of the rate of change of object size".
    overtaking_cue: truth          # in-process runs (campaign, demo): truth = the sim's ground truth at k_d, image = the
                                   # cue from the image (spiral_avoid.core.image_cue); the node graph has no ground truth
                                   # and always uses the image cue (offline replay: --overtaking auto)
    overtaking_override: false     # true: decide with the manual value below instead of any cue (launcher/replay --overtaking)
    overtaking: false              # the manual overtaking value, used only when overtaking_override is true; read at k_d
    nominal_intruder_size_m: 0.5   # open: the image cue's only prior (= the sim's intruder_size_m). It scales the range that
                                   # turns the image rates into the intruder's direction of flight; the closing part
                                   # (expansion rate > 0) is scale-free, and nothing else (control: r*) uses it
    overtaking_expansion_sigmas: 2.0  # open: closing needs d ln(size)/dt above 2 std of its estimate (SizeEstimate.growing)

vpc_controller:
  ros__parameters:
    horizon: 10                    # N
    q_weights: [1.0, 1.0]          # Q = I2
    r_weights: [1.0e-8, 1.0e-8]    # R = 1e-8 I2
    p_weights: [2.0, 2.0]          # P = 2 I2
    reference_range_m: 2.0         # r*
    thrust_min_n: 6.0              # u bounds (the extracted table swaps min/max)
    thrust_max_n: 7.0
    yaw_rate_cmd_max_radps: 0.174532925   # |Omega| <= 10 deg/s
    sigma_min_rad: 0.349065850     # 20 deg: away from the pole where eq. (25) is singular
    sigma_max_rad: 2.792526803     # 160 deg
    vertical_speed_max_mps: 1.0    # |z_dot| <= 1 m/s
    heading_max_rad: 6.283185307   # |psi| <= 2 pi
    yaw_rate_max_radps: 0.174532925       # |omega| <= 10 deg/s
    max_sqp_iterations: 10         # open: SQP iteration cap per control period

resolution_supervisor:
  ros__parameters:
    lambda: 0.1                    # eq. (32) heading weight
    epsilon: 0.15                  # stopping threshold on J_psi*
    vertical_rate_gain_per_s: 2.0  # open: regular control F = m (g + kp z_dot + ki int z_dot), clamped to [6, 7] N
    vertical_rate_integral_gain_per_s2: 1.0  # open: ki; with kp = 2 the altitude loop is critically damped at 1 1/s
    heading_gain_per_s: 1.0        # open: regular control Omega = -k (psi - psi_hold), clamped to 10 deg/s
    # Guarded mode (spiral_avoid.core.guard), open: beyond the paper. In-process only (campaign, demo, replay): the
    # resolution_supervisor node refuses guard_enabled: true. false = the paper's (34)-(36), bit for bit.
    guard_enabled: false           # open: beyond the paper. hold the stop on a collision course, re-decide when one persists
    guard_miss_sizes: 2.0          # open: beyond the paper. collision course: predicted miss <= 2 intruder sizes (range-free:
                                   # sin(atan(LOS rate / expansion rate)) / apparent size); 2 x 0.5 m = 4 collision radii
    guard_expansion_sigmas: 3.0    # open: beyond the paper. growing size: d ln(size)/dt > 3 x its std (2 gave false courses
                                   # from slow, close intruders; SizeEstimate.growing uses 2)
    guard_confirm_sigmas: 1.0      # open: beyond the paper. confirmed only if the miss with LOS rate + 1 std, expansion - 1 std is too
    guard_window_s: 3.0            # open: beyond the paper. world-frame LOS rates fitted over this window (slope std 0.008 rad/s)
    guard_confirm_s: 0.3           # open: beyond the paper. a collision course must hold this long (3 frames) to re-decide
    guard_settle_s: 3.0            # open: beyond the paper. a decision's spiral has this long before a persisting course re-decides
    guard_max_redecisions: 2       # open: beyond the paper. re-decisions per encounter at most
    guard_avoiding_action: redecide  # open: beyond the paper. a confirmed course while avoiding: redecide | regular | none
    guard_hold_vertical_speed_mps: 0.2  # open: beyond the paper. hold a stop only while |z_dot| <= 0.2 m/s (else the course is
                                   # partly the spiral's own climb or descent, which regular control stops)
    guard_receding_stop_s: 1.0     # open: beyond the paper. stop avoiding once the apparent size has shrunk with confidence this long

# In-process / SITL-style simulator: the plant of section V.A, the camera and the encounter generator
# (spiral_avoid.sim). The common /** keys (T_s, T_i, v, mass, g, yaw-rate lag) apply here too.
quadrotor_sim:
  ros__parameters:
    # --- plant (spiral_avoid.sim.plant) ---
    substep_rate_hz: 400.0         # open: integration rate, 10 substeps per T_s (exact lags, semi-implicit Euler)
    thrust_delay_s: 0.04           # open ("experimentally derived delay terms" [42]): 40 ms offboard link + ESC latency, quantised to 1/substep_rate
    yaw_rate_cmd_delay_s: 0.04     # open: same 40 ms transport delay on the yaw-rate command
    motor_time_constant_s: 0.02    # open: first-order motor/thrust lag of a sub-kg quadrotor (0 = none)
    attitude_time_constant_s: 0.1  # open: first-order roll/pitch response of the autopilot's attitude loop
    velocity_kp_per_s: 2.8         # open: forward/lateral PI (the paper's LQRI); with tau_att 0.1 s places poles at -2, -2, -6 1/s
    velocity_ki_per_s2: 2.4        # open: integral gain of the same loop; rejects the wind drag
    max_tilt_rad: 0.349065850      # open: 20 deg roll/pitch command limit
    horizontal_drag_per_s: 0.3     # open: linear rotor drag / mass, typical 0.1-0.5 1/s for small quadrotors
    vertical_drag_per_s: 0.15      # open: vertical linear drag / mass (not in the VPC model, eq. 22)
    max_thrust_n: 13.0             # open: physical thrust limit, about 2x hover (the VPC bounds F to [6, 7] N anyway)
    turbulence_enabled: true
    turbulence_scale: 0.1          # open: w_g ~ N(0, I3) rad/s (Table II) drawn per T_s and multiplied by this; at 1.0 the 1 rad/s
                                   # yaw disturbance dwarfs the 10 deg/s (0.175 rad/s) yaw authority; 0.1 gives ~0.03 rad/s yaw-rate std
    wind_enabled: true
    wind_std_mps: 0.25             # w_a ~ N(0, 0.25 I3) m/s, read as the std per axis (Table II units are not squared); once per encounter
    actuation_noise_enabled: true
    actuation_noise_std: [0.02, 0.02]  # q_c on [F (N), Omega (rad/s)], 0.02 read as the std (Table II swaps the units of q_c and q_s), drawn per T_s
    # --- camera (spiral_avoid.sim.camera) ---
    camera_feature_noise_std_rad: 0.04  # q_s: std 0.04 rad on sigma and gamma (vs_s), added in the camera frame
    feature_noise_enabled: true
    camera_mount_rpy_rad: [0.0, 0.0, 0.0]  # open: camera frame = body frame (FRD); mount translation neglected (eq. 16)
    intruder_size_m: 0.5           # open: the intruder's physical size, the diameter of the 0.25 m collision sphere
    camera_size_noise_std: 0.05    # open: relative (log-normal) noise on the apparent angular size, about a pixel at 20 px
    # --- encounters (spiral_avoid.sim.encounters) ---
    encounter_model: level         # reading of Section III.B/V.A: level intruders, t_cpa and r0 drawn, velocity implied and
                                   # bounded (level-speed: speed and heading drawn, r0 derived; per-axis-3d: the stress mix)
    t_cpa_min_s: 5.0               # t_cpa ~ U[5, 55] s (Table II)
    t_cpa_max_s: 55.0
    r0_min_m: 0.3                  # r0 ~ U[0.3, 40] m: Table II says [0, 40]; below the 0.25 m collision radius an encounter
    r0_max_m: 40.0                 # starts collided, so 0.3 m is the smallest start outside it
    intruder_speed_max_mps: 0.5    # |v_t| <= 0.5 m/s: Table II's v_t in [-0.5, 0.5] along a fixed heading (level flight)
    miss_distance_min_m: 0.5       # open: non-collision miss ~ U[0.5, 2.5] m perpendicular to the relative velocity;
    miss_distance_max_m: 2.5       # 0.5 = 2x the 0.25 m collision radius, 2.5 just beyond r* = 2 m so it is still a conflict
    duration_margin_s: 15.0        # open: each run lasts t_cpa + 15 s so the stopping criterion can fire after the CPA
    own_initial_position_ned_m: [0.0, 0.0, -10.0]  # open: start 10 m above the NED origin (no ground model)
    own_initial_heading_rad: 0.0   # open: start heading north; the geometry is relative, so this loses no generality
