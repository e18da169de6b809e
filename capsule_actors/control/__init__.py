"""The product's control: the distance loop over the motor loop."""
