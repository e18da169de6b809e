"""The product's sensing: A-scan distance models, the window tracker, the Kalman smoother."""
