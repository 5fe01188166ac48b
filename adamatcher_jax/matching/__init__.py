"""Pure matching math: positional encoding, adaptive assignment, refinement."""
