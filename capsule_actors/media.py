"""Refractive indices of the media the OCT beams cross: one copy for the product, the
simulated world and the lab."""

# Paper Table II, nominal refractive indices (vitreous: 1.3345-1.336, midpoint 1.335).
MEDIUM_INDEX: dict[str, float] = {
    "air": 1.000, "gel": 1.384, "water": 1.333, "bss": 1.3345, "lens": 1.40, "vitreous": 1.335,
}
AIR_INDEX = MEDIUM_INDEX["air"]
LENS_INDEX = MEDIUM_INDEX["lens"]  # residual lens material
