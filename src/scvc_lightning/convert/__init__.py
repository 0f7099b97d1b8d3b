"""Converters from other frameworks' checkpoint layouts into the networks the package runs (``scvc convert``).

:mod:`scvc_lightning.convert.cosmos_policy`: the released Cosmos Policy (Cosmos-Predict2 DiT) ``.pt`` state dict
into a diffusers ``CosmosTransformer3DModel`` directory that
:class:`~scvc_lightning.denoisers.cosmos.CosmosPredict2Denoiser` loads with ``pretrained``.
"""
