# bms-node daemon configuration (`bms-node run --config FILE`; `bms-node config --write FILE`
# writes this default for you to edit). Relative paths are relative to this file; `dbc` and
# `cell` take a shipped name or a path. Command-line flags override these values.
bus:
  interface: socketcan         # any python-can interface: socketcan, virtual, udp_multicast
  channel: vcan0
  receive_buffer_bytes: 1048576  # SO_RCVBUF asked for (kernel caps it at net.core.rmem_max)
  reopen_max_backoff_s: 0.5    # after a bus error: reopen after 0.05 s, doubling up to this
dbc: bms                       # the shipped dbc/bms.dbc, or a path to a .dbc file
cell: lfp-8ah                  # a shipped cell (config/cells/NAME.yaml), or a .yaml path
estimator: ekpf-dpr            # ekf-thevenin | ekf-dpr | ekpf-dpr, or a YAML path
initial_soc: null              # fraction 0..1; null: from the first voltage sample (ekpf-dpr: from knowing nothing, under load too)
seed: 0                        # estimator random seed (particle filter)
log_level: info                # debug | info | warning | error
state_file: null               # estimator state file (JSON, atomic writes); null: none
state_save_interval_s: 0.5     # save every this much measurement time (s), <= 1
signal_map: null               # input from the vehicle's own DBC (docs/guide/signal-map.md); null: PACK_Measurement
timing:
  sample_period_s: 0.1         # measurement period: estimator Δt per alive-counter step
  stale_timeout_s: 0.3         # no valid sample this long (wall clock): status input stale
  watchdog_period_s: 0.1       # watchdog tick; publishes while no samples arrive
  max_counter_jump: 3          # counter steps accepted as lost samples; more: rejected
  max_pace: 25                 # measurement time may run <= this x wall time (replays); 1.05 on a vehicle
  pace_burst_s: 1.0            # ... plus this much (s); samples beyond are dropped: input conflict
  power_max_age_s: 2.0         # state-of-power limits older than this (s) are not sent
input_limits:                  # a sample outside these is rejected ("range")
  current_min_a: -100.0
  current_max_a: 100.0
  voltage_min_v: 2.0
  voltage_max_v: 4.0
  voltage_step_v: 0.1          # plausibility: |ΔV| per sample <= this + step_resistance_ohm·|ΔI|
  step_resistance_ohm: 0.02    # upper bound of the cell's ohmic resistance (Ω)
  current_step_min_ohm: 0.005  # lower bound: a current step moves V by >= this·|ΔI| its way (0: off)
  current_step_tolerance_v: 0.01  # ... minus this (voltage noise)
  voltage_drift_v_per_s: 0.05  # both allowances widen by this per s of gap to the last accepted sample
current_sensor:                # calibration: the estimator gets (reading - offset_a) / gain
  offset_a: 0.0                # the sensor's reading at zero current (A); identify reports it
  gain: 1.0                    # reading / true current
status:
  tracking_soc_std: 0.02       # SOC 1σ (fraction) at or below which status is tracking
security:                      # input authentication, SecOC-style (docs/guide/security.md)
  mode: off                    # on: only secured pack frames (CAN FD, AES-128-CMAC, freshness) are used
  key_file: null               # the pack node's key(s): 32 hex digits a line, 1 or 2 (a rotation), mode 0600
  key_credential: null         # or a systemd credential's name (LoadCredential=NAME:PATH in the unit)
  freshness_file: null         # latest accepted freshness per data ID; null: beside state_file (.freshness)
  freshness_window: 16777216   # largest forward jump of the pack's freshness counter accepted (frames)
