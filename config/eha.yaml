# eha_joint default parameters: the 1 kHz design, for the ROS nodes and `eha sim`.
#
# The paper's gains (config/paper.yaml) need ~50 kHz: at 1 kHz with a sample of transport
# delay their sampled loop has |z| ~ 1.32.  This file keeps the paper's structure — flatness
# desired pressure (9), load-torque observer (18), the linearising division of (11) by
# gamma kv sqrt(Ps - sgn(u) x3) with the previous sample's sgn(u) (Remark 2) — and replaces the
# continuous feedback by one placed on the exact ZOH model (design: discrete):
#   * the rigid-body pole at z = e^{-pole_real T} (20 rad/s),
#   * the 914 Hz hydraulic pair left at the model's own open-loop poles (keep_mode: true),
#     so a +-20 % error in alpha, gamma or m cannot make the feedback push it out,
#   * one sample of delay compensated by predicting the state over the command in flight
#     (delay_comp: 1) and a reference lead of that sample, the feed-forward averaged over
#     the hold interval,
#   * the valve-flow gain theta (plant gamma kv sqrt(Ps - sgn(u) x3) over the model's)
#     estimated on line (flow_adapt: true, eha_control/flow_adapt.py) and divided out of the
#     current: with the plant's gamma x0.8 / x1.2 or Ps = 7 MPa the 20 % flow error would
#     otherwise be a 20 % velocity error, 0.5-0.8 mm RMS through the 20 rad/s position loop,
#   * no resonance band (issue 14): theta from the position increment (exact over the hold
#     interval, so a plant mode near 1 kHz cannot bias it), the observer's pressure corrected
#     for the hold-interval ringing, and a 600 rad/s low-pass on the state feedback so that
#     it cannot undamp the aliased mode of a plant whose stiffness is off the model's.
# `eha check config/eha.yaml --rate 1000 --delay 1` verifies the sampled loop.
/**:
  ros__parameters:
    rate_hz: 1000.0
    joint_name: eha_joint

eha_sim:
  ros__parameters:
    # the plant: the paper's EHA (SI units)
    m: 0.5              # kg
    A: 5.058e-4         # m^2
    k: 0.0              # N/m
    b: 0.0              # N s/m
    alpha: 3.2569e+10   # Pa/m
    beta: 2.1456        # 1/s
    gamma: 7.1693e+9    # Pa^0.5/(m s)
    kv: 1.3333e-2       # m/A  (paper: 1.3333e-5 m/mA)
    Ps: 1.0e+7          # Pa   (not given in the paper; assumed)
    d: 62.8319          # rad/m
    mL: 98.0            # N
    load_case: 1        # 1: constant mL; 2: mL (1 + sin(2 pi 3 t))
    mL_mod_freq_hz: 3.0
    noise: true         # section 4: sigma = 0.035 % of 0.1 m, 0.15 % of 10 MPa
    seed: 0
    position_range: 0.1
    pressure_range: 1.0e+7
    position_noise_frac: 0.00035
    pressure_noise_frac: 0.0015
    velocity_noise_std: 0.0
    max_step: 1.0e-4    # s, largest plant integration step (ETDRK2; see test_convergence)
    i_max: 0.05         # A
    # the live loop: 5 samples per message, each answered with a 16-sample horizon of
    # currents from 4 samples after the message's newest (docs/control.md, docs/performance.md)
    samples_per_message: 5
    command_delay: 4    # samples: the deadline of a command
    stroke: 0.05        # m, end stops

eha_controller:
  ros__parameters:
    # the controller's model of the plant (kept separate: a real actuator never matches it)
    m: 0.5
    A: 5.058e-4
    k: 0.0
    b: 0.0
    alpha: 3.2569e+10
    beta: 2.1456
    gamma: 7.1693e+9
    kv: 1.3333e-2
    Ps: 1.0e+7
    d: 62.8319
    design: discrete
    pole_real: 20.0     # rad/s, rigid-body pole
    keep_mode: true
    pole_wn: 5740.0     # unused with keep_mode
    pole_zeta: 0.0002   # unused with keep_mode
    K1: 200.0           # cascade design only
    K2: 3000.0
    K3: 10000.0
    observer: true
    Ka: 30000.0
    mu: 1
    mL_init: 0.0
    sign_mode: previous
    delay_comp: 4       # = eha_sim.command_delay
    horizon: 16         # currents per command
    lead_s: 0.0
    i_max: 0.05
    flow_adapt: true         # estimate the valve-flow gain theta (issue 7, part 3)
    flow_adapt_rate: 1.0     # 1/s, least-squares forgetting while moving
    flow_adapt_filter: 20.0  # rad/s, regression filter 1/(s + lambda)
    flow_adapt_leak: 0.1     # 1/s, leakage to theta = 1 when standing still
    flow_adapt_regression: position  # issue 14: exact position-increment regression
    observer_hold_correction: true   # issue 14: observer fed x3 - kappa x1d'' (hold ringing)
    feedback_filter: 600.0           # rad/s, issue 14: low-pass on K (x - xd)

eha_reference:
  ros__parameters:
    profile: sine       # sine | step | constant
    amplitude: 0.015
    frequency_hz: 1.0
    rise_rate: 10.0
    step_height: 0.01
    step_time: 0.2
    step_duration: 0.3
    position: 0.0
    preview: 64
