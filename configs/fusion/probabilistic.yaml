# The paper's probabilistic instance fusion; its settings and their sources:
# omnimap_core.config.FusionSettings.
strategy: probabilistic
