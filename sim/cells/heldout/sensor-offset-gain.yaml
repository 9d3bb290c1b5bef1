# Held-out variant (d): a poor current sensor on the nominal cell.
# Stresses: coulomb-counting drift. The current sensor reads 100 mA high (offset; nominal
# sensor 5 mA) and 1 % high in both directions (gain): uncorrected, the offset alone moves
# SOC by +1.25 % per hour on this 8 Ah cell (≈ 9 % over the 7-hour Table 6 profile), and the
# gain error adds ±1 % of every charge or discharge. The cell itself equals
# sim/cells/lfp-8ah-sim.yaml (copied so that this file stands alone); the 'sensor' mapping
# holds sim.sensor.SensorParams fields (unlisted fields keep their defaults).
# Sign: current positive = charge.
name: lfp-8ah-heldout-sensor-offset-gain
stresses: current sensor offset +100 mA, gain +1 %
sensor:
  current_offset_a: 0.100
  current_gain_error: 0.01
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
  - {tau_s: 40.0, r_ohm: 3.5e-3, discharge_factor: 1.10, current_coeff_per_c: 0.0}
  - {tau_s: 800.0, r_ohm: 4.5e-3, discharge_factor: 1.20, current_coeff_per_c: 0.0}
