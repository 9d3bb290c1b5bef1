# Held-out variant (e): the same chemistry, a different cell's OCV curve.
# Stresses: OCV table error. Still LFP (flat plateau, steep ends, ≈ 1 mV per % SOC), but
# the plateau sits ≈ 10 mV higher than the nominal cell's over most of the range, the
# graphite staging step is at 45–50 % SOC instead of 60–65 %, the low-SOC knee ends at
# 25 % instead of 20 % and the high-SOC knee starts at 88 % instead of 90 %. Against the
# estimator's table (fitted on the nominal cell) the OCV is off by −15 mV at 10 % SOC,
# +10 mV at 30 %, +17 mV at 60 % and +10 mV at 80 %: at 1 mV/% that reads as a 10–17 %
# SOC error wherever the voltage is trusted. Resistances and hysteresis are nominal
# (sim/cells/lfp-8ah-sim.yaml). Sign: current positive = charge.
name: lfp-8ah-heldout-shifted-ocv
stresses: OCV plateau +10 mV, staging step moved 60-65 % -> 45-50 %, knees moved
capacity_ah: 8.0
charge_efficiency: 1.0
soc_axis: [0.0, 0.02, 0.05, 0.10, 0.15, 0.20, 0.25, 0.30, 0.40, 0.45, 0.50, 0.60, 0.70,
           0.80, 0.88, 0.95, 0.98, 1.0]
ocv_v:    [2.700, 2.980, 3.120, 3.200, 3.240, 3.262, 3.280, 3.293, 3.306, 3.312, 3.326,
           3.335, 3.342, 3.348, 3.360, 3.385, 3.430, 3.550]
hysteresis_v: 0.005
hysteresis_rate_per_soc: 40.0
soc_shape: {low_gain: 0.8, low_width: 0.08, high_gain: 0.3, high_width: 0.06}
ohmic: {r_ohm: 9.5e-3, discharge_factor: 1.05, current_coeff_per_c: 0.0}
branches:
  - {tau_s: 2.0, r_ohm: 1.5e-3, discharge_factor: 1.15, current_coeff_per_c: 0.25}
  - {tau_s: 40.0, r_ohm: 3.5e-3, discharge_factor: 1.10, current_coeff_per_c: 0.0}
  - {tau_s: 800.0, r_ohm: 4.5e-3, discharge_factor: 1.20, current_coeff_per_c: 0.0}
