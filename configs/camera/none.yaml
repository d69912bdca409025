# Camera model switched off (only the Gaussian stage uses one).
name: none
