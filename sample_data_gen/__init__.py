"""Synthetic light-stage garment captures with complete ground truth."""
