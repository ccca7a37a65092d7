"""Pure CAN codecs over ``config/reclaimer.dbc``: no I/O, no clocks."""
