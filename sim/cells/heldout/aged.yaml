# Held-out variant (c): an aged cell.
# Stresses: parameter drift the estimator does not know about. Capacity is 8 % lower
# (7.36 Ah against 8 Ah) and every resistance (ohmic and all three RC branches) is 40 %
# higher than in sim/cells/lfp-8ah-sim.yaml; the estimator still runs on the nominal
# identified cell file, so its coulomb counting runs 8 % slow and its predicted IR drops
# are too small. The profiles keep their currents (the vehicle asks for the same power),
# so a UDDS removes ≈ 43 % instead of 40 % of this cell's capacity. OCV and hysteresis are
# nominal. Sign: current positive = charge.
name: lfp-8ah-heldout-aged
stresses: capacity -8 %, all resistances +40 % (estimator keeps the nominal cell file)
capacity_ah: 7.36
charge_efficiency: 1.0
soc_axis: [0.0, 0.02, 0.05, 0.10, 0.15, 0.20, 0.30, 0.40, 0.50, 0.60, 0.65, 0.70, 0.80,
           0.90, 0.95, 0.98, 1.0]
ocv_v:    [2.700, 3.000, 3.150, 3.215, 3.245, 3.262, 3.283, 3.298, 3.311, 3.318, 3.327,
           3.332, 3.338, 3.350, 3.370, 3.420, 3.550]
hysteresis_v: 0.005
hysteresis_rate_per_soc: 40.0
soc_shape: {low_gain: 0.8, low_width: 0.08, high_gain: 0.3, high_width: 0.06}
ohmic: {r_ohm: 13.3e-3, discharge_factor: 1.05, current_coeff_per_c: 0.0}
branches:
  - {tau_s: 2.0, r_ohm: 2.1e-3, discharge_factor: 1.15, current_coeff_per_c: 0.25}
  - {tau_s: 40.0, r_ohm: 4.9e-3, discharge_factor: 1.10, current_coeff_per_c: 0.0}
  - {tau_s: 800.0, r_ohm: 6.3e-3, discharge_factor: 1.20, current_coeff_per_c: 0.0}
