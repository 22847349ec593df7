# Suh & Kim (2020), section 4: the paper's plant, gains and observer, for reproducing its
# figures offline at a fine sample rate (e.g. `eha sim --params config/paper.yaml --rate 50000`).
# These gains do NOT survive 1 kHz with a sample of delay: `eha check config/paper.yaml
# --rate 1000 --delay 1` reports a spectral radius > 1.  Use config/eha.yaml for the nodes.
#
# Every parameter of the schema is written out: the schema's defaults are the shipped 1 kHz
# design (config/eha.yaml), so a value left out here would silently be that design's, not
# the paper's (test_params_defaults.py checks that nothing is left out).
/**:
  ros__parameters:
    rate_hz: 1000.0
    joint_name: eha_joint

eha_sim:
  ros__parameters:
    m: 0.5              # kg
    A: 5.058e-4         # m^2
    k: 0.0              # N/m
    b: 0.0              # N s/m
    alpha: 3.2569e+10    # Pa/m
    beta: 2.1456        # 1/s
    gamma: 7.1693e+9     # Pa^0.5/(m s)
    kv: 1.3333e-2       # m/A  (paper: 1.3333e-5 m/mA)
    Ps: 1.0e+7           # Pa   (not given in the paper; assumed)
    d: 62.8319          # rad/m
    mL: 98.0            # N
    load_case: 1
    mL_mod_freq_hz: 3.0
    noise: true         # section 4: sigma = 0.035 % of 0.1 m, 0.15 % of 10 MPa
    seed: 0
    position_range: 0.1
    pressure_range: 1.0e+7
    position_noise_frac: 0.00035
    pressure_noise_frac: 0.0015
    velocity_noise_std: 0.0
    max_step: 1.0e-4    # s
    i_max: 0.05         # A
    command_delay: 1    # samples (the nodes; `eha sim --delay` sets the offline delay)
    samples_per_message: 1
    stroke: 0.05        # m, end stops

eha_controller:
  ros__parameters:
    m: 0.5
    A: 5.058e-4
    k: 0.0
    b: 0.0
    alpha: 3.2569e+10
    beta: 2.1456
    gamma: 7.1693e9
    kv: 1.3333e-2
    Ps: 1.0e7
    d: 62.8319
    controller: flatness_observer
    design: cascade
    K1: 200.0
    K2: 3000.0
    K3: 10000.0
    pole_real: 50.0     # poles/discrete designs only
    pole_wn: 100.0
    pole_zeta: 0.7
    keep_mode: true
    observer: true
    Ka: 30000.0
    mu: 1
    mL_init: 0.0
    sign_mode: previous
    delay_comp: 0
    horizon: 1
    lead_s: 0.0
    i_max: 0.05
    flow_adapt: false   # the paper has no valve-flow gain estimate
    flow_adapt_rate: 1.0
    flow_adapt_filter: 20.0
    flow_adapt_leak: 0.1
    flow_adapt_regression: velocity   # issue 14's terms: off (the paper has none)
    observer_hold_correction: false
    feedback_filter: 0.0
    dob_bandwidth: 300.0  # baselines (eha compare) only
    pid_bandwidth: 100.0
    pid_zeta: 0.7

eha_reference:
  ros__parameters:
    profile: sine
    amplitude: 0.015
    frequency_hz: 1.0
    rise_rate: 10.0
    step_height: 0.01
    step_time: 0.2
    step_duration: 0.3
    position: 0.0
    preview: 20
