"""Same-state pair data: the schema, sample encoding, shards with their index, and the PairDataModule.

``schema``         on-disk member names, batch keys and their shapes
``samples``        one sample's encoding, checksums and decoding
``shards``         shard writing, the index (sample counts, checksums, statistics) and verification
``latent_shards``  latents stored beside the images, and their batch keys
``collate``        decoded samples -> the two-branch batch dict
``faults``         the ``on_corrupt`` policy and reading one shard under it
``streams``        the training and held-out streams of one rank (equal batches on every rank)
``loader``         :class:`~scvc_lightning.data.loader.PairLoader`: epochs, skip records, exact resume
``datamodule``     :class:`~scvc_lightning.data.datamodule.PairDataModule`, the LightningDataModule over them
"""
