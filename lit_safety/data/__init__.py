"""Data sources, labels, the embedding store and the DataModule."""
