"""Demonstration data: BASALT/contractor and discrete (Crafter) formats, and the BC sequence loader."""
