# The encoder stage switched off.
name: none
