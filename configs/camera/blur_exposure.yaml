# The paper's camera model (Sec. "Camera Modeling"): per frame, C = ω_trans · T(x, y)(C̄) + ω_raw · C̄
# with [ω_raw, ω_trans, x_trans, y_trans] optimised from [0.5, 0.5, 0, 0] (paper).
name: blur_exposure
lr_weights: 0.01   # Adam lr of ω_raw, ω_trans; official OmniMap implementation
lr_shift: 0.001    # Adam lr of x_trans, y_trans in half-image units (F.affine_grid translation); official OmniMap implementation
