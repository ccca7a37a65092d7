"""reclaimer-gateway: constant reclaiming-rate control of a bucket/disk reclaimer over CAN."""

__version__ = "0.1.0"
