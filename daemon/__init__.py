"""The daemon: the fixed-rate loop, modes, safety filter, recorder, command server and telemetry."""
