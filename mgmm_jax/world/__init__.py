"""Scenes, their io and validation, SDF grids, exact geometry, families, published importer."""
