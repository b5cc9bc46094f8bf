"""Semantic mapping from egocentric depth and segmentation: GetMap, GetInventory, Reset."""
