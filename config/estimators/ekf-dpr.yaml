# EKF on the DPR model: the paper's Table 7 row 2.
format_version: 1
name: ekf-dpr
description: "EKF, DPR model (Eq. 4, wp by Eq. 6), improved-Euler time update"
filter: ekf
model: dpr
initial:
  soc: 0.5                    # default start; evaluate/daemon usually pass soc0
  soc_std: 0.3
  up_v: 0.0
  up_std_v: 0.02
  bias_std_v: 0.0             # the model is taken as right at the start; the bias σ grows
  rest_voltage_std_v: 0.01    # hysteresis + incomplete relaxation after rest
process_noise:
  soc_var_per_s: 4.0e-8       # current offset up to ~100 mA (1.25 %/h) as a random walk
  soc_var_per_as: 2.0e-10     # grows with |I|: gain and capacity error
  up_var_v2_per_s: 1.0e-6
  bias_std_v: 0.020           # slow model error (diffusion, hysteresis, OCV table) ...
  bias_tau_s: 1800.0          # ... correlated over half an hour at rest
  bias_soc_length: 0.20       # ... and over 20 % of SOC throughput (OCV-table error, hysteresis)
  bias_adapt_tau_s: 10.0      # unexpected innovation power (over 10 s) feeds the bias
  bias_step_ohm: 0.001        # a current step ΔI leaves ~1 mΩ·ΔI of untracked slow polarization
  bias_floor_std_v: 0.010     # never trust the model better than ~10 mV (LFP hysteresis, relaxation)
  mismatch_bias_sigma: 3.0    # |bias| > 3 x 20 mV: model mismatch, reported, SOC σ widened
measurement_noise:
  voltage_std_v: 0.010        # sensor (1 mV) + quantization + unmodelled fast dynamics
  current_ohm: 0.001          # resistance error: σ grows 1 mV per A
  transient_ohm: 0.001        # unmodelled fast dynamics after current steps
  transient_tau_s: 5.0
  gate_sigma: 3.0
  split_soc_step: 0.02        # an update moving SOC > 2 %: redo it in 8 relinearized passes
seed: 0
ohmic_tracking:               # Rb scaled online by measured/predicted voltage steps (not in the paper)
  min_step_v: 0.005           # predicted step |Rb·ΔI| >= 5 mV counts (sensor noise ~1.4 mV on ΔU)
  window_steps: 2000          # forgetting: ~2000 counted steps (UDDS: ~1 per s)
  prior_steps: 50             # starts at the cell file's ratio, as if from 50 steps of 5 mV
  scale_min: 0.5              # applied scale bounds
  scale_max: 3.0
  deadband: 0.08              # |k/ref - 1| <= 8 %: Rb as in the file; full k/ref from 16 % on
  max_gap_s: 1.0              # samples further apart are no step
rest_check:                   # at every rest the rested voltage checks the SOC (not in the paper)
  current_c: 0.05             # |I| <= this x capacity (C-rate) is rest
  check_s: 120.0              # full checks this long into a rest, then at 2x, 4x, ... (a contradiction from 30 s)
  voltage_tolerance_v: 0.005  # the rested voltage is the OCV within hysteresis + this (V) ...
  relaxation_tau_s: 1800.0    # ... + this x its rate of change (the slowest relaxation, s)
  sigmas: 3.0                 # an estimate's range: +- this many sigma
  hysteresis_soc: 0.05        # the hysteresis side follows the current, e-fold per 5 % SOC (slowest assumed)
