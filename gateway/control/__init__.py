"""Control core: nominal model, PID primary, Smith predictor, slew sequencer, design tools.

Every controller is pure: ``step(state, inputs) -> (state, outputs)`` on frozen dataclasses,
no I/O, no clock. Units: current mA, slew speed deg/s, angle deg, rate t/h, time s.
"""
