"""Plants and example problems: linear (LQR), pendulum, and the paper's missile."""
