# Prometheus alert rules for the reclaimer gateway, on the plant-floor face's /metrics.
# Loaded by config/prometheus/prometheus.yml (rule_files). Check with:
#   promtool check rules config/prometheus/reclaimer-alerts.yml
# Every metric named here is one the face serves (tests/face/test_dashboards.py scrapes a
# running face and checks). A gauge whose source is stale is absent from /metrics, so the
# stale-source alerts below cover the values that then cannot alert themselves.
groups:
  - name: reclaimer-gateway
    rules:
      - alert: ReclaimerGatewayTripped
        expr: reclaimer_gateway_state_info{name=~"TRIPPED|ESTOP"} == 1
        for: 0s
        labels:
          severity: critical
        annotations:
          summary: "Reclaimer gateway {{ $labels.instance }} is {{ $labels.name }}"
          description: >-
            The gateway latched a trip (state {{ $labels.name }}); the valve is at null current.
            The trip code is reclaimer_gateway_trip_code_info; it needs a fault reset from the
            PLC once its cause is gone.

      - alert: ReclaimerGatewayTripCode
        expr: reclaimer_gateway_trip_code_info{name!="NONE"} == 1
        for: 0s
        labels:
          severity: critical
        annotations:
          summary: "Reclaimer gateway {{ $labels.instance }} trip: {{ $labels.name }}"
          description: "Active (first) trip code {{ $labels.name }}."

      - alert: ReclaimerGatewayTrips
        expr: increase(reclaimer_gateway_trips_total[15m]) > 0
        for: 0s
        labels:
          severity: warning
        annotations:
          summary: "Reclaimer gateway {{ $labels.instance }} tripped in the last 15 min"
          description: "{{ $value | humanize }} trip(s) in 15 min, counted from GATEWAY_DIAG."

      - alert: ReclaimerDeviceStale
        expr: reclaimer_face_source_up{source=~"encoder|loadcell|valve|plc|gateway_status"} == 0
        for: 30s
        labels:
          severity: critical
        annotations:
          summary: "Reclaimer {{ $labels.instance }}: no fresh {{ $labels.source }} frames"
          description: >-
            The face has had no valid {{ $labels.source }} frame for longer than
            face.stale_after_s for 30 s (device silent, unplugged, or the gateway stopped);
            its values are absent from /metrics meanwhile.

      - alert: ReclaimerSourceStale
        expr: reclaimer_face_source_up{source!~"encoder|loadcell|valve|plc|gateway_status"} == 0
        for: 1m
        labels:
          severity: warning
        annotations:
          summary: "Reclaimer {{ $labels.instance }}: {{ $labels.source }} is stale"
          description: "No fresh {{ $labels.source }} frame (diagnostics or a heartbeat) for 1 min."

      - alert: ReclaimerFaceDown
        expr: absent(reclaimer_face_frames_total)
        for: 2m
        labels:
          severity: warning
        annotations:
          summary: "No reclaimer face metrics"
          description: >-
            No reclaimer face answers /metrics (the face is down, or the scrape fails), so
            none of the other reclaimer alerts can fire.

      - alert: ReclaimerKernelReceiveDrops
        expr: increase(reclaimer_gateway_rx_drops_total[5m]) > 0
        for: 0s
        labels:
          severity: warning
        annotations:
          summary: "Reclaimer gateway {{ $labels.instance }}: the kernel dropped CAN frames"
          description: >-
            {{ $value | humanize }} frame(s) dropped on receive (SO_RXQ_OVFL) in 5 min: the
            gateway's socket buffer overflowed (bus.receive_buffer_bytes, CPU starvation).

      - alert: ReclaimerGatewayReceiveFailed
        expr: reclaimer_gateway_receive_failed == 1
        for: 0s
        labels:
          severity: critical
        annotations:
          summary: "Reclaimer gateway {{ $labels.instance }}: the receive path has failed"
          description: "GATEWAY_DIAG reports ReceiveFailed."

      - alert: ReclaimerCanBusOff
        expr: >-
          reclaimer_bus_controller_state >= 3
          or sum without (class) (increase(reclaimer_bus_error_frames_total{class="bus_off"}[5m])) > 0
        for: 0s
        labels:
          severity: critical
        annotations:
          summary: "Reclaimer {{ $labels.instance }}: CAN controller bus-off"
          description: >-
            The CAN controller went bus-off (error frames seen by the face's socket); nothing
            can be sent until it restarts. Check wiring, termination and bit rate.

      - alert: ReclaimerCanErrorPassive
        expr: reclaimer_bus_controller_state == 2
        for: 1m
        labels:
          severity: warning
        annotations:
          summary: "Reclaimer {{ $labels.instance }}: CAN controller error-passive"
          description: "TEC or REC >= 128 for 1 min (reclaimer_bus_tec, reclaimer_bus_rec)."

      - alert: ReclaimerRecordingDegraded
        expr: reclaimer_gateway_recorder_degraded == 1
        for: 0s
        labels:
          severity: warning
        annotations:
          summary: "Reclaimer gateway {{ $labels.instance }}: the flight recorder cannot write"
          description: >-
            The recorder reports a write failure (disk full, I/O error); with
            recording.on_write_error keep_controlling the gateway runs on without a record.

      - alert: ReclaimerRecorderDrops
        expr: increase(reclaimer_gateway_recorder_drops_total[5m]) > 0
        for: 0s
        labels:
          severity: warning
        annotations:
          summary: "Reclaimer gateway {{ $labels.instance }}: the recorder dropped records"
          description: "{{ $value | humanize }} record(s) dropped in 5 min (queue full: a slow disk)."

      - alert: ReclaimerLoopOverruns
        expr: increase(reclaimer_gateway_loop_overruns_total[5m]) > 0
        for: 0s
        labels:
          severity: warning
        annotations:
          summary: "Reclaimer gateway {{ $labels.instance }}: control loop overruns"
          description: "{{ $value | humanize }} overrunning tick(s) in 5 min."
