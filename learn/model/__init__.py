"""EgoPHI network modules."""
