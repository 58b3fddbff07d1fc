# The same cell as factory.toml, in YAML. Numbers such as 300e3 and 1e-3 are read as
# numbers (sc3env reads YAML floats as YAML 1.2 does; plain PyYAML would make them strings).
preset: default
name: factory-yaml
bandwidth_hz: 300e3
cpu_mode: shared
cpu_hz: 3e9
fading: rician
rician_k_db: 6.0
horizon: 200
loops:
  - plant: plants/arm.toml        # matrices in a file (relative to this file)
    cycle_s: 10e-3
    rho: 5e-3
    alpha_cycles_per_bit: 20.0
    distance_ul_m: 150.0
    distance_dl_m: 250.0
  - n_state: 16
    log2_det_a: 12.0
    lqr_scale: 2.0
    lqr_floor: 2.0
    cycle_s: 20e-3
    rho: 2e-3
    alpha_cycles_per_bit: 10.0
    distance_ul_m: 800.0
    distance_dl_m: 600.0
  - plant:                         # matrices inline: a scalar unstable plant
      A: [[1.9]]
      B: [[1.0]]
      Q: [[1.0]]
      R: [[0.0]]
      Sigma_v: [[1e-3]]
    distance_ul_m: 500.0
    distance_dl_m: 500.0
