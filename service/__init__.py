"""The running estimator: wire schema, Zenoh node, Rerun logger and configuration."""
