"""The product's imaging: V-scan display, segmentation, refraction, tooltip, capsule model."""
