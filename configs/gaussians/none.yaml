# The gaussians stage switched off.
name: none
