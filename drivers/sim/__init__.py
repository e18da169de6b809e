"""The simulated world and its hidden truth: scenario, faults, eye, forward models, devices."""
