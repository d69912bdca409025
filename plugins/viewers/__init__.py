"""Viewers of the map while it is built (MapViewer interface)."""
