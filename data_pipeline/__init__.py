"""Synthetic data, cost maps and the CE-RRT* labeler for ctjax."""
