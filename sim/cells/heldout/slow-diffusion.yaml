# Held-out variant (b): slow solid-state diffusion.
# Stresses: polarization the estimator's one-RC model (τ = Rp·Cp of tens of seconds) cannot
# follow. A fourth RC branch with τ = 4000 s carries 6 mΩ, more than any other branch, so
# after a long charge or discharge the terminal voltage keeps relaxing for over an hour; the
# 40 s and 800 s branches are slightly smaller (total polarization 12.5 mΩ against 9.5 mΩ
# nominal). During a rest the voltage is then far from OCV for much longer than the
# estimator's model expects. Everything else equals sim/cells/lfp-8ah-sim.yaml.
# Sign: current positive = charge.
name: lfp-8ah-heldout-slow-diffusion
stresses: 4th RC branch tau 4000 s carrying 6 of 12.5 mOhm polarization
capacity_ah: 8.0
charge_efficiency: 1.0
soc_axis: [0.0, 0.02, 0.05, 0.10, 0.15, 0.20, 0.30, 0.40, 0.50, 0.60, 0.65, 0.70, 0.80,
           0.90, 0.95, 0.98, 1.0]
ocv_v:    [2.700, 3.000, 3.150, 3.215, 3.245, 3.262, 3.283, 3.298, 3.311, 3.318, 3.327,
           3.332, 3.338, 3.350, 3.370, 3.420, 3.550]
hysteresis_v: 0.005
hysteresis_rate_per_soc: 40.0
soc_shape: {low_gain: 0.8, low_width: 0.08, high_gain: 0.3, high_width: 0.06}
ohmic: {r_ohm: 9.5e-3, discharge_factor: 1.05, current_coeff_per_c: 0.0}
branches:
  - {tau_s: 2.0, r_ohm: 1.5e-3, discharge_factor: 1.15, current_coeff_per_c: 0.25}
  - {tau_s: 40.0, r_ohm: 2.5e-3, discharge_factor: 1.10, current_coeff_per_c: 0.0}
  - {tau_s: 800.0, r_ohm: 2.5e-3, discharge_factor: 1.20, current_coeff_per_c: 0.0}
  - {tau_s: 4000.0, r_ohm: 6.0e-3, discharge_factor: 1.20, current_coeff_per_c: 0.0}
