# Sensor image = raw render (no blur / exposure model): the paper's "w/o camera model" ablation.
name: identity
