# EKPF on the DPR model: the paper's Table 7 row 3.
format_version: 1
name: ekpf-dpr
description: "EKPF (M = 200), DPR model (Eq. 4, wp by Eq. 6), improved-Euler time update"
filter: ekpf
model: dpr
noise_source: config          # 'cell': the cell file's identified model_error instead of the constants below
                              # (Table 6 converges at ~90 s with it, but an aged cell reads 11 points low
                              # with σ 1.5 %: the default waits for online capacity tracking)
initial:
  soc: 0.5                    # default start; evaluate/daemon usually pass soc0
  soc_std: 0.3
  up_v: 0.0
  up_std_v: 0.05              # a start under load: polarization unknown (Rp·I up to ~0.1 V)
  bias_std_v: 0.03            # a start at an unknown moment: hysteresis and relaxation unknown
  rest_voltage_std_v: 0.01    # hysteresis + incomplete relaxation after rest
process_noise:
  soc_var_per_s: 4.0e-8       # current offset up to ~100 mA (1.25 %/h) as a random walk
  soc_var_per_as: 2.0e-10     # grows with |I|: gain and capacity error
  up_var_v2_per_s: 1.0e-6
  bias_std_v: 0.040           # slow model error (diffusion, hysteresis, OCV table; real LFP: ~25-35 mV) ...
  bias_tau_s: 1800.0          # ... correlated over half an hour at rest
  bias_soc_length: 0.20       # ... and over 20 % of SOC throughput (OCV-table error, hysteresis)
  bias_adapt_tau_s: 0.0       # off: fed by innovation power, the bias could explain any SOC error
  bias_step_ohm: 0.001        # a current step ΔI leaves ~1 mΩ·ΔI of untracked slow polarization
  bias_floor_std_v: 0.0       # off: re-raising the bias σ each step lets the voltage pin SOC anew
  mismatch_bias_sigma: 3.0    # |bias| > 3 x 20 mV: model mismatch, reported, SOC σ widened
measurement_noise:
  voltage_std_v: 0.010        # sensor (1 mV) + quantization + unmodelled fast dynamics
  current_ohm: 0.001          # resistance error: σ grows 1 mV per A
  transient_ohm: 0.001        # unmodelled fast dynamics after current steps
  transient_tau_s: 5.0
  gate_sigma: 3.0
  split_soc_step: 0.02        # a tangent update moving SOC > 2 %: exact moments over SOC instead
  quadrature_soc_std: 0.05    # ... and wherever a particle's SOC σ exceeds 5 %
  correlation_time_s: 30.0    # model error is correlated over ~30 s: closer samples count as dt/30 s
seed: 0
particles:
  count: 200
  resample_threshold: 0.5     # resample when N_eff < 0.5·M
  initial_spread: 0.99        # the SOC uncertainty is carried by the cloud: each particle an EKF of Up, b given its SOC
  shared_impedance: true      # Rb, Rp, Cp at the cloud's mean SOC: particles differ in OCV(SOC) only
  initial_uniform: 0.2        # 20 % of the particles start evenly over [0, 1]: a start SOC can be wrong by anything
# no ohmic_tracking: with a wide cloud the file's Rb at the cell's SOC is not known (DFN cell:
# the tracker's scale went to 1.44 and the UDDS end error -5.0 -> -22.1 %; see the README)
rest_check:                   # at every rest the rested voltage checks the SOC (not in the paper)
  current_c: 0.05             # |I| <= this x capacity (C-rate) is rest
  check_s: 120.0              # full checks this long into a rest, then at 2x, 4x, ... (a contradiction from 30 s)
  voltage_tolerance_v: 0.005  # the rested voltage is the OCV within hysteresis + this (V) ...
  relaxation_tau_s: 1800.0    # ... + this x its rate of change (the slowest relaxation, s)
  sigmas: 3.0                 # an estimate's range: +- this many sigma
  hysteresis_soc: 0.05        # the hysteresis side follows the current, e-fold per 5 % SOC (slowest assumed)
