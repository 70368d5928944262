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

feature_ingest:
  ros__parameters:
    feature_noise_std_rad: 0.04    # vs_s read as the standard deviation of q_s (Table II prints N(0, vs I2))
    rate_process_noise: 0.05       # open in the paper: white-acceleration PSD of the feature-rate filter, rad^2/s^3
    max_frame_gap_s: 1.0           # open: a gap longer than this restarts the rate filter
    min_frames_for_rate: 5         # open: frames before the rate estimate is trusted (0.4 s at 10 Hz)

avoidance_decision:
  ros__parameters:
    feature_bound_rad: 0.04        # vs_s
    rate_bound_radps: 0.04         # vs_sdot; eta = vs_s * vs_sdot
    sigma_offset_rad: 0.610865238  # sigma_o* = 35 deg (Algorithm 1)
    head_on_half_angle_rad: 0.174532925  # open: |gamma| below 10 deg in D counts as head-on, CAR 162(2)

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
    vertical_rate_gain_per_s: 2.0  # open: regular control F = m (g + k z_dot), clamped to the thrust bounds
