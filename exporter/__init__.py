"""Chorus exporter package."""
