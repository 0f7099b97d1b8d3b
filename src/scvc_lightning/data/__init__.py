"""Same-state pair data: the schema, sample encoding, shards with their index, and the PairDataModule."""
