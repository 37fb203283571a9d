"""LingBot-VA architecture plugin (shared-backbone WanTransformer3DModel with a persistent K/V cache)."""
