# Held-out variant (a): a flatter LFP plateau and larger hysteresis.
# Stresses: how little the voltage says about SOC in the middle of the range. The OCV rise
# from 30 % to 80 % SOC is 26 mV here against 55 mV in the nominal simulated cell (slope
# halved and less; ≈ 0.5 mV per % SOC, as in many real LFP cells), and the hysteresis
# half-amplitude is 12 mV (≈ 24 mV between the charge and discharge branches) instead of
# 5 mV, reached a little more slowly. The plateau crosses the nominal curve near 50 % SOC;
# the estimator's table (config/cells/lfp-8ah.yaml, fitted on the nominal cell) is then off
# by +14 mV at 30 % and −15 mV at 80 %, which a flat cell cannot avoid.
# Everything else equals sim/cells/lfp-8ah-sim.yaml. Sign: current positive = charge.
name: lfp-8ah-heldout-flat-hysteresis
stresses: flat plateau (30-80 % OCV slope halved), hysteresis 12 mV
capacity_ah: 8.0
charge_efficiency: 1.0
soc_axis: [0.0, 0.02, 0.05, 0.10, 0.15, 0.20, 0.30, 0.40, 0.50, 0.60, 0.65, 0.70, 0.80,
           0.90, 0.95, 0.98, 1.0]
ocv_v:    [2.700, 3.000, 3.150, 3.220, 3.255, 3.275, 3.297, 3.303, 3.309, 3.313, 3.318,
           3.320, 3.323, 3.340, 3.368, 3.420, 3.550]
hysteresis_v: 0.012
hysteresis_rate_per_soc: 30.0
soc_shape: {low_gain: 0.8, low_width: 0.08, high_gain: 0.3, high_width: 0.06}
ohmic: {r_ohm: 9.5e-3, discharge_factor: 1.05, current_coeff_per_c: 0.0}
branches:
  - {tau_s: 2.0, r_ohm: 1.5e-3, discharge_factor: 1.15, current_coeff_per_c: 0.25}
  - {tau_s: 40.0, r_ohm: 3.5e-3, discharge_factor: 1.10, current_coeff_per_c: 0.0}
  - {tau_s: 800.0, r_ohm: 4.5e-3, discharge_factor: 1.20, current_coeff_per_c: 0.0}
