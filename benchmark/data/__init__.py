"""Datasets of expert demonstrations: generation, storage, caching and training batches."""
