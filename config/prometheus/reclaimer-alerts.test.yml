# promtool unit tests of reclaimer-alerts.yml: each alert fires on the series that should raise
# it, after its `for`, and not on a healthy gateway. Run with:
#   promtool test rules config/prometheus/reclaimer-alerts.test.yml
# (tests/face/test_dashboards.py runs it when promtool is installed.)
rule_files:
  - reclaimer-alerts.yml

evaluation_interval: 5s

tests:
  - name: a healthy gateway raises nothing
    interval: 5s
    input_series:
      - series: 'reclaimer_gateway_state_info{instance="face:9464",name="AUTO"}'
        values: '1x30'
      - series: 'reclaimer_gateway_trip_code_info{instance="face:9464",name="NONE"}'
        values: '1x30'
      - series: 'reclaimer_gateway_trips_total{instance="face:9464"}'
        values: '2x30'
      - series: 'reclaimer_face_source_up{instance="face:9464",source="encoder"}'
        values: '1x30'
      - series: 'reclaimer_face_frames_total{instance="face:9464"}'
        values: '0+100x30'
      - series: 'reclaimer_gateway_rx_drops_total{instance="face:9464"}'
        values: '5x30'
      - series: 'reclaimer_bus_controller_state{instance="face:9464"}'
        values: '0x30'
      - series: 'reclaimer_gateway_recorder_degraded{instance="face:9464"}'
        values: '0x30'
    alert_rule_test:
      - {eval_time: 2m, alertname: ReclaimerGatewayTripped, exp_alerts: []}
      - {eval_time: 2m, alertname: ReclaimerGatewayTripCode, exp_alerts: []}
      - {eval_time: 2m, alertname: ReclaimerGatewayTrips, exp_alerts: []}
      - {eval_time: 2m, alertname: ReclaimerDeviceStale, exp_alerts: []}
      - {eval_time: 2m, alertname: ReclaimerFaceDown, exp_alerts: []}
      - {eval_time: 2m, alertname: ReclaimerKernelReceiveDrops, exp_alerts: []}
      - {eval_time: 2m, alertname: ReclaimerCanBusOff, exp_alerts: []}
      - {eval_time: 2m, alertname: ReclaimerRecordingDegraded, exp_alerts: []}

  - name: a trip
    interval: 5s
    input_series:
      - series: 'reclaimer_gateway_state_info{instance="face:9464",name="TRIPPED"}'
        values: '0x5 1x10'
      - series: 'reclaimer_gateway_trip_code_info{instance="face:9464",name="OVERSPEED"}'
        values: '0x5 1x10'
    alert_rule_test:
      - {eval_time: 20s, alertname: ReclaimerGatewayTripped, exp_alerts: []}
      - eval_time: 30s
        alertname: ReclaimerGatewayTripped
        exp_alerts:
          - exp_labels: {severity: critical, instance: "face:9464", name: TRIPPED}
            exp_annotations:
              summary: Reclaimer gateway face:9464 is TRIPPED
              description: >-
                The gateway latched a trip (state TRIPPED); the valve is at null current. The
                trip code is reclaimer_gateway_trip_code_info; it needs a fault reset from the
                PLC once its cause is gone.
      - eval_time: 30s
        alertname: ReclaimerGatewayTripCode
        exp_alerts:
          - exp_labels: {severity: critical, instance: "face:9464", name: OVERSPEED}
            exp_annotations:
              summary: "Reclaimer gateway face:9464 trip: OVERSPEED"
              description: Active (first) trip code OVERSPEED.

  - name: a stale encoder, after 30 s
    interval: 5s
    input_series:
      - series: 'reclaimer_face_source_up{instance="face:9464",source="encoder"}'
        values: '1 0x20'
    alert_rule_test:
      - {eval_time: 30s, alertname: ReclaimerDeviceStale, exp_alerts: []}
      - eval_time: 40s
        alertname: ReclaimerDeviceStale
        exp_alerts:
          - exp_labels: {severity: critical, instance: "face:9464", source: encoder}
            exp_annotations:
              summary: "Reclaimer face:9464: no fresh encoder frames"
              description: >-
                The face has had no valid encoder frame for longer than face.stale_after_s for
                30 s (device silent, unplugged, or the gateway stopped); its values are absent
                from /metrics meanwhile.

  - name: kernel receive drops
    interval: 5s
    input_series:
      - series: 'reclaimer_gateway_rx_drops_total{instance="face:9464"}'
        values: '0x10 4x10'
    alert_rule_test:
      - eval_time: 1m
        alertname: ReclaimerKernelReceiveDrops
        exp_alerts:
          - exp_labels: {severity: warning, instance: "face:9464"}
            exp_annotations:
              summary: "Reclaimer gateway face:9464: the kernel dropped CAN frames"
              description: >-
                4 frame(s) dropped on receive (SO_RXQ_OVFL) in 5 min: the gateway's socket
                buffer overflowed (bus.receive_buffer_bytes, CPU starvation).

  - name: bus-off, also when the controller is back (restarted) by the next scrape
    interval: 5s
    input_series:
      - series: 'reclaimer_bus_controller_state{instance="face:9464"}'
        values: '0 3 0x10'
      - series: 'reclaimer_bus_error_frames_total{instance="face:9464",class="bus_off"}'
        values: '0 1x10'
    alert_rule_test:
      - eval_time: 5s
        alertname: ReclaimerCanBusOff
        exp_alerts:
          - exp_labels: {severity: critical, instance: "face:9464"}
            exp_annotations:
              summary: "Reclaimer face:9464: CAN controller bus-off"
              description: >-
                The CAN controller went bus-off (error frames seen by the face's socket);
                nothing can be sent until it restarts. Check wiring, termination and bit rate.
      - eval_time: 30s
        alertname: ReclaimerCanBusOff
        exp_alerts:
          - exp_labels: {severity: critical, instance: "face:9464"}
            exp_annotations:
              summary: "Reclaimer face:9464: CAN controller bus-off"
              description: >-
                The CAN controller went bus-off (error frames seen by the face's socket);
                nothing can be sent until it restarts. Check wiring, termination and bit rate.

  - name: recording failure
    interval: 5s
    input_series:
      - series: 'reclaimer_gateway_recorder_degraded{instance="face:9464"}'
        values: '0 1x10'
    alert_rule_test:
      - eval_time: 10s
        alertname: ReclaimerRecordingDegraded
        exp_alerts:
          - exp_labels: {severity: warning, instance: "face:9464"}
            exp_annotations:
              summary: "Reclaimer gateway face:9464: the flight recorder cannot write"
              description: >-
                The recorder reports a write failure (disk full, I/O error); with
                recording.on_write_error keep_controlling the gateway runs on without a record.

  - name: no face answers
    interval: 5s
    input_series:
      - series: 'reclaimer_face_frames_total{instance="face:9464"}'
        values: '0 100 stale'
    alert_rule_test:
      - {eval_time: 1m, alertname: ReclaimerFaceDown, exp_alerts: []}
      - eval_time: 3m
        alertname: ReclaimerFaceDown
        exp_alerts:
          - exp_labels: {severity: warning}
            exp_annotations:
              summary: No reclaimer face metrics
              description: >-
                No reclaimer face answers /metrics (the face is down, or the scrape fails), so
                none of the other reclaimer alerts can fire.
