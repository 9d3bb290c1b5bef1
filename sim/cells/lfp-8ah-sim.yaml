# The simulated cell: the stand-in for the real battery (sim/cell.py), deliberately richer
# than the estimator's one-RC DPR model. Shaped after Zhao et al. 2017 Tables 1 and 3
# (LiFePO4, 8 Ah, Rb ≈ 10 mΩ, polarization ≈ 8–9 mΩ over tens to hundreds of seconds).
# Sign: current positive = charge. SI units.
name: lfp-8ah-sim
capacity_ah: 8.0
charge_efficiency: 1.0          # fraction of charge current stored; discharge is lossless
# Rested OCV with zero hysteresis state; flat LiFePO4 plateau, steep ends.
soc_axis: [0.0, 0.02, 0.05, 0.10, 0.15, 0.20, 0.30, 0.40, 0.50, 0.60, 0.65, 0.70, 0.80,
           0.90, 0.95, 0.98, 1.0]
ocv_v:    [2.700, 3.000, 3.150, 3.215, 3.245, 3.262, 3.283, 3.298, 3.311, 3.318, 3.327,
           3.332, 3.338, 3.350, 3.370, 3.420, 3.550]
# One-state hysteresis: OCV + hysteresis_v·h, dh/dt = γ·|I|/Q·(sign(I) − h), γ per unit SOC.
hysteresis_v: 0.005
hysteresis_rate_per_soc: 40.0
# Every resistance r(SOC, I) = r_ohm · shape(SOC) · (discharge_factor if I < 0)
#                               / (1 + current_coeff_per_c·|I|/C),
# shape(SOC) = 1 + low_gain·exp(−SOC/low_width) + high_gain·exp(−(1−SOC)/high_width).
soc_shape: {low_gain: 0.8, low_width: 0.08, high_gain: 0.3, high_width: 0.06}
ohmic: {r_ohm: 9.5e-3, discharge_factor: 1.05, current_coeff_per_c: 0.0}
# RC branches (time constants fixed; the steady voltage of each is r·I).
branches:
  - {tau_s: 2.0, r_ohm: 1.5e-3, discharge_factor: 1.15, current_coeff_per_c: 0.25}
  - {tau_s: 40.0, r_ohm: 3.5e-3, discharge_factor: 1.10, current_coeff_per_c: 0.0}
  - {tau_s: 800.0, r_ohm: 4.5e-3, discharge_factor: 1.20, current_coeff_per_c: 0.0}
