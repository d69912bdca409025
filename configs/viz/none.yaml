# No viewer of the map while it is built (viz=rerun: a recording / live view).
name: none
