# The detector stage switched off.
name: none
