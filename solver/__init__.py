"""Physics and numerics of the rolling-joint HRM: no I/O, no Zenoh, no Rerun."""
