"""Synthetic interactive scenes on highway-env road networks, driven by the oracle driver."""
