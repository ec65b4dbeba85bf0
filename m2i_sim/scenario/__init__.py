"""Scenes: the data model, synthetic generation with the oracle driver, loaders, relation labels."""
