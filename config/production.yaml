# reclaimer-gateway configuration for the machine: config/reclaimer.yaml with the loop's realtime
# options on, for the systemd units in config/systemd/ (install as
# /etc/reclaimer-gateway/reclaimer.yaml beside reclaimer.dbc). Differences from reclaimer.yaml:
# bus socketcan/can0, recordings in /var/log/reclaimer-gateway (the unit's LogsDirectory), no
# sim: section (the production schema refuses it), and loop.realtime: SCHED_FIFO 60, the loop
# on the last CPU, memory locked. CPU placement, on a 2-CPU machine: the gateway on CPU 1
# (loop.realtime.cpu_affinity and the gateway unit's CPUAffinity=1), the face on CPU 0 (its
# unit's CPUAffinity=0). On N CPUs use N-1 here and in the gateway unit, 0..N-2 for the face.
# Measured as deployed with:  python -m bench.loop --deployed
# Validate with:  reclaimer-gateway check-config config/production.yaml
# Units are part of every key. Unknown keys are errors. Relative paths resolve against this file.

bus:                          # the CAN bus the gateway and its devices share
  interface: socketcan        # python-can interface
  channel: can0               # python-can channel (bring it up first: README)
  bitrate_bit_s: 500000       # nominal bit rate, bit/s (socketcan: set with `ip link`, kept for the record)
  fd: false                   # CAN FD mode
  data_bitrate_bit_s: null    # CAN FD data-phase bit rate, bit/s (only with fd: true)
  receive_buffer_bytes: 1048576  # SO_RCVBUF requested on the raw socket, bytes (socketcan)
  reopen_backoff_initial_s: 0.1  # after a link fault (ENETDOWN, ENOBUFS) reopen after this wait, s (doubled per failed attempt; the trip stays latched)
  reopen_backoff_max_s: 5.0   # longest wait between reopen attempts, s

nodes:                        # CANopen node ids, 1..127; COB-ID = function code + node id
  gateway_id: 1               # this gateway
  encoder_id: 16              # slew encoder (CiA 406)
  loadcell_id: 32             # belt-scale transmitter (CiA 404)
  valve_id: 48                # servo-valve amplifier (CiA 408)
  plc_id: 64                  # PLC / operator panel

dbc:                          # frame layouts
  path: reclaimer.dbc         # frame layouts, relative to this file

loop:                         # the deterministic control loop
  rate_hz: 50.0               # control loop rate, Hz
  switch_interval_s: 0.0005   # GIL switch interval during the loop, s (CPython's 0.005 costs ~30x p99 lateness)
  realtime:                   # each option off by default
    sched_fifo_priority: 60   # SCHED_FIFO priority 1..99 (CAP_SYS_NICE, LimitRTPRIO=90 in the unit): above threaded IRQs (50), below the kernel's 99
    cpu_affinity: [1]         # the last CPU (N-1 on N CPUs); the same as the gateway unit's CPUAffinity=
    lock_memory: true         # mlockall(MCL_CURRENT|MCL_FUTURE) (CAP_IPC_LOCK, LimitMEMLOCK=infinity in the unit)
    freeze_gc: false          # gc.freeze() + gc.disable() while the loop runs (off: reference cycles would never be reclaimed)
    timer_slack_ns: null      # PR_SET_TIMERSLACK of the loop thread, ns (SCHED_FIFO threads have none anyway)

plant:                        # the nominal model the controller is designed on
  arx:                        # identified boom model, paper Eq 28: i in mA -> omega in deg/s
    sample_rate_hz: 15.0      # rate the model was identified at, Hz
    a1: -0.2592               # omega(k) = -a1 omega(k-1) - a0 omega(k-2) + b0 i(k-1)
    a0: 0.2166                # (dimensionless)
    b0: 0.1429                # deg/s per mA
  delay_s: 7.8                # nominal transport delay, bucket -> load cell, s
  measurement_lag_s: 0.7      # lag after the delay: belt spreading (0.5) + transmitter filter (0.2), s
  belt_speed_m_s: 4.0         # belt speed at which delay_s holds, m/s (belt length = delay_s x speed); 0 = time-based delay only
  belt_speed_min_m_s: 1.0     # slowest plausible reported belt speed, m/s (slower = invalid: time-based fallback with an alarm)
  belt_accel_max_m_s2: 0.5    # fastest plausible belt-speed change (belt inertia), m/s^2; faster = latched time-based fallback; 0 = range check only
  boom_length_m: 50.0         # boom length L, m
  advance_m: 0.5              # travel advance d1 per slew reversal, m
  bench_height_m: 2.5         # bench height h' of one cut, m
  density_t_m3: 2.2           # nominal bulk density rho, t/m^3
  arc_min_deg: -60.0          # hard slew stop, low side, deg
  arc_max_deg: 60.0           # hard slew stop, high side, deg
  encoder_counts_per_turn: 262144  # slew encoder resolution, counts/rev (2^18)

controller:                   # Smith predictor + PID primary (gains: t/h error -> mA)
  kp_ma_per_t_h: 0.0           # proportional gain, mA per t/h (tuned: reclaimer-gateway tune)
  ki_ma_per_t_h_s: 0.001102    # integral gain, mA per (t/h s) (tuned)
  kd_ma_s_per_t_h: 0.0001082   # derivative gain, mA s per t/h (tuned)
  derivative_filter_s: 0.5846  # derivative filter time constant, s (tuned)
  setpoint_weight: 1.0        # set-point weight b on the proportional term, 0..1
  antiwindup_tracking_s: 0.2478  # back-calculation tracking time constant, s (tuned; > 0.99 s winds up)
  setpoint_ramp_t_h_s: 50.0   # set-point ramp limit, t/h per s
  setpoint_feedforward: false  # 2-DOF: feed the ramped set-point forward through the boom model (Eq 18 unchanged; README: why off)
  current_limit_ma: 10.0      # valve current command limit (magnitude), mA
  current_slew_ma_s: 20.0     # valve current command slew-rate limit, mA/s
  gain_adaptation_s: 10.0     # model-gain estimate time constant (measured / predicted, learnt in steady reclaiming), s; 0 = off
  delay_adaptation_range_s: 2.0  # online delay estimate may move this far from plant.delay_s, s; 0 = off
  predictor: smith            # smith | filtered_smith (Normey-Rico prediction-error filter)
  prediction_filter_s: 2.0    # prediction-error filter time constant (filtered_smith), s
  setpoint_t_h: 2000.0        # reclaim-rate set-point at start, t/h (the PLC overrides it)
  design_margin: 0.5          # robust design bound on max|T_o Delta| (Eq 18 needs < 1)
  design_delay_mismatch_s: 0.39  # the robust design holds for every delay error dT in +-this, s (5 % of 7.8 s)
  belt_delay_tolerance_rel: 0.3  # delay the belt speed implies / delay the data show must be in 1/1.3 .. 1.3, else latched fallback
  belt_delay_mismatch_s: 2.0  # ... outside that band this long, s
  belt_rate_tolerance_rel: 0.02  # belt speed against the frame's rate / (3.6 x load), relative (the integrator computes rate = load x speed); beyond = latched fallback
  belt_speed_hold_s: 10.0     # plausible belt-speed data needed without a break to leave the latched fallback, s
  sequencer:                  # slew direction: decelerate, reverse, hold while advancing
    decel_zone_deg: 3.0       # decelerate this far before a soft limit, deg
    reversal_speed_deg_s: 0.05  # reverse once |omega| is below this, deg/s
    advance_pause_s: 5.0      # hold at each reversal while the travel drive advances, s

safety:                       # interlocks; every trip latches until a reset once its cause is gone
  soft_limit_min_deg: -55.0   # slew soft limit, low side, deg (inside plant.arc_min_deg)
  soft_limit_max_deg: 55.0    # slew soft limit, high side, deg (inside plant.arc_max_deg)
  overspeed_deg_s: 1.5        # |omega| that trips, deg/s
  encoder_stale_s: 0.1        # encoder frame age that trips, s (frames at 100 Hz)
  loadcell_stale_s: 0.5       # load-cell frame age that trips, s (frames at 20 Hz)
  valve_stale_s: 0.2          # valve-status frame age that trips, s (frames at 50 Hz)
  plc_stale_s: 1.0            # PLC command age treated as lost, s (frames at 10 Hz)
  heartbeat_timeout_s: 1.0    # heartbeat age that counts as lost, per node, s (5 Hz heartbeats)
  plc_loss_action: trip       # on PLC heartbeat loss: trip | standby | continue
  encoder_frozen_s: 1.0       # encoder unchanged this long while current is commanded trips, s
  encoder_frozen_current_ma: 1.0  # |command| above which the boom must move, mA
  valve_following_error_ma: 1.0   # |set-point - actual| counted as a following error, mA
  valve_following_s: 0.5      # following error this long trips, s
  loadcell_max_t_h: 8000.0    # measured rate above this is out of range, t/h
  loadcell_min_t_h: -200.0    # measured rate below this is out of range, t/h
  overrun_streak_ticks: 5     # consecutive loop overruns that trip
  invalid_frames_trip: 3      # consecutive invalid encoder or load-cell frames that trip
  send_failure_streak_ticks: 5  # consecutive ticks whose valve command could not be sent that trip
  bus_errors_trip: 50         # CAN bus-error frames (protocol, no ACK, transceiver, TX timeout) within bus_error_window_s that trip; fewer are counted
  bus_error_window_s: 1.0     # window of the bus-error rate, s
  e2e_max_delta_counter: 2    # PLC alive counter: largest accepted increment (1 = no lost frame)
  e2e_errors_trip: 3          # PLC E2E errors (CRC, repeated/skipped counter) in the window -> FOREIGN_PLC
  e2e_error_window_s: 1.0     # window of the E2E error count, s
  plc_max_rate_hz: 15.0       # PLC command frames/s above this -> FOREIGN_PLC (the PLC sends 10 Hz)
  plc_rate_window_s: 1.0      # window of the PLC frame-rate check, s
  estop_release_s: 0.3        # an e-stop bit seen within this keeps the e-stop cause present, s
  plc_confirm_frames: 3       # agreeing in-sequence PLC frames before leaving STOP / a mode or big change acts (3 = 0.3 s)
  plc_confirm_setpoint_step_t_h: 50.0  # a set-point change up to this acts at once, t/h
  plc_confirm_current_step_ma: 0.5     # a manual-current change up to this acts at once, mA
  stop_hold_s: 0.3            # a STOP or e-stop in any PLC frame within this holds out of AUTO/MANUAL, s
  encoder_frozen_deadband_deg: 0.01  # angle change not counted as motion (+-1 count dither), deg
  encoder_plausibility_window_s: 0.5  # angle change vs integral of reported speed, window, s
  encoder_plausibility_deg: 0.05      # their difference that trips ENCODER_IMPLAUSIBLE, deg
  motion_following_deg_s: 0.08  # |measured - model speed| tolerance, deg/s (+ rel part below)
  motion_following_rel: 0.3     # part of |model speed| added to the tolerance
  motion_following_s: 2.0       # motion-following error this long trips MOTION_FOLLOWING, s

plc:                          # PLC link: command authentication beyond E2E (the PLC must support it)
  authentication: none        # none (E2E only) | secoc: a PLC_AUTH (truncated CMAC-AES-128, 32-bit freshness) after every command
  key_file: null              # secoc: 16-byte AES-128 key file, mode 0600 (relative to this file); never logged or recorded
  auth_timeout_s: 0.1         # a command whose PLC_AUTH is not in within this long is not trusted, s (one PLC period)

supervisor:                   # control-performance supervisor: alarm bits + events, plus an action
  tracking_error_t_h: 400.0     # |ramped set-point - measured rate| above this is tracking error, t/h
  tracking_error_s: 60.0        # tracking error this long raises TRACKING_ERROR, s
  oscillation_amplitude_t_h: 250.0  # a half-cycle of the error counts when its peak exceeds this, t/h
  oscillation_half_cycles: 6    # half-cycles within the window that raise OSCILLATION
  oscillation_window_s: 150.0   # window of the half-cycle count, s
  pinned_s: 30.0                # an adaptation estimate at its range limit this long: ADAPTATION_PINNED, s
  pinned_fraction: 0.02         # within this part of its range from a limit counts as at the limit
  action: fallback              # OSCILLATION / ADAPTATION_PINNED: alarm | fallback (time-based line, conservative gains, latched until AUTO is left) | trip
  trip: false                   # deprecated (old files): true = action trip, whatever action says

recording:                    # MCAP flight recorder
  enabled: true               # record every frame and tick
  directory: /var/log/reclaimer-gateway  # recordings (the unit's LogsDirectory, writable for it)
  rotate_size_mb: 256.0       # new file beyond this size, MB
  rotate_duration_s: 3600.0   # new file after this long, s
  retention_total_mb: 10000.0 # delete oldest files beyond this total, MB
  flush_interval_s: 1.0       # close a chunk at least this often, s (the most a crash loses)
  queue_depth: 65536          # bounded queue loop -> writer, records (overflow is counted, alarmed)
  on_write_error: keep_controlling  # on disk full / write error: keep_controlling | trip
  writer_start_timeout_s: 30.0              # how long start-up waits for the writer process to open its file, s

face:                           # plant-floor face: `reclaimer-gateway face` (OPC UA + Prometheus), read-only
  enabled: false                # off unless configured; the gateway itself never listens on a network
  bind_address: 127.0.0.1       # both listeners bind here; a plant-network address to serve SCADA
  stale_after_s: 1.0            # older frame -> UncertainLastUsableValue / absent from /metrics, in s (min 3 DBC cycles)
  no_communication_after_s: 5.0  # older (or none yet) -> BadNoCommunication, in s (min 5 DBC cycles)
  update_interval_s: 0.1        # how often OPC UA values and status codes are refreshed, in s
  opcua:                        # OPC UA server: SignAndEncrypt endpoints and user logins only
    enabled: true               # serve OPC UA when face.enabled
    port: 4840                  # TCP port (0 = any free port)
    endpoint_path: /reclaimer-gateway  # opc.tcp://bind_address:port/reclaimer-gateway
    application_uri: urn:reclaimer-gateway:face  # ApplicationUri (in the server certificate)
    security_policies: [Aes256Sha256RsaPss, Basic256Sha256]  # SignAndEncrypt only
    pki_directory: /var/lib/reclaimer-gateway-face/pki  # own/ (made on first start), trusted/, rejected/
    address_space_cache: /var/lib/reclaimer-gateway-face/cache  # standard address space cache (private); null = none
    certificate_validity_days: 3650  # validity of the generated server certificate, days
    certificate_key_bits: 2048  # RSA key size of the server certificate, bits
    users: []                   # [{name: scada, password_hash: "$scrypt$..."}] from `reclaimer-gateway face --hash-password`
    users_file: null            # or a file of 'name:password_hash' lines (relative to this file)
    max_sessions: 20            # sessions open at once; more are refused (BadTooManySessions)
    login_delay_initial_s: 0.5  # after a failed login, the same address's next one waits this, doubling, in s
    login_delay_max_s: 30.0     # the cap on that delay, in s
  prometheus:                   # /metrics for a monitoring stack (plain HTTP, read-only)
    enabled: true               # serve /metrics when face.enabled
    port: 9464                  # TCP port (0 = any free port)
