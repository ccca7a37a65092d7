"""The simulated reclaimer: nonlinear hydraulic slew drive, pile, belt and sensors as CAN devices.

The plant (:mod:`gateway.sim.plant`) is stepped in simulated time and never sleeps; the device
layer (:mod:`gateway.sim.devices`) speaks the DBC through the same codecs as the gateway, and
:mod:`gateway.sim.faults` schedules faults in simulated time.
"""
