"""Datasets: 7-Scenes, Cambridge Landmarks and the synthetic scene, targets and pipeline."""
