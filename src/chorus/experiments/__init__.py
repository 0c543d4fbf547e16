"""The experiment harness: baselines, the paper\x27s four questions and Table 1 in simulation."""
