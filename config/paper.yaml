# Suh & Kim (2020), section 4: the paper's plant, gains and observer, for reproducing its
# figures offline at a fine sample rate (e.g. `eha sim --params config/paper.yaml --rate 50000`).
# These gains do NOT survive 1 kHz with a sample of delay: `eha check config/paper.yaml
# --rate 1000 --delay 1` reports a spectral radius > 1.  Use config/eha.yaml for the nodes.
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
    noise: true
    seed: 0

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
    design: cascade
    K1: 200.0
    K2: 3000.0
    K3: 10000.0
    observer: true
    Ka: 30000.0
    mu: 1
    mL_init: 0.0
    sign_mode: previous
    delay_comp: 0
    i_max: 0.05

eha_reference:
  ros__parameters:
    profile: sine
    amplitude: 0.015
    frequency_hz: 1.0
    rise_rate: 10.0
