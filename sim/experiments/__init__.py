"""The paper's experiments, run headless on the simulator."""
