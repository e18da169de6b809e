"""The lab: offline studies (paper experiments, mapping, loop speed) apart from the product."""
