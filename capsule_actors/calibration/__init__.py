"""The product's in-situ calibrations: refractive index, fibre offset, robot-OCT registration."""
