"""The product's procedure: its state machine and messages."""
