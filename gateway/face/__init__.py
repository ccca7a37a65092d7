"""The plant-floor face: a separate, read-only process serving the gateway's state over OPC UA
(for SCADA and historians) and Prometheus (for monitoring), from what it hears on the CAN bus.

It never sends a frame: the PLC stays the only master of mode and set-point.
"""
