# Per-frame exposure only (no blur): C = exp(a) · C̄ + b, a scalar and b per channel, both from 0.
name: affine_exposure
lr: 0.02   # Adam lr of a and b; the official OmniMap implementation's exposure lr
